"""A Scene as a `TraceFrame`: its agents in the world frame, its lanes as polygons, the ego's lane and drivable area.

nuPlan's metrics read lane polygons, lane connectivity and a drivable-area layer; a Scene has lane centrelines and
the current lane's successors. The deviations this forces are numbered in simeval/metric/__init__.py (1-3, 8).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Point

from simeval.geometry import agent_to_world, box_corners, drivable_geometry, yaw_agent_to_world
from simeval.metric.trace import EpisodeTrace, TraceFrame, TrackBoxes, WorldMap, trace_from_frames
from simeval.scene import Lane, Scene, all_finite

LANE_HALF_WIDTH_M = 1.75  # [m] a lane polygon's half width where its source gives none: half nuScenes' typical 3.5 m lane (deviation 1)


def lane_half_width_m(width_m: float | None) -> float:
    """[m] half the width of a lane's polygon: its own width's half, LANE_HALF_WIDTH_M where it has none."""
    return LANE_HALF_WIDTH_M if width_m is None else 0.5 * float(width_m)


def lane_heading_rad(lane_xy: np.ndarray, xy) -> float | None:
    """[rad] direction of a lane polyline (N >= 2, 2) at the point xy (2,), both in one frame: that of the segment
    from the lane's point nearest xy to the next one (the last segment at the last point); None when that segment
    has no length."""
    pts = np.asarray(lane_xy, dtype=np.float64)
    return lane_headings_rad(pts, np.array([0, len(pts)]), np.asarray(xy, dtype=np.float64).reshape(1, 2))[0]


def lane_headings_rad(lanes_xy: np.ndarray, bounds: np.ndarray, xy: np.ndarray) -> list[float | None]:
    """`lane_heading_rad(lanes_xy[bounds[k]:bounds[k + 1]], xy[k])` of T polylines (each N >= 2 points) stacked in
    lanes_xy (sum N, 2) [m] and T points xy (T, 2) [m], in one array pass (each element's operations as for one
    lane alone)."""
    counts = np.diff(bounds)  # (T,)
    sq = ((lanes_xy - np.repeat(xy, counts, axis=0)) ** 2).sum(1)  # (sum N,) squared distances
    if all_finite(sq):  # each lane's first nearest point, as argmin finds it
        nearest = np.flatnonzero(sq == np.repeat(np.minimum.reduceat(sq, bounds[:-1]), counts))
        lane_of = np.searchsorted(bounds, nearest, side="right") - 1
        first = nearest[np.concatenate([[True], lane_of[1:] != lane_of[:-1]])]  # (T,)
    else:  # argmin's rule for NaN, lane by lane
        first = np.array([a + int(np.argmin(sq[a:b])) for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist())])
    j = np.minimum(first + 1, bounds[1:] - 1)
    d = lanes_xy[j] - lanes_xy[j - 1]  # (T, 2)
    heading, length = np.arctan2(d[:, 1], d[:, 0]).tolist(), np.hypot(d[:, 0], d[:, 1]).tolist()
    return [h if n >= 1e-9 else None for h, n in zip(heading, length)]


def scene_corner_drivable_distances_m(scene: Scene) -> np.ndarray:
    """(4,) [m] distance of each corner of the Scene's target box (front-left, rear-left, rear-right, front-right)
    to its map's drivable area: 0 inside, inf when the map has none (deviation 3)."""
    area = drivable_geometry(scene.map)
    if area is None:
        return np.full(4, np.inf)
    corners = box_corners((0.0, 0.0), math.pi / 2, scene.target.length_m, scene.target.width_m)  # agent frame
    return shapely.distance(shapely.points(corners), area)


def scene_world_map(scene: Scene) -> WorldMap:
    """The map a Scene's frame is measured against (`scene_frame`: its drivable area, its current, outgoing and
    nearby lanes), moved into the world frame by the Scene's pose."""
    pose = scene.pose
    area = drivable_geometry(scene.map)
    if area is not None:
        area = shapely.transform(area, lambda xy: agent_to_world(xy, pose))
    lanes = {tok: agent_to_world(lane.points, pose) for tok, lane in _lane_candidates(scene) if len(lane.points) >= 2}
    return WorldMap(lanes=tuple(lanes.items()), drivable=area)


def _lane_candidates(scene: Scene) -> list[tuple[str, Lane]]:
    """(token, lane) of the current, outgoing and nearby lanes, in that order."""
    lanes = ([scene.current_lane] if scene.current_lane is not None else []) + list(scene.outgoing_lanes) \
        + list(scene.nearby_lanes)
    return [(lane.token, lane) for lane in lanes]


