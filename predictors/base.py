"""The predictor interface, the Prediction value and the registry of predictor names."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from simeval.errors import UserError
from simeval.scene import FUTURE_STEPS, Scene


@dataclass(frozen=True)
class Prediction:
    """K candidate futures of one scene with their probabilities.

    trajectories:  (K, 12, 2) [m], agent frame, 0.5 s .. 6 s at 2 Hz.
    probabilities: (K,) summing to 1.
    """

    trajectories: np.ndarray
    probabilities: np.ndarray

    def __post_init__(self) -> None:
        traj = np.asarray(self.trajectories, dtype=np.float64)
        prob = np.asarray(self.probabilities, dtype=np.float64)
        if traj.ndim != 3 or traj.shape[1:] != (FUTURE_STEPS, 2):
            raise ValueError(f"Prediction.trajectories: expected shape (K, {FUTURE_STEPS}, 2), got {traj.shape}")
        if prob.shape != (len(traj),):
            raise ValueError(f"Prediction.probabilities: expected shape ({len(traj)},), got {prob.shape}")
        if not (np.all(np.isfinite(traj)) and np.all(np.isfinite(prob))):
            raise ValueError("Prediction: trajectories or probabilities contain NaN or inf")
        if len(prob) and abs(prob.sum() - 1.0) > 1e-4:
            raise ValueError(f"Prediction.probabilities: must sum to 1, got {prob.sum():.6f}")
        traj.setflags(write=False)
        prob.setflags(write=False)
        object.__setattr__(self, "trajectories", traj)
        object.__setattr__(self, "probabilities", prob)

    def ranked(self) -> "Prediction":
        """The same modes sorted by decreasing probability."""
        order = np.argsort(-self.probabilities, kind="stable")
        return Prediction(self.trajectories[order], self.probabilities[order])


class Predictor(ABC):
    """Anything that turns scenes into predictions. `name` is its registry name."""

    name: str = ""

    @abstractmethod
    def predict(self, scenes: Sequence[Scene]) -> list[Prediction]:
        """One Prediction per scene, in order."""

    def num_parameters(self) -> int:
        """Trainable + frozen parameter count (0 for physics baselines)."""
        return 0


_REGISTRY: dict[str, Callable[..., Predictor]] = {}


def register(name: str):
    """Class or factory decorator: `@register("cv")`. A duplicate name raises."""

    def deco(factory):
        if name in _REGISTRY:
            raise ValueError(f"predictor name {name!r} is registered twice")
        _REGISTRY[name] = factory
        return factory

    return deco


def names() -> list[str]:
    """Registered predictor names."""
    _import_builtin()
    return sorted(_REGISTRY)


def create(name: str, **kwargs) -> Predictor:
    """Build the predictor registered as `name`; an unknown name lists the known ones."""
    _import_builtin()
    if name not in _REGISTRY:
        raise UserError(f"unknown predictor {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**kwargs)


def _import_builtin() -> None:
    # modules register themselves on import; importing here keeps `predictors.base` free of cycles
    import importlib

    for module in ("predictors.physics", "predictors.models"):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
