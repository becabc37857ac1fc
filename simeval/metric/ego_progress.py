"""nuPlan's ego_progress_along_expert_route (weight 5): the ego's progress along the expert's path over the expert's.

SM/low_level/ego_progress_along_expert_route_statistics.yaml (paths: simeval/metric/__init__.py); the path is the
expert's world-frame positions (`EpisodeTrace.expert_xy_m`, deviation 4).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString, Point
from shapely.ops import substring

from simeval.metric.base import MetricResult, ScoredMetric, Weighted
from simeval.metric.polyline import distinct_points
from simeval.metric.trace import EpisodeTrace, per_trace

PROGRESS_SCORE_THRESHOLD_M = 2.0  # [m] score_progress_threshold (the docs' 0.1 m is not the code's)
PATH_EXTENSION_M = 50.0  # [m] simeval: the expert path runs on straight beyond its ends, as a lane does (deviation 4)
PROGRESS_WINDOW_M = 2.0  # [m] simeval: projection search margin beyond twice the per-frame step (deviation 4)
PROGRESS_WEIGHT = 5.0  # AG/closed_loop_*_weighted_average.yaml metric_weights


@dataclass(frozen=True)
class ProgressResult(MetricResult):
    """value = score = the progress ratio; ego_progress_m, expert_progress_m [m] along the expert path."""

    ego_progress_m: float = 0.0
    expert_progress_m: float = 0.0


def _path_line(path_xy) -> LineString | None:
    """The path as a LineString extended straight by PATH_EXTENSION_M at both ends (None: a single point)."""
    pts = distinct_points(path_xy)
    if len(pts) < 2:
        return None
    head, tail = pts[0] - pts[1], pts[-1] - pts[-2]
    head, tail = head / np.linalg.norm(head), tail / np.linalg.norm(tail)
    return LineString(np.concatenate([[pts[0] + PATH_EXTENSION_M * head], pts, [pts[-1] + PATH_EXTENSION_M * tail]]))


def _stations(line: LineString, xy: np.ndarray) -> np.ndarray:
    """(T,) [m] arc-length projection of each point onto `line` (from `_path_line`), searched only near the
    previous one: the first point within PROGRESS_WINDOW_M + its distance from the path's start, each next one
    within PROGRESS_WINDOW_M + 2 x its step of the previous projection (nuPlan follows the route forward)."""
    out = np.empty(len(xy))
    start = np.asarray(line.coords[1])
    s_prev, reach = PATH_EXTENSION_M, PROGRESS_WINDOW_M + float(np.linalg.norm(xy[0] - start))
    for i, p in enumerate(xy):
        if i:
            reach = PROGRESS_WINDOW_M + 2.0 * float(np.linalg.norm(p - xy[i - 1]))
        lo, hi = max(0.0, s_prev - reach), min(line.length, s_prev + reach)
        part = substring(line, lo, hi)
        s_prev = lo + part.project(Point(p)) if part.length > 0 else lo
        out[i] = s_prev
    return out



@per_trace
def ego_progress_along_expert_route(trace: EpisodeTrace) -> ProgressResult | None:
    """nuPlan's ego_progress_along_expert_route, along the expert's world-frame path `trace.expert_xy_m`
    (deviation 4); None without an expert. Computed once per trace (ego_is_making_progress reads it too).

    Ratio: 0 if the ego's progress < -2 m, else min(1, max(ego, 2) / max(expert, 2)); 1 when the path is a
    single point (nuPlan: empty expert route). value = score = the ratio.
    """
    exp_xy = trace.expert_xy_m
    if exp_xy is None:
        return None
    line = _path_line(exp_xy)
    if line is None:
        return ProgressResult("ego_progress_along_expert_route", 1.0, 1.0, 0.0, 0.0)
    s_ego = _stations(line, trace.ego_xy_m)
    s_exp = _stations(line, exp_xy)
    ego, expert = float(s_ego[-1] - s_ego[0]), float(s_exp[-1] - s_exp[0])
    thr = PROGRESS_SCORE_THRESHOLD_M
    ratio = 0.0 if ego < -thr else min(1.0, max(ego, thr) / max(expert, thr))
    return ProgressResult("ego_progress_along_expert_route", ratio, ratio, ego, expert)


METRIC = ScoredMetric("ego_progress_along_expert_route", ego_progress_along_expert_route, Weighted(PROGRESS_WEIGHT))
