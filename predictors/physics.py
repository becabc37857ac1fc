"""Physics baselines computed from a Scene alone (devkit parity: see tests/predictors)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from predictors.base import Prediction, Predictor, register
from simeval.scene import FUTURE_STEPS, HISTORY_HZ, Scene


def constant_velocity_heading(speed_mps: float, seconds: float = 6.0, hz: float = HISTORY_HZ) -> np.ndarray:
    """(T, 2) [m] agent frame: constant speed along the current heading (+y)."""
    t = np.arange(1, int(seconds * hz) + 1) / hz
    return np.stack([np.zeros_like(t), speed_mps * t], axis=1)


@register("cv")
class ConstantVelocityHeading(Predictor):
    """Constant velocity and heading (the paper's 'Constant velocity & yaw' row)."""

    name = "cv"

    def predict(self, scenes: Sequence[Scene]) -> list[Prediction]:
        return [Prediction(constant_velocity_heading(s.target.speed_mps)[None, :FUTURE_STEPS], np.ones(1)) for s in scenes]
