"""nuPlan's speed_limit_compliance (weight 4): the time-averaged overspeed against the per-frame speed limit.

SM/high_level/speed_limit_compliance_statistics.yaml (paths: simeval/metric/__init__.py); the limits are the
trace's `speed_limit_mps` (nuScenes maps have none: deviation 6).
"""
from __future__ import annotations

import numpy as np

from simeval.metric.base import MetricResult, ScoredMetric, Weighted
from simeval.metric.trace import EpisodeTrace

MAX_OVERSPEED_MPS = 2.23  # [m/s] max_overspeed_value_threshold
SPEED_LIMIT_WEIGHT = 4.0  # AG/closed_loop_*_weighted_average.yaml metric_weights


def speed_limit_compliance(trace: EpisodeTrace) -> MetricResult:
    """nuPlan's speed_limit_compliance: max(0, 1 - sum_i over_i dt / (2.23 m/s * T)), over_i = max(0, |v_i| - limit_i),
    T = (frames - 1) dt; 1 without a violation or when T = 0.

    Limits: `trace.speed_limit_mps`, NaN = no limit at that frame (deviation 6), None = none at all.
    value: [m/s] the time-averaged overspeed sum_i over_i dt / T (score = 1 - value / 2.23).
    """
    n = len(trace)
    limit = np.full(n, np.nan) if trace.speed_limit_mps is None else trace.speed_limit_mps
    over = np.where(np.isnan(limit), 0.0, np.maximum(0.0, np.abs(trace.ego_speed_mps) - np.nan_to_num(limit)))
    duration = (n - 1) * trace.dt_s
    if duration <= 0 or not np.any(over > 0):
        return MetricResult("speed_limit_compliance", 0.0, 1.0)
    mean_over = float(over.sum() * trace.dt_s / duration)
    return MetricResult("speed_limit_compliance", mean_over, max(0.0, 1.0 - mean_over / MAX_OVERSPEED_MPS))


METRIC = ScoredMetric("speed_limit_compliance", speed_limit_compliance, Weighted(SPEED_LIMIT_WEIGHT))
