"""The registry of closed-loop metrics, which lists its names (for the CLI and errors); a duplicate name raises.

Three ways in, as waymax's `metrics/metric_factory.py` and nuPlan's metric builders name their metrics:
- the built-ins (nuPlan's, simeval/metric/__init__.py) and `register(metric)` in-process;
- installed plugins: entry points of the group `simeval.metrics` (pyproject.toml), each `name = "pkg.mod:factory"`;
- `--metric pkg.mod:factory` on `simeval highway` / `simeval replay`: resolved in each process by `metrics_for`
  (the episode specs carry the import paths, so workers resolve them themselves), never put in the registry.
A factory is a Metric, or a class or callable without arguments that returns one.
"""
from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any, Sequence

from simeval.errors import UserError
from simeval.metric.base import Metric, role_of
from simeval.plugins import load_object

ENTRY_POINT_GROUP = "simeval.metrics"
_REGISTRY: dict[str, Metric] = {}
_entry_points_loaded = False
_LOADED: dict[str, Metric] = {}  # import path -> its metric, once per process


def register(metric: Metric) -> Metric:
    """Add `metric` (a Metric: `name`, `compute(trace)`, optional `role`) under its name; returns it.

    ValueError when it is not a Metric or its name is registered already.
    """
    _check(metric, "register")
    if metric.name in _REGISTRY:
        raise ValueError(f"metric name {metric.name!r} is registered twice")
    _REGISTRY[metric.name] = metric
    return metric


def _check(metric: Any, where: str) -> None:
    if isinstance(metric, type) or not isinstance(metric, Metric) or not isinstance(metric.name, str) or not metric.name:
        raise ValueError(f"{where}: expected a Metric (a non-empty `name` and `compute(trace)`), got {metric!r}")
    role_of(metric)


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        metric = load(ep.value)
        try:
            register(metric)
        except ValueError as exc:
            raise UserError(f"entry point {ep.name} = {ep.value!r} of {ENTRY_POINT_GROUP}: {exc}") from exc


def registered() -> tuple[Metric, ...]:
    """Every registered metric, in registration order (the built-ins first, then the entry points, then `register`s)."""
    _load_entry_points()
    return tuple(_REGISTRY.values())


def names() -> list[str]:
    """The registered metrics' names."""
    return [m.name for m in registered()]


def load(path: str) -> Metric:
    """The metric an import path `pkg.mod:factory` names (a Metric, or a class / no-argument callable giving one),
    once per process; UserError when the module, the attribute or a Metric is missing."""
    if path not in _LOADED:
        obj = load_object(path, "metric")
        if isinstance(obj, type) or (callable(obj) and not isinstance(obj, Metric)):  # a class or a factory
            try:
                obj = obj()
            except Exception as exc:
                raise UserError(f"metric {path!r}: its factory raised {type(exc).__name__}: {exc}") from exc
        try:
            _check(obj, f"metric {path!r}")
        except ValueError as exc:
            raise UserError(str(exc)) from exc
        _LOADED[path] = obj
    return _LOADED[path]


def metrics_for(paths: Sequence[str] = ()) -> tuple[Metric, ...]:
    """The registered metrics, then those the import paths name (`--metric`); UserError on a name given twice."""
    metrics = registered() + tuple(load(p) for p in paths)
    seen: dict[str, str] = {}
    for m, where in zip(metrics, ["registered"] * len(registered()) + [f"--metric {p}" for p in paths]):
        if m.name in seen:
            raise UserError(f"{where}: metric name {m.name!r} is already taken ({seen[m.name]})")
        seen[m.name] = where
    return metrics
