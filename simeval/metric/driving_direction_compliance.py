"""nuPlan's driving_direction_compliance (a multiplier): how far the ego drives backwards along its lane in ~1 s.

SM/high_level/driving_direction_compliance_statistics.yaml (paths: simeval/metric/__init__.py).
"""
from __future__ import annotations

import numpy as np
import shapely

from simeval.metric.base import MetricResult, Multiplier, ScoredMetric
from simeval.metric.polyline import polylines
from simeval.metric.trace import EpisodeTrace

DIRECTION_COMPLIANCE_THRESHOLD_M = 2.0  # [m] driving_direction_compliance_threshold: below -> 1
DIRECTION_VIOLATION_THRESHOLD_M = 6.0  # [m] driving_direction_violation_threshold: below -> 0.5, else 0
DIRECTION_TIME_HORIZON_S = 1.0  # [s] time_horizon


def lane_progress_increments(trace: EpisodeTrace) -> np.ndarray:
    """(T,) [m] per-frame progress of the ego centre along the lane containing it, as nuPlan's
    driving_direction_compliance `_extract_metric` computes it: the change of its arc-length projection onto that
    lane's centreline since the last frame it was projected in that lane. 0 off every lane (which keeps the lane
    and its last projection), when the projection is exactly 0, on the first frame in a new lane and on the frame
    after it (nuPlan resets its last projection on entry and only sets it on the next frame in the lane), and at the
    first frame (in a lane: the one after it gives the first increment). Both positions are projected onto the
    current frame's centreline (a source may crop lanes per frame)."""
    inc = np.zeros(len(trace))
    tokens = trace.ego_lane_tokens
    lane = tokens[0] if len(trace) else None  # nuPlan's prev_route_obj_id
    last: int | None = None  # the frame of nuPlan's prev_distance_to_start
    frames, lasts, lines = [], [], []  # each frame projected in its lane, its last one (-1: none), its centreline
    lanes = polylines([xy for xy in trace.ego_lane_xy_m if xy is not None])
    centrelines = iter(lanes)  # frame by frame, those with a lane
    for i, tok in enumerate(tokens):
        if tok is None:
            continue
        line = next(centrelines)
        if lane is not None and tok == lane:
            if line is None:
                continue
            frames.append(i)
            lasts.append(-1 if last is None else last)
            lines.append(line)
            last = i
        else:  # entering a lane: nuPlan forgets the last projection
            lane, last = tok, None
    if not frames:
        return inc
    # which frames are projected does not depend on the projections: all of them in two GEOS calls, the same
    # values as one call per frame
    frames, lasts, lines = np.array(frames), np.array(lasts), np.array(lines, dtype=object)
    s = shapely.line_locate_point(lines, shapely.points(trace.ego_xy_m[frames]))
    step = (lasts >= 0) & (s != 0.0)
    inc[frames[step]] = s[step] - shapely.line_locate_point(lines[step], shapely.points(trace.ego_xy_m[lasts[step]]))
    return inc


def _backward_windows_m(trace: EpisodeTrace) -> np.ndarray:
    """(T,) [m] the lane progress summed over each frame's window of n + 1 increments, n = int(1 s / dt)."""
    inc = lane_progress_increments(trace)
    n = int(DIRECTION_TIME_HORIZON_S / trace.dt_s + 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(inc)])
    return np.array([cum[i + 1] - cum[max(0, i - n)] for i in range(len(inc))])


def _direction_score(m):
    """1 below 2 m of backward progress, 0.5 below 6 m, else 0 (numbers or arrays)."""
    return np.where(m < DIRECTION_COMPLIANCE_THRESHOLD_M, 1.0, np.where(m < DIRECTION_VIOLATION_THRESHOLD_M, 0.5, 0.0))


def driving_direction_compliance(trace: EpisodeTrace) -> MetricResult:
    """nuPlan's driving_direction_compliance: m = |min_i sum(increments[i - n .. i])|, n = int(1 s / dt)
    (n + 1 increments per window); score 1 if m < 2 m, 0.5 if m < 6 m, else 0. value: m [m], the largest
    backward progress along the lane within about one second."""
    m = abs(float(_backward_windows_m(trace).min()))
    return MetricResult("driving_direction_compliance", m, float(_direction_score(m)))


def running_driving_direction_compliance(trace: EpisodeTrace) -> np.ndarray:
    """(T,) driving_direction_compliance on the first k + 1 frames at each frame k (the windows are causal)."""
    return _direction_score(np.abs(np.minimum.accumulate(_backward_windows_m(trace))))


METRIC = ScoredMetric("driving_direction_compliance", driving_direction_compliance, Multiplier(),
                      running_driving_direction_compliance)
