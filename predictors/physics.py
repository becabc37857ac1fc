"""Physics baselines computed from a Scene alone: constant velocity and heading, and the physics oracle.

The four kinematic models are those of nuscenes-devkit
`nuscenes/prediction/models/physics.py`, written as plain functions of the
agent state. In the agent frame the agent sits at the origin with heading
+y (pi/2), so a Scene's speed, acceleration and yaw rate are all they need;
tests/predictors/test_physics.py checks them against the devkit's
`ConstantVelocityHeading` and `PhysicsOracle` on the same samples (1e-6 m).
As in the devkit, the rates a source could not estimate (NaN) count as 0;
`scenarios.nuscenes` already stores them that way in the Scene.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from simeval.predictor import Prediction, Predictor
from simeval.errors import UserError
from simeval.scene import FUTURE_STEPS, HISTORY_HZ, Scene

HEADING_RAD = np.pi / 2  # the agent's own heading in its frame


def _times(seconds: float, hz: float) -> np.ndarray:
    """(T,) [s] prediction times 1/hz .. seconds."""
    return np.arange(1, int(round(seconds * hz)) + 1) / hz


def constant_velocity_heading(speed_mps: float, seconds: float = 6.0, hz: float = HISTORY_HZ) -> np.ndarray:
    """(T, 2) [m] agent frame: constant speed along the current heading (+y)."""
    t = _times(seconds, hz)
    return np.stack([np.zeros_like(t), speed_mps * t], axis=1)


def constant_acceleration_heading(speed_mps: float, accel_mps2: float, seconds: float = 6.0, hz: float = HISTORY_HZ) -> np.ndarray:
    """(T, 2) [m] agent frame: constant acceleration along the current heading (the devkit's closed form)."""
    t = _times(seconds, hz)
    return np.stack([np.zeros_like(t), speed_mps * t + 0.5 * t * t * accel_mps2], axis=1)


def _integrate(speed_mps: float, accel_mps2: float, yaw_rate_radps: float, seconds: float, hz: float) -> np.ndarray:
    """Explicit Euler as in the devkit: move with the current speed and heading, then update both."""
    n = int(round(seconds * hz))
    dt = 1.0 / hz
    k = np.arange(n)
    speeds = speed_mps + k * dt * accel_mps2  # speed used in step k
    yaws = HEADING_RAD + k * dt * yaw_rate_radps  # heading used in step k
    steps = np.stack([np.cos(yaws), np.sin(yaws)], axis=1) * (dt * speeds)[:, None]
    return np.cumsum(steps, axis=0)


def constant_speed_yaw_rate(speed_mps: float, yaw_rate_radps: float, seconds: float = 6.0, hz: float = HISTORY_HZ) -> np.ndarray:
    """(T, 2) [m] agent frame: constant scalar speed and yaw rate."""
    return _integrate(speed_mps, 0.0, yaw_rate_radps, seconds, hz)


def constant_accel_yaw_rate(speed_mps: float, accel_mps2: float, yaw_rate_radps: float, seconds: float = 6.0, hz: float = HISTORY_HZ) -> np.ndarray:
    """(T, 2) [m] agent frame: constant rate of change of speed and constant yaw rate."""
    return _integrate(speed_mps, accel_mps2, yaw_rate_radps, seconds, hz)


def kinematic_paths(scene: Scene, seconds: float = 6.0, hz: float = HISTORY_HZ) -> np.ndarray:
    """(4, T, 2) [m] agent frame: the devkit oracle's four models, in the devkit's order.

    0 constant acceleration and heading, 1 constant acceleration magnitude and yaw rate,
    2 constant speed and yaw rate, 3 constant velocity and heading.
    """
    tgt = scene.target
    v, a, w = tgt.speed_mps, tgt.accel_mps2, tgt.yaw_rate_radps
    return np.stack([
        constant_acceleration_heading(v, a, seconds, hz),
        constant_accel_yaw_rate(v, a, w, seconds, hz),
        constant_speed_yaw_rate(v, w, seconds, hz),
        constant_velocity_heading(v, seconds, hz),
    ])


def physics_oracle(scene: Scene) -> np.ndarray:
    """(12, 2) [m] agent frame: the kinematic path closest to the ground truth (Frobenius norm; first on ties)."""
    if scene.future_xy is None:
        raise UserError(f"the physics oracle needs the ground-truth future, and scene {scene.token or '(no token)'} has none")
    paths = kinematic_paths(scene)[:, :FUTURE_STEPS]  # (4, 12, 2)
    err = np.sqrt(((paths - scene.future_xy[None]) ** 2).sum(axis=(1, 2)))  # (4,)
    return paths[int(np.argmin(err))]


class _Physics(Predictor):
    """A single-mode predictor built from a function Scene -> (12, 2)."""

    path: Callable[[Scene], np.ndarray]

    def predict(self, scenes: Sequence[Scene]) -> list[Prediction]:
        return [Prediction(type(self).path(s)[None], np.ones(1)) for s in scenes]


class ConstantVelocityHeading(_Physics):
    """Constant velocity and heading (the paper's 'Constant velocity & yaw' row)."""

    name = "cv"

    @staticmethod
    def path(scene: Scene) -> np.ndarray:
        return constant_velocity_heading(scene.target.speed_mps)[:FUTURE_STEPS]


class PhysicsOracle(_Physics):
    """Best of the four kinematic models against the ground truth (needs `scene.future_xy`)."""

    name = "oracle"
    uses_future = True

    @staticmethod
    def path(scene: Scene) -> np.ndarray:
        return physics_oracle(scene)


def logged_future(scene: Scene) -> np.ndarray:
    """(12, 2) [m] agent frame: the scene's ground-truth future (in nuScenes replay: the logged ego's next 6 s)."""
    if scene.future_xy is None:
        raise UserError(f"the log baseline needs the logged future, and scene {scene.token or '(no token)'} has none")
    return np.asarray(scene.future_xy)


class LoggedFuture(_Physics):
    """`log`: the logged future itself. Through the closed-loop tracker in replay it is the expert the others are
    scored against, and its distance to the log is the tracker's error; open loop it scores zero error."""

    name = "log"
    uses_future = True

    @staticmethod
    def path(scene: Scene) -> np.ndarray:
        return logged_future(scene)
