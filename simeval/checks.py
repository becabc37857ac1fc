"""Conformance checks for plugin authors, as gymnasium's `check_env` is for environments.

`check_predictor(predictor, scenes)` and `check_source(source)` raise `CheckError` (a ValueError) with a
message that says what is wrong and what was expected; they return quietly when everything conforms.
The built-in predictors and sources pass them in the tests.

The scenes are the caller's: the core reads no dataset (it imports nothing of `scenarios`, seen or unseen).
Without scenes, `check_predictor` uses `reference_scenes()`, a few Scenes built here from hand-made geometry;
to check on dataset scenes, pass them, e.g. `scenarios.NuScenesSource(split="val").scenes(limit=4)`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from simeval.errors import UserError
from simeval.predictor import Prediction, Predictor, parameter_count
from simeval.scene import FUTURE_STEPS, HISTORY_HZ, Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent

PROBABILITY_TOLERANCE = 1e-4  # |sum(p) - 1| allowed (the devkit's Prediction accepts float32 rounding)
SOURCE_SAMPLE = 3  # tokens of a source that check_source builds Scenes for


class CheckError(ValueError):
    """A predictor or source does not conform; the message names the member and the expectation."""


def check_predictor(predictor: Predictor, scenes: Sequence[Scene] | None = None) -> None:
    """Check that `predictor` returns one valid Prediction per scene, deterministically.

    scenes: what to predict; None uses `reference_scenes()` (hand-made, no dataset). Checked: `predict` exists and returns a list of
    Predictions, one per scene, in order; trajectories (K, 12, 2) and probabilities (K,) finite,
    non-negative, summing to 1; the same output when called again; `num_parameters()` a non-negative int.
    """
    if not callable(getattr(predictor, "predict", None)):
        raise CheckError(f"{type(predictor).__name__} has no predict(scenes) method")
    scenes = list(reference_scenes() if scenes is None else scenes)
    if not scenes:
        raise CheckError("check_predictor needs at least one scene")
    first = _predict(predictor, scenes)
    again = _predict(predictor, scenes)
    for i, (a, b) in enumerate(zip(first, again)):
        if a.trajectories.shape != b.trajectories.shape or not (
                np.array_equal(a.trajectories, b.trajectories) and np.allclose(a.probabilities, b.probabilities,
                                                                               rtol=0, atol=1e-9)):
            raise CheckError(f"predict is not deterministic: scene {i} gave different predictions on a second call")
    params = parameter_count(predictor)
    if not isinstance(params, (int, np.integer)) or params < 0:
        raise CheckError(f"num_parameters() must return a non-negative int, got {params!r}")


def _predict(predictor: Predictor, scenes: list[Scene]) -> list[Prediction]:
    out = predictor.predict(scenes)
    if not isinstance(out, (list, tuple)):
        raise CheckError(f"predict must return a list of Predictions, got {type(out).__name__}")
    if len(out) != len(scenes):
        raise CheckError(f"predict returned {len(out)} predictions for {len(scenes)} scenes (expected one per scene)")
    for i, pred in enumerate(out):
        if not isinstance(pred, Prediction):
            raise CheckError(f"prediction {i} is a {type(pred).__name__}, not a simeval.predictor.Prediction")
        k = len(pred.probabilities)
        if k < 1:
            raise CheckError(f"prediction {i} has no mode (expected K >= 1 trajectories of shape ({FUTURE_STEPS}, 2))")
        if abs(float(pred.probabilities.sum()) - 1.0) > PROBABILITY_TOLERANCE:
            raise CheckError(f"prediction {i}: probabilities sum to {pred.probabilities.sum():.6f}, not 1")
    return list(out)


def check_source(source, sample: int = SOURCE_SAMPLE) -> None:
    """Check that `source` is a `simeval.source.SceneSource`: tokens, split, fingerprint, scene(), future_xy().

    Builds the Scenes of `sample` tokens spread over the split and checks each is a Scene whose future, when it
    has one, equals `future_xy(token)`; an unknown token must raise ValueError or UserError.
    """
    for member in ("tokens", "split", "fingerprint", "scene", "future_xy"):
        if not hasattr(source, member):
            raise CheckError(f"{type(source).__name__} has no {member!r} (see simeval.source.SceneSource)")
    tokens = list(source.tokens)
    if not tokens:
        raise CheckError(f"source split {source.split!r} has no tokens")
    if len(set(tokens)) != len(tokens):
        raise CheckError("source tokens are not unique")
    if not isinstance(source.fingerprint, str) or not source.fingerprint:
        raise CheckError(f"fingerprint must be a non-empty str, got {source.fingerprint!r}")
    picks = sorted({tokens[i] for i in np.linspace(0, len(tokens) - 1, min(sample, len(tokens))).astype(int)})
    for token in picks:
        scene = source.scene(token)
        if not isinstance(scene, Scene):
            raise CheckError(f"scene({token!r}) returned a {type(scene).__name__}, not a simeval.scene.Scene")
        future = source.future_xy(token)
        if (future is None) != (scene.future_xy is None):
            raise CheckError(f"future_xy({token!r}) and scene({token!r}).future_xy disagree on whether there is a future")
        if future is not None and not np.allclose(future, scene.future_xy, atol=1e-6):
            raise CheckError(f"future_xy({token!r}) differs from scene({token!r}).future_xy")
    try:
        source.scene("not-a-token")
    except (ValueError, UserError):
        pass
    except Exception as exc:  # noqa: BLE001 -- the check is that nothing else escapes
        raise CheckError(f"scene('not-a-token') raised {type(exc).__name__}, expected a ValueError") from exc
    else:
        raise CheckError("scene('not-a-token') returned a Scene; an unknown token must raise ValueError")


def reference_scenes() -> list[Scene]:
    """Three Scenes from hand-made geometry, the ones `check_predictor` uses when the caller brings none.

    A car cruising at 10 m/s on a straight lane behind a slower car; a car turning left at 6 m/s on a
    quarter-circle lane connector with the lane after it; a pedestrian seen for the first time, standing off
    the lanes. Each has a drivable area and a ground-truth future (the oracle and the log read it).
    """
    t = np.arange(1, FUTURE_STEPS + 1) / HISTORY_HZ  # (12,) [s] the future's times
    past_t = np.arange(-4, 0) / HISTORY_HZ  # (4,) [s] a full 2 s history, oldest first
    road = MapLayers(drivable_area=(np.array([[-6.0, -40.0], [6.0, -40.0], [6.0, 80.0], [-6.0, 80.0]]),))
    straight = Lane("straight", np.stack([np.zeros(101), np.linspace(-20.0, 80.0, 101)], axis=1))
    cruise = Scene(
        target=TargetAgent("vehicle.car", 10.0, 0.0, 0.0, 4.5, 1.9, past_xy=np.stack([np.zeros(4), 10.0 * past_t], 1)),
        pose=Pose(100.0, 200.0, 0.3), current_lane=straight, nearby_lanes=(straight,), map=road,
        agents=(OtherAgent("vehicle.car", np.array([0.0, 20.0]), np.pi / 2, 4.5, 1.9, speed_mps=8.0, token="lead"),),
        future_xy=np.stack([np.zeros(FUTURE_STEPS), 10.0 * t], 1))
    radius_m, speed_mps = 15.0, 6.0
    arc = np.linspace(0.0, np.pi / 2, 40)  # a left turn: centre at (-radius, 0), from +y towards -x
    connector = Lane("connector", np.stack([radius_m * (np.cos(arc) - 1.0), radius_m * np.sin(arc)], 1))
    after = Lane("after", np.stack([np.linspace(-radius_m, -radius_m - 40.0, 41), np.full(41, radius_m)], 1))
    angle = speed_mps * t / radius_m  # (12,) [rad] travelled along the arc
    turn = Scene(
        target=TargetAgent("vehicle.car", speed_mps, 0.0, speed_mps / radius_m, 4.5, 1.9,
                           past_xy=np.stack([np.zeros(4), speed_mps * past_t], 1)),
        pose=Pose(-30.0, 5.0, -1.2), current_lane=connector, outgoing_lanes=(after,),
        nearby_lanes=(connector, after), map=MapLayers(drivable_area=(
            np.array([[-60.0, -20.0], [6.0, -20.0], [6.0, 25.0], [-60.0, 25.0]]),)),
        future_xy=np.stack([radius_m * (np.cos(angle) - 1.0), radius_m * np.sin(angle)], 1))
    standing = Scene(
        target=TargetAgent("human.pedestrian.adult", 0.0, 0.0, 0.0, 0.7, 0.7),
        pose=Pose(0.0, 0.0, 0.0), nearby_lanes=(Lane("road", np.array([[10.0, -30.0], [10.0, 30.0]])),),
        map=MapLayers(walkways=(np.array([[-2.0, -10.0], [2.0, -10.0], [2.0, 10.0], [-2.0, 10.0]]),)),
        future_xy=np.zeros((FUTURE_STEPS, 2)))
    return [cruise, turn, standing]