def _frame_lanes(scene: Scene, corners: np.ndarray, corner_in_drivable: np.ndarray, has_drivable: bool
                 ) -> tuple[bool, Lane | None]:
    """(ego within one lane, the lane containing the ego centre or None) at one frame, agent frame."""
    candidates = _lane_candidates(scene)
    widest = max((lane_half_width_m(lane.width_m) for _, lane in candidates), default=LANE_HALF_WIDTH_M)
    reach = math.hypot(scene.target.length_m / 2, scene.target.width_m / 2) + widest + 1e-6
    origin = Point(0.0, 0.0)
    corner_pts = shapely.points(corners)
    in_token: dict[str, np.ndarray] = {}
    containing: list[tuple[int, float, int, Lane]] = []  # (not the current lane, centreline distance, order, lane)
    current_tok = scene.current_lane.token if scene.current_lane is not None else None
    for k, (tok, lane) in enumerate(candidates):
        line = LineString(lane.points)
        d = line.distance(origin)
        if d > reach:
            continue
        poly = line.buffer(lane_half_width_m(lane.width_m), cap_style="flat")
        inside = shapely.intersects(poly, corner_pts)
        if has_drivable:
            inside = inside & corner_in_drivable
        in_token[tok] = in_token.get(tok, np.zeros(4, dtype=bool)) | inside
        if poly.intersects(origin):  # the current lane first, else the closest centreline
            containing.append((int(not (k == 0 and tok == current_tok)), float(d), k, lane))
    centre_lane = min(containing, key=lambda c: c[:3])[3] if containing else None
    within = any(bool(m.all()) for m in in_token.values())
    if not within and current_tok is not None and current_tok in in_token:
        for nxt in scene.outgoing_lanes:
            if nxt.token in in_token and bool((in_token[current_tok] | in_token[nxt.token]).all()):
                within = True
                break
    return within, centre_lane


def _track_tokens(scene: Scene) -> tuple[str, ...]:
    return tuple(a.token if a.token else f"_{k}" for k, a in enumerate(scene.agents))


def scene_frame(scene: Scene) -> TraceFrame:
    """The TraceFrame of a Scene (the ego = its target): its agents in the world frame (velocity = speed x
    heading, deviation 8), lanes and "within one lane" by deviations 1-2, drivable-area distances by deviation 3."""
    pose, tgt, agents = scene.pose, scene.target, scene.agents
    if agents:
        a_xy = agent_to_world(np.array([a.xy for a in agents]), pose)
        a_yaw = np.atleast_1d(yaw_agent_to_world(np.array([a.yaw_rad for a in agents]), pose))
        a_speed = np.array([a.speed_mps for a in agents])
        tracks = TrackBoxes(
            tokens=_track_tokens(scene), categories=tuple(a.category for a in agents), xy_m=a_xy, yaw_rad=a_yaw,
            length_m=[a.length_m for a in agents], width_m=[a.width_m for a in agents],
            velocity_mps=a_speed[:, None] * np.stack([np.cos(a_yaw), np.sin(a_yaw)], axis=1))
    else:
        tracks = TrackBoxes()
    dist = scene_corner_drivable_distances_m(scene)
    corners = box_corners((0.0, 0.0), math.pi / 2, tgt.length_m, tgt.width_m)  # agent frame
    within, lane = _frame_lanes(scene, corners, dist <= 0.0, has_drivable=bool(np.isfinite(dist).all()))
    current = scene.current_lane
    heading = None if current is None else lane_heading_rad(current.points, (0.0, 0.0))
    return TraceFrame(
        ego_length_m=tgt.length_m, ego_width_m=tgt.width_m, ego_xy_m=(pose.x_m, pose.y_m), ego_yaw_rad=pose.yaw_rad,
        ego_speed_mps=tgt.speed_mps, ego_accel_mps2=tgt.accel_mps2, ego_yaw_rate_radps=tgt.yaw_rate_radps,
        tracks=tracks, ego_corner_drivable_distance_m=dist, ego_within_one_lane=within,
        ego_lane_token=None if lane is None else lane.token,
        ego_lane_xy_m=None if lane is None else agent_to_world(lane.points, pose),
        current_lane_heading_rad=None if heading is None else float(yaw_agent_to_world(heading, pose)))


def episode_trace(scenes: Sequence[Scene], dt_s: float, expert_xy_m=None, speed_limit_mps=None) -> EpisodeTrace:
    """The world-frame trace of an episode from one Scene per frame (the ego = each Scene's target), dt_s [s] apart:
    `trace_from_frames` of each Scene's `scene_frame` (expert_xy_m, speed_limit_mps: as there)."""
    scenes = list(scenes)
    if not scenes:
        raise ValueError("episode_trace: an episode needs at least one Scene")
    return trace_from_frames([scene_frame(s) for s in scenes], dt_s, expert_xy_m, speed_limit_mps)
