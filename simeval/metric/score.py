"""nuPlan's per-scenario closed-loop score, composed from the metrics' declared roles (simeval/metric/base.py).

    S = prod(multiplier values) * sum(w_i v_i) / sum(w_i)   (nuPlan's built-ins: (5 progress + 5 ttc + 4 speed
                                                              + 2 comfort) / 16)

AG/closed_loop_{nonreactive,reactive}_agents_weighted_average.yaml (paths: simeval/metric/__init__.py): its
multiple_metrics are the metrics whose role is Multiplier(), its metric_weights the Weighted(w) ones.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

from simeval.metric.base import Metric, Multiplier, role_of
from simeval.metric.registry import registered
from simeval.metric.trace import EpisodeTrace


@dataclass(frozen=True)
class ClosedLoopScore:
    """score: nuPlan's per-scenario CLS in [0, 1]; values: each metric's value by name (None = undefined, dropped)."""

    score: float
    values: dict[str, float | None]


def closed_loop_score(values: Mapping[str, float | None], metrics: Sequence[Metric] | None = None) -> float:
    """prod(multiplier values) * weighted mean of the weighted values, each metric's role from `metrics`
    (default: the registered ones). None values and metrics without a role are skipped (a None drops out of
    numerator and denominator); with no weighted value the weighted part is 0. In [0, 1] for values in [0, 1]."""
    product, num, den = 1.0, 0.0, 0.0
    for metric in registered() if metrics is None else metrics:
        value, role = values.get(metric.name), role_of(metric)
        if value is None or role is None:
            continue
        if isinstance(role, Multiplier):
            product *= value
        else:
            num, den = num + role.weight * value, den + role.weight
    return float(product * (num / den if den > 0 else 0.0))


def score_episode(trace: EpisodeTrace, metrics: Sequence[Metric] | None = None) -> ClosedLoopScore:
    """Every metric of `trace` (default: the registered ones, `simeval.metric.metrics_for` adds --metric ones) and
    the score they compose."""
    metrics = registered() if metrics is None else tuple(metrics)
    values = {m.name: _value(m, trace) for m in metrics}
    return ClosedLoopScore(closed_loop_score(values, metrics), values)


def _value(metric: Metric, trace: EpisodeTrace) -> float | None:
    value = metric.compute(trace)
    if value is None:
        return None
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"metric {metric.name!r}: compute returned {value!r}, expected a number or None") from exc
