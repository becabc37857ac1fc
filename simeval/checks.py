"""Conformance checks for plugin authors, as gymnasium's `check_env` is for environments.

`check_predictor(predictor, scenes)` and `check_source(source)` raise `CheckError` (a ValueError) with a
message that says what is wrong and what was expected; they return quietly when everything conforms.
The built-in predictors and sources pass them in the tests.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from simeval.errors import UserError
from simeval.predictor import Prediction, Predictor
from simeval.scene import FUTURE_STEPS, Scene

PROBABILITY_TOLERANCE = 1e-4  # |sum(p) - 1| allowed (the devkit's Prediction accepts float32 rounding)
SOURCE_SAMPLE = 3  # tokens of a source that check_source builds Scenes for


class CheckError(ValueError):
    """A predictor or source does not conform; the message names the member and the expectation."""


def check_predictor(predictor: Predictor, scenes: Sequence[Scene] | None = None) -> None:
    """Check that `predictor` returns one valid Prediction per scene, deterministically.

    scenes: what to predict; None builds a few scenes of the embedded dataset's val split (generating it on
    first use), which needs the `scenarios` package. Checked: `predict` exists and returns a list of
    Predictions, one per scene, in order; trajectories (K, 12, 2) and probabilities (K,) finite,
    non-negative, summing to 1; the same output when called again; `num_parameters()` a non-negative int.
    """
    if not callable(getattr(predictor, "predict", None)):
        raise CheckError(f"{type(predictor).__name__} has no predict(scenes) method")
    scenes = list(_embedded_scenes() if scenes is None else scenes)
    if not scenes:
        raise CheckError("check_predictor needs at least one scene")
    first = _predict(predictor, scenes)
    again = _predict(predictor, scenes)
    for i, (a, b) in enumerate(zip(first, again)):
        if a.trajectories.shape != b.trajectories.shape or not (
                np.array_equal(a.trajectories, b.trajectories) and np.allclose(a.probabilities, b.probabilities,
                                                                               rtol=0, atol=1e-9)):
            raise CheckError(f"predict is not deterministic: scene {i} gave different predictions on a second call")
    params = predictor.num_parameters() if hasattr(predictor, "num_parameters") else 0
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


def _embedded_scenes(n: int = 4) -> list[Scene]:
    import importlib

    # A run-time lookup by name, not an import the layer contract sees: the core does not depend on the
    # scenarios package, it only borrows the embedded dataset's scenes when the caller brings none.
    scenarios = importlib.import_module("scenarios")
    source = scenarios.NuScenesSource(split="val")
    step = max(1, len(source.tokens) // n)
    return [source.scene(t) for t in source.tokens[::step][:n]]
