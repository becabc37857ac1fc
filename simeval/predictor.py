"""The predictor interface (`Predictor`, `Prediction`) and the registry that names predictors for the CLI.

A predictor turns Scenes into Predictions. It is named one of three ways, as gymnasium names its
environments:
- a registered name (`cv`, `joint`, ...): the built-in predictors and installed plugins are entry points of
  the group `simeval.predictors` (see pyproject.toml), `register(name, factory)` adds one in-process;
- an import path `package.module:factory`, imported when asked for;
- (in the shell, `simeval.app.zoo`) a checkpoint folder written by `simeval train`.
A factory is called with keyword arguments it may ignore: `make` passes only those its signature accepts.
"""
from __future__ import annotations

import inspect
from abc import ABC, abstractmethod
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Callable, Sequence

import numpy as np

from simeval.errors import UserError
from simeval.plugins import is_import_path, load_object
from simeval.scene import FUTURE_STEPS, Scene

ENTRY_POINT_GROUP = "simeval.predictors"


@dataclass(frozen=True)
class Prediction:
    """K candidate futures of one scene with their probabilities.

    trajectories:  (K, 12, 2) [m], agent frame, 0.5 s .. 6 s at 2 Hz.
    probabilities: (K,) summing to 1.
    """

    trajectories: np.ndarray
    probabilities: np.ndarray

    def __post_init__(self) -> None:
        try:
            traj = np.asarray(self.trajectories, dtype=np.float64)
            prob = np.asarray(self.probabilities, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Prediction: trajectories and probabilities must be numeric arrays ({exc})") from exc
        if traj.ndim != 3 or traj.shape[1:] != (FUTURE_STEPS, 2):
            raise ValueError(f"Prediction.trajectories: expected shape (K, {FUTURE_STEPS}, 2), got {traj.shape}")
        if prob.shape != (len(traj),):
            raise ValueError(f"Prediction.probabilities: expected shape ({len(traj)},), got {prob.shape}")
        if not (np.all(np.isfinite(traj)) and np.all(np.isfinite(prob))):
            raise ValueError("Prediction: trajectories or probabilities contain NaN or inf")
        if np.any(prob < 0):
            raise ValueError(f"Prediction.probabilities: must not be negative, got {prob.min():.6g}")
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


class InvalidPrediction(UserError, ValueError):
    """A predictor returned something that is not one valid Prediction per scene (the plugin author's to fix)."""


def valid_prediction(predictor_name: str, scene: Scene, prediction: Any) -> Prediction:
    """`prediction` as a validated Prediction: a Prediction, or any object with `trajectories` (K, 12, 2) and
    `probabilities` (K,) (a duck-typed predictor's own type), checked as Prediction checks its fields (finite,
    non-negative probabilities summing to 1, K >= 1); InvalidPrediction naming the predictor and the scene's
    instance_sample token otherwise."""
    where = f"predictor {predictor_name!r} returned an invalid prediction for " + (
        f"instance_sample {scene.token}" if scene.token else "its scene")
    if isinstance(prediction, Prediction):
        valid = prediction
    else:
        try:
            valid = Prediction(prediction.trajectories, prediction.probabilities)
        except AttributeError:
            raise InvalidPrediction(f"{where}: a {type(prediction).__name__}, not a simeval.predictor.Prediction "
                                    "(trajectories, probabilities)") from None
        except ValueError as exc:
            raise InvalidPrediction(f"{where}: {exc}") from None
    if not len(valid.probabilities):
        raise InvalidPrediction(f"{where}: no mode (expected K >= 1 trajectories)")
    return valid


def valid_predictions(predictor_name: str, scenes: Sequence[Scene], predictions: Any) -> list[Prediction]:
    """What `predict(scenes)` returned, as one validated Prediction per scene (`valid_prediction`); InvalidPrediction
    when it is not a sequence of len(scenes) or one of them is invalid."""
    try:
        predictions = list(predictions)
    except TypeError:
        raise InvalidPrediction(f"predictor {predictor_name!r}: predict returned a {type(predictions).__name__}, "
                                "not a list of Predictions") from None
    if len(predictions) != len(scenes):
        raise InvalidPrediction(f"predictor {predictor_name!r}: predict returned {len(predictions)} predictions for "
                                f"{len(scenes)} scenes (expected one per scene)")
    return [valid_prediction(predictor_name, s, p) for s, p in zip(scenes, predictions)]


class Predictor(ABC):
    """Anything that turns scenes into predictions.

    name:        how reports call it (its registry name for the built-ins).
    uses_image / uses_text: which representations it reads (Table I's Image / Text marks).
    uses_future: it reads the ground-truth future (the physics oracle, the log): open loop and nuScenes replay only.
    training_speed_range_mps: (low, high) [m/s] the 1st-99th percentile of the speeds it was trained on, or None
                 (closed loop reports the share of steps the ego drove outside it: a domain shift made visible).
    """

    name: str = ""
    uses_image: bool = False
    uses_text: bool = False
    uses_future: bool = False
    training_speed_range_mps: tuple[float, float] | None = None

    @abstractmethod
    def predict(self, scenes: Sequence[Scene]) -> list[Prediction]:
        """One Prediction per scene, in order."""

    def num_parameters(self) -> int:
        """Trainable + frozen parameter count (0 for physics baselines)."""
        return 0


def parameter_count(predictor: Any) -> int:
    """`predictor.num_parameters()`, or 0 for a duck-typed predictor that has only `predict`."""
    count = getattr(predictor, "num_parameters", None)
    return 0 if count is None else count()


Factory = Callable[..., Predictor]
_REGISTRY: dict[str, Factory | str] = {}  # name -> factory, or "module:attr" of an entry point not imported yet
_entry_points_loaded = False


def register(name: str, factory: Factory | str | None = None):
    """Register `factory` (a callable or "module:attr") as `name`; without `factory`, a class/function decorator.

    A duplicate name raises ValueError.
    """
    def add(f):
        _load_entry_points()
        if name in _REGISTRY:
            raise ValueError(f"predictor name {name!r} is registered twice")
        _REGISTRY[name] = f
        return f

    return add if factory is None else add(factory)


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        _REGISTRY.setdefault(ep.name, ep.value)


def names() -> list[str]:
    """Registered predictor names: entry points (built-ins and plugins, by name), then in-process registrations."""
    _load_entry_points()
    return list(_REGISTRY)


def resolve(spec: str) -> Factory:
    """The factory of a registered name or an import path `package.module:factory` (UserError otherwise)."""
    _load_entry_points()
    target = _REGISTRY.get(spec)
    if target is None and not is_import_path(spec):
        raise UserError(f"unknown predictor {spec!r}; known: {', '.join(names())}, "
                        "or an import path package.module:factory")
    if target is None or isinstance(target, str):
        target = _import(target or spec)
        if spec in _REGISTRY:
            _REGISTRY[spec] = target
    return target


def _import(path: str) -> Factory:
    obj = load_object(path, "predictor")
    if not callable(obj):
        raise UserError(f"predictor {path!r} is not callable (expected a class or factory function)")
    return obj


def accepts(factory: Callable[..., Any], keyword: str) -> bool:
    """True when `factory` takes the keyword argument `keyword` (by name or through **kwargs)."""
    try:
        params = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):  # builtins without a signature
        return False
    return any(p.kind is p.VAR_KEYWORD or (p.name == keyword and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))
               for p in params)


def call_with_accepted(factory: Callable[..., Any], **kwargs) -> Any:
    """factory(**kwargs), passing only the keyword arguments it accepts (all of them with **kwargs)."""
    return factory(**{k: v for k, v in kwargs.items() if accepts(factory, k)})


def make(spec: str, **kwargs) -> Predictor:
    """Build the predictor `spec` names (registered name or import path) with the keyword arguments it accepts."""
    predictor = call_with_accepted(resolve(spec), **kwargs)
    if not isinstance(predictor, Predictor) and not callable(getattr(predictor, "predict", None)):
        raise UserError(f"predictor {spec!r}: its factory returned {type(predictor).__name__}, which has no predict()")
    if not getattr(predictor, "name", ""):
        try:
            predictor.name = spec
        except AttributeError:
            pass
    return predictor
