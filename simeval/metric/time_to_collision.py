"""nuPlan's time_to_collision_within_bound (weight 5): the time to collision stays above 0.95 s at every frame.

SM/high_level/time_to_collision_within_bound_statistics.yaml, EM/time_to_collision_within_bound.py (paths:
simeval/metric/__init__.py).
"""
from __future__ import annotations

import math

import numpy as np
import shapely

from simeval.geometry import box_corners
from simeval.metric.base import MetricResult, ScoredMetric, Weighted
from simeval.metric.no_at_fault_collisions import ego_collisions
from simeval.metric.trace import EpisodeTrace, per_trace
from simeval.metric.tracks import TrackRows, angles_to, headings

TTC_STEP_S = 0.1  # [s] time_step_size
TTC_HORIZON_S = 3.0  # [s] time_horizon (checked at 0.1 .. 2.9 s: np.arange excludes it)
TTC_LEAST_MIN_S = 0.95  # [s] least_min_ttc: score 1 only if TTC > this at every frame
TTC_STOPPED_SPEED_MPS = 0.005  # [m/s] EM/time_to_collision_within_bound.py: stopped ego -> TTC inf
TTC_AHEAD_ANGLE_RAD = math.radians(30.0)  # EM/time_to_collision_within_bound.py: track "ahead" below this
TTC_BEHIND_ANGLE_RAD = math.radians(150.0)  # EM/time_to_collision_within_bound.py: track "behind" above this
TTC_WEIGHT = 5.0  # AG/closed_loop_*_weighted_average.yaml metric_weights


def _elongated(xy: np.ndarray, yaw, length, width, speed) -> np.ndarray:
    """(...,) Polygons: boxes xy (..., 2) stretched by the distance they travel in TTC_HORIZON_S at `speed`, centred
    at half that displacement (yaw, length, width, speed broadcast to (...))."""
    travel = np.asarray(speed, dtype=np.float64) * TTC_HORIZON_S
    centre = xy + 0.5 * travel[..., None] * headings(np.asarray(yaw, dtype=np.float64))
    return shapely.polygons(box_corners(centre, yaw, length + np.abs(travel), width))


@per_trace
def time_to_collision_per_frame(trace: EpisodeTrace) -> np.ndarray:
    """(T,) [s] nuPlan's time to collision at each frame (inf: none within 2.9 s), read-only, computed once per
    trace (the closed-loop rows' min_ttc_s reads it too).

    0 at a frame with an at-fault collision; inf when the ego is stopped (|v| <= 0.005 m/s) or no track
    qualifies. Tracks: not collided at or before the frame, and ahead (< 30 deg from the ego heading) or, when
    the ego is not within one lane, not behind (<= 150 deg). Prefilter: the boxes elongated by 3 s of travel
    intersect. Ego and tracks move at constant velocity; checked at t = 0.1, 0.2, ..., 2.9 s.
    """
    collisions = ego_collisions(trace)
    first_hit = {c.token: c.frame for c in collisions}
    fault_frames = np.zeros(len(trace), dtype=bool)
    fault_frames[[c.frame for c in collisions if c.at_fault]] = True
    out = np.where(fault_frames, 0.0, np.inf)
    rows = TrackRows.of(trace)
    i = rows.frame  # (N,) each track row's frame, and the ego's state there
    v, xy, yaw = trace.ego_speed_mps[i], trace.ego_xy_m[i], trace.ego_yaw_rad[i]
    angles = angles_to(xy, yaw, rows.xy_m)
    live = np.array([first_hit.get(t, len(trace)) > f for t, f in zip(rows.tokens, i)], dtype=bool)
    relevant = live & ~fault_frames[i] & (np.abs(v) > TTC_STOPPED_SPEED_MPS) & (
        (angles < TTC_AHEAD_ANGLE_RAD) | (~trace.ego_within_one_lane[i] & (angles <= TTC_BEHIND_ANGLE_RAD)))
    cand = np.flatnonzero(relevant)
    L, W = trace.ego_length_m, trace.ego_width_m
    speeds = (rows.velocity_mps[cand] * headings(rows.yaw_rad[cand])).sum(axis=1)  # along each track's heading
    near = shapely.intersects(_elongated(xy[cand], yaw[cand], L, W, v[cand]), _elongated(
        rows.xy_m[cand], rows.yaw_rad[cand], rows.length_m[cand], rows.width_m[cand], speeds))
    keep = cand[near]  # (M,)
    if len(keep):
        times = np.arange(1, int(round(TTC_HORIZON_S / TTC_STEP_S))) * TTC_STEP_S  # (S,) 0.1 .. 2.9
        ego_xy_t = xy[keep][None] + (v[keep][None] * times[:, None])[..., None] * headings(yaw[keep])[None]  # (S, M, 2)
        track_xy_t = rows.xy_m[keep][None] + rows.velocity_mps[keep][None] * times[:, None, None]  # (S, M, 2)
        # only boxes whose circumscribed circles meet can intersect: GEOS tests those pairs alone (the same
        # answers, a fraction of the polygons), with a margin far above the corners' rounding
        reach = 0.5 * (np.hypot(L, W) + np.hypot(rows.length_m[keep], rows.width_m[keep])) + 1e-6  # (M,) [m]
        s_at, m_at = np.nonzero(np.linalg.norm(ego_xy_t - track_xy_t, axis=-1) <= reach[None])  # (K,) each
        hit = np.zeros((len(times), len(keep)), dtype=bool)  # (S, M)
        if len(s_at):
            ego_t = shapely.polygons(box_corners(ego_xy_t[s_at, m_at], yaw[keep][m_at], L, W))  # (K,)
            moved = shapely.polygons(rows.corners_m[keep][m_at]
                                     + (rows.velocity_mps[keep][m_at] * times[s_at, None])[:, None, :])  # (K,)
            hit[s_at, m_at] = shapely.intersects(ego_t, moved)
        first = np.where(hit.any(axis=0), times[hit.argmax(axis=0)], np.inf)  # (M,) each track's first contact
        np.minimum.at(out, i[keep], first)
    out.setflags(write=False)
    return out


def time_to_collision_within_bound(trace: EpisodeTrace) -> MetricResult:
    """nuPlan's time_to_collision_within_bound: 1 if the time to collision is > 0.95 s at every frame, else 0.

    value: [s] the smallest time to collision over the episode (inf: never within the 3 s horizon).
    """
    ttc = time_to_collision_per_frame(trace)
    return MetricResult("time_to_collision_within_bound", float(ttc.min()),
                        1.0 if bool(np.all(ttc > TTC_LEAST_MIN_S)) else 0.0)


METRIC = ScoredMetric("time_to_collision_within_bound", time_to_collision_within_bound, Weighted(TTC_WEIGHT))
