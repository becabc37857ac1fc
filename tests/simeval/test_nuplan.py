"""nuPlan's closed-loop score: every metric on hand-made scenes whose answer is derived by hand in a comment.

The world: a straight two-lane road along world +x, lane "A" centred on y = 0, lane "B" on y = 3.5 (both
eastbound, LANE_HALF_WIDTH_M = 1.75 -> A covers y in [-1.75, 1.75], B [1.75, 5.25]), drivable area
y in [-1.75, 5.25]. The ego is 4 m x 2 m (corners at x +- 2, y +- 1 about its centre when heading +x).
Scenes are built in the ego's agent frame from world coordinates, exactly as a source would.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point

from simeval.geometry import world_to_agent, yaw_world_to_agent
from simeval.metric import TrackBoxes, closed_loop_score, episode_trace, scene_frame, score_episode
from simeval.metric.comfort import ego_is_comfortable
from simeval.metric.drivable_area_compliance import drivable_area_compliance
from simeval.metric.driving_direction_compliance import (DIRECTION_TIME_HORIZON_S, driving_direction_compliance,
                                                         lane_progress_increments)
from simeval.metric.ego_progress import ego_progress_along_expert_route
from simeval.metric.frames import LANE_HALF_WIDTH_M
from simeval.metric.making_progress import ego_is_making_progress
from simeval.metric.no_at_fault_collisions import ego_collisions, no_ego_at_fault_collisions
from simeval.metric.polyline import polyline, polylines
from simeval.metric.speed_limit_compliance import speed_limit_compliance
from simeval.metric.time_to_collision import time_to_collision_per_frame, time_to_collision_within_bound
from simeval.metric.tracks import collision_group
from simeval.scene import Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent

DT = 0.1
EGO_L, EGO_W = 4.0, 2.0
LANES = (("A", [[-100.0, 0.0], [300.0, 0.0]]), ("B", [[-100.0, 3.5], [300.0, 3.5]]))
ROAD = [[-100.0, -1.75], [300.0, -1.75], [300.0, 5.25], [-100.0, 5.25]]


class Obj(NamedTuple):
    """Another road user in world coordinates."""

    token: str
    x: float
    y: float
    speed: float = 0.0
    yaw: float = 0.0
    category: str = "vehicle.car"
    length: float = 4.0
    width: float = 2.0


def _scene(x, y, yaw=0.0, speed=0.0, accel=0.0, yaw_rate=0.0, objs=(), lanes=LANES, road=ROAD,
           outgoing=()) -> Scene:
    pose = Pose(x, y, yaw)
    lane_objs = tuple(Lane(tok, world_to_agent(np.array(pts, float), pose)) for tok, pts in lanes)
    current = min(lane_objs, key=lambda ln: LineString(ln.points).distance(Point(0, 0))) if lane_objs else None
    out = tuple(Lane(tok, world_to_agent(np.array(pts, float), pose)) for tok, pts in outgoing)
    agents = tuple(OtherAgent(o.category, world_to_agent((o.x, o.y), pose), float(yaw_world_to_agent(o.yaw, pose)),
                              o.length, o.width, speed_mps=o.speed, token=o.token) for o in objs)
    layers = MapLayers(drivable_area=(world_to_agent(np.array(road), pose),)) if road is not None else MapLayers()
    return Scene(TargetAgent("vehicle.car", speed, accel, yaw_rate, EGO_L, EGO_W), pose, current_lane=current,
                 outgoing_lanes=out, nearby_lanes=lane_objs, agents=agents, map=layers)


def _one(**kw):
    """A one-frame episode."""
    return episode_trace([_scene(**kw)], DT)


def _with(trace, expert=None, limits=None):
    """The trace with the episode's context: the expert's path (an (M, 2) array or the expert's trace), the limits."""
    expert = expert.ego_xy_m if hasattr(expert, "ego_xy_m") else expert
    return dataclasses.replace(trace, expert_xy_m=expert, speed_limit_mps=limits)


def _drive(n, speed, x0=0.0, y=0.0, accel=0.0, objs=lambda i: (), dt=DT, **kw):
    """n frames at constant `speed` along +x (negative: reversing), `objs(i)` the other road users at frame i."""
    return episode_trace([_scene(x0 + speed * i * dt, y, speed=speed, accel=accel, objs=objs(i), **kw)
                          for i in range(n)], dt)


# ---------------------------------------------------------------- no_ego_at_fault_collisions


def test_stopped_ego_rear_ended_is_not_at_fault():
    # ego stopped at x=0 (box x in [-2, 2]); a car at x=-3.9 (box [-5.9, -1.9]) overlaps 0.1 m from behind.
    # Rule 1: ego speed 0 <= 0.05 -> STOPPED_EGO -> never at fault -> score 1.
    tr = _one(x=0.0, y=0.0, speed=0.0, objs=[Obj("c", -3.9, 0.0, speed=5.0)])
    res = no_ego_at_fault_collisions(tr)
    assert [(c.kind, c.at_fault) for c in res.collisions] == [("STOPPED_EGO", False)]
    assert (res.value, res.score) == (0.0, 1.0)


def test_moving_ego_hit_from_behind_is_active_rear_not_at_fault():
    # ego at 5 m/s, a faster car overlapping from behind: its centre is 180 deg > 150 deg from the ego
    # heading -> ACTIVE_REAR -> not at fault -> 1.
    tr = _one(x=0.0, y=0.0, speed=5.0, objs=[Obj("c", -3.9, 0.0, speed=8.0)])
    assert [c.kind for c in ego_collisions(tr)] == ["ACTIVE_REAR"]
    assert no_ego_at_fault_collisions(tr).score == 1.0


def test_driving_into_a_stopped_cars_back_is_at_fault():
    # ego at 10 m/s, a car standing (speed 0 <= 0.05) at x=3.9 overlaps the ego's front by 0.1 m.
    # nuPlan's rule 2 (STOPPED_TRACK) comes before rule 4 (ACTIVE_FRONT); both are always at fault:
    # one vehicle, threshold 0 -> max(0, 1 - 1/1) = 0.
    tr = _one(x=0.0, y=0.0, speed=10.0, objs=[Obj("c", 3.9, 0.0, speed=0.0)])
    res = no_ego_at_fault_collisions(tr)
    assert [(c.kind, c.at_fault, c.group) for c in res.collisions] == [("STOPPED_TRACK", True, "vehicle")]
    assert res.score == 0.0
    # the same car crawling at 2 m/s: the front edge (2, 1)->(2, -1) crosses its box [1.9, 5.9] -> ACTIVE_FRONT -> 0
    tr = _one(x=0.0, y=0.0, speed=10.0, objs=[Obj("c", 3.9, 0.0, speed=2.0)])
    assert [c.kind for c in ego_collisions(tr)] == ["ACTIVE_FRONT"]
    assert no_ego_at_fault_collisions(tr).score == 0.0


def test_lateral_touch_is_at_fault_only_when_straddling_lanes():
    # Straddling: ego centre y=1.75, corners at y 0.75 and 2.75. Lane A covers y <= 1.75 (misses 2.75), lane B
    # y >= 1.75 (misses 0.75): not within one lane. A car at (-0.5, 3.65) spans y [2.65, 4.65] (0.1 m overlap)
    # and x [-2.5, 1.5]: its centre is at atan2(1.9, -0.5) = 105 deg (< 150, not rear), the front edge x=2 misses
    # it -> ACTIVE_LATERAL, at fault because not within one lane -> vehicle -> 0.
    tr = _one(x=0.0, y=1.75, speed=10.0, objs=[Obj("c", -0.5, 3.65, speed=10.0)])
    assert not tr.ego_within_one_lane[0]
    res = no_ego_at_fault_collisions(tr)
    assert [(c.kind, c.at_fault) for c in res.collisions] == [("ACTIVE_LATERAL", True)]
    assert res.score == 0.0
    # Inside lane A: ego y=0.2, corners y in [-0.8, 1.2] within [-1.75, 1.75]; the car at (-0.5, 2.1) spans
    # y [1.1, 3.1] -> the same ACTIVE_LATERAL touch, not at fault -> 1.
    tr = _one(x=0.0, y=0.2, speed=10.0, objs=[Obj("c", -0.5, 2.1, speed=10.0)])
    assert tr.ego_within_one_lane[0]
    res = no_ego_at_fault_collisions(tr)
    assert [(c.kind, c.at_fault) for c in res.collisions] == [("ACTIVE_LATERAL", False)]
    assert res.score == 1.0


def test_one_traffic_cone_halves_the_score_and_counts_once():
    # ego at 5 m/s, x = 0, 0.5, 1.0: box [x-2, x+2] overlaps the 0.5 m cone at x=2.2 ([1.95, 2.45]) in all three
    # frames, but only the first frame per track counts. A cone is a static object -> STOPPED_TRACK, at fault;
    # objects have threshold 1: 1 - 1/2 = 0.5.
    cone = Obj("cone", 2.2, 0.0, category="movable_object.trafficcone", length=0.5, width=0.5)
    tr = _drive(3, 5.0, objs=lambda i: [cone])
    res = no_ego_at_fault_collisions(tr)
    assert [(c.frame, c.kind) for c in res.collisions] == [(0, "STOPPED_TRACK")]
    assert (res.value, res.score) == (1.0, 0.5)
    # two cones: 1 - 2/2 = 0
    cone2 = cone._replace(token="cone2", y=0.6)
    assert no_ego_at_fault_collisions(_drive(3, 5.0, objs=lambda i: [cone, cone2])).score == 0.0


def test_hitting_a_pedestrian_is_zero():
    # a walking pedestrian (0.6 m box at x=2.2: [1.9, 2.5]) meets the front edge x=2 -> ACTIVE_FRONT, VRU
    # threshold 0 -> 0.
    ped = Obj("p", 2.2, 0.0, speed=1.0, yaw=math.pi / 2, category="human.pedestrian.adult", length=0.6, width=0.6)
    res = no_ego_at_fault_collisions(_one(x=0.0, y=0.0, speed=10.0, objs=[ped]))
    assert [(c.kind, c.group) for c in res.collisions] == [("ACTIVE_FRONT", "vru")]
    assert res.score == 0.0


def test_collision_groups():
    assert [collision_group(c) for c in ("human.pedestrian.adult", "vehicle.bicycle", "vehicle.car",
                                         "vehicle.bus.rigid", "movable_object.barrier", "static_object.bicycle_rack")] \
        == ["vru", "vru", "vehicle", "vehicle", "object", "object"]


# ---------------------------------------------------------------- drivable_area_compliance


def test_drivable_area_compliance_tolerates_under_0_3_m():
    # road edge y=-1.75; ego centre y=-1.0 -> right corners at y=-2.0, 0.25 m out (< 0.3) -> 1
    res = drivable_area_compliance(_one(x=0.0, y=-1.0))
    assert res.score == 1.0 and res.value == pytest.approx(0.25)
    # centre y=-1.3 -> corners at y=-2.3, 0.55 m out (>= 0.3) -> 0
    res = drivable_area_compliance(_one(x=0.0, y=-1.3))
    assert res.score == 0.0 and res.value == pytest.approx(0.55)
    # no drivable area at all: the distance is undefined -> far -> 0
    assert drivable_area_compliance(_one(x=0.0, y=0.0, road=None)).score == 0.0


def test_a_lane_polygon_is_as_wide_as_its_lane():
    # the 2 m wide ego 0.9 m left of lane A's centreline (lane B 5 m further): its left corners are 1.9 m out, inside
    # a 4 m lane (highway-env's), outside the 3.5 m polygon of a lane whose source gives no width
    lanes = (("A", [[-100.0, 0.0], [300.0, 0.0]]), ("B", [[-100.0, 5.0], [300.0, 5.0]]))
    scene = _scene(0.0, 0.9, lanes=lanes)
    assert not scene_frame(scene).ego_within_one_lane
    wide = dataclasses.replace(scene, current_lane=dataclasses.replace(scene.current_lane, width_m=4.0),
                               nearby_lanes=tuple(dataclasses.replace(ln, width_m=4.0) for ln in scene.nearby_lanes))
    assert scene_frame(wide).ego_within_one_lane and scene_frame(wide).ego_lane_token == "A"
    with pytest.raises(ValueError, match="width_m"):
        Lane("A", np.array([[0.0, 0.0], [1.0, 0.0]]), width_m=0.0)


# ---------------------------------------------------------------- driving_direction_compliance


def test_reversing_3_m_within_one_second_is_half():
    # 11 frames reversing 0.3 m per frame along lane A: increments 0, -0.3 x 10; the window at i=10 covers
    # increments 0..10 -> -3.0 m; 2 <= 3 < 6 -> 0.5
    res = driving_direction_compliance(_drive(11, -3.0))
    assert res.value == pytest.approx(3.0) and res.score == 0.5
    # reversing 7 m in 1 s -> 7 >= 6 -> 0; driving forward -> max backward motion 0 -> 1
    assert driving_direction_compliance(_drive(11, -7.0)).score == 0.0
    assert driving_direction_compliance(_drive(11, 10.0)).score == 1.0


def test_direction_window_holds_eleven_increments():
    # reversing 0.19 m per frame for 20 frames: nuPlan sums increments [i-10, i] (11 of them) -> 2.09 m >= 2 -> 0.5
    # (a 10-increment window would give 1.9 m -> 1)
    res = driving_direction_compliance(_drive(21, -1.9))
    assert res.value == pytest.approx(11 * 0.19) and res.score == 0.5


def _relabelled(trace, labels):
    """The trace with the ego's lane at frame i renamed labels[i] (None: off every lane, no centreline)."""
    tokens = tuple(labels)
    lanes = tuple(None if tok is None else xy for tok, xy in zip(tokens, trace.ego_lane_xy_m))
    return dataclasses.replace(trace, ego_lane_tokens=tokens, ego_lane_xy_m=lanes)


def test_direction_zeroes_the_entry_into_a_new_lane_and_the_frame_after_it():
    # reversing 0.3 m per frame, lane A for frames 0-4, lane B (the same centreline) from frame 5: nuPlan's
    # _extract_metric gives 0 at the entry (frame 5) and at frame 6 (its last projection was reset at entry), so
    # increments 0, -0.3 x 4, 0, 0, -0.3 x 4 -> 2.4 m; zeroing the entry frame alone would give 2.7 m
    tr = _relabelled(_drive(11, -3.0), ["A"] * 5 + ["B"] * 6)
    assert lane_progress_increments(tr) == pytest.approx([0.0] + [-0.3] * 4 + [0.0, 0.0] + [-0.3] * 4)
    assert driving_direction_compliance(tr).value == pytest.approx(2.4)


def test_direction_bridges_a_frame_off_every_lane_in_the_same_lane():
    # off every lane at frame 5, back in lane A at frame 6: nuPlan keeps the lane and its last projection (frame 4),
    # so frame 6 gets the 0.6 m since then: 0, -0.3 x 4, 0, -0.6, -0.3 x 4 -> 3.0 m
    tr = _relabelled(_drive(11, -3.0), ["A"] * 5 + [None] + ["A"] * 5)
    assert lane_progress_increments(tr) == pytest.approx([0.0] + [-0.3] * 4 + [0.0, -0.6] + [-0.3] * 4)
    assert driving_direction_compliance(tr).value == pytest.approx(3.0)


def test_direction_skips_a_frame_whose_centreline_is_one_point():
    # frame 5's centreline repeats one point (no line to project onto): it is neither projected nor the last
    # projection, so frame 6 gets the 0.6 m since frame 4, as a frame off every lane would
    tr = _drive(11, -3.0)
    lanes = list(tr.ego_lane_xy_m)
    lanes[5] = np.array([[0.0, 0.0], [0.0, 0.0]])
    tr = dataclasses.replace(tr, ego_lane_xy_m=tuple(lanes))
    assert lane_progress_increments(tr) == pytest.approx([0.0] + [-0.3] * 4 + [0.0, -0.6] + [-0.3] * 4)


def test_polylines_are_the_polyline_of_each_path():
    paths = [np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 1.0]]), np.array([[3.0, 3.0], [3.0, 3.0]]),
             np.zeros((0, 2)), np.array([[0.0, 0.0], [0.0, 1e-12], [5.0, 5.0]]), np.array([[1.0, 2.0], [3.0, 4.0]])]
    got, want = polylines(paths), [polyline(p) for p in paths]
    assert [g is None for g in got] == [w is None for w in want] == [False, True, True, False, False]
    for g, w in zip(got, want):
        if w is not None:
            assert shapely.get_coordinates(g).tobytes() == shapely.get_coordinates(w).tobytes()
    assert polylines([]) == []


def test_direction_window_follows_dt():
    # dt = 0.5 s: n = int(1 / 0.5) = 2, windows of 3 increments; reversing 0.7 m per frame -> 2.1 m -> 0.5
    tr = _drive(6, -1.4, dt=0.5)
    assert int(DIRECTION_TIME_HORIZON_S / tr.dt_s) == 2
    res = driving_direction_compliance(tr)
    assert res.value == pytest.approx(2.1) and res.score == 0.5


# ---------------------------------------------------------------- progress


def _expert_path(length_m, n=31):
    return np.stack([np.linspace(0.0, length_m, n), np.zeros(n)], axis=1)


def test_progress_ratio_along_expert_path():
    # expert drives 30 m; the ego 15 m (31 frames at 5 m/s) -> 15 / 30 = 0.5
    tr = _drive(31, 5.0)
    res = ego_progress_along_expert_route(_with(tr, _expert_path(30.0)))
    assert res.ego_progress_m == pytest.approx(15.0) and res.expert_progress_m == pytest.approx(30.0)
    assert res.score == pytest.approx(0.5)
    # the expert against its own path -> 1
    expert = _drive(31, 10.0)
    assert ego_progress_along_expert_route(_with(expert, expert)).score == pytest.approx(1.0)
    # reversing 3 m: progress -3 < -2 -> 0
    assert ego_progress_along_expert_route(_with(_drive(11, -3.0), _expert_path(30.0))).score == 0.0
    # both move 1 m: max(1, 2) / max(1, 2) = 1
    assert ego_progress_along_expert_route(_with(_drive(11, 1.0), _expert_path(1.0))).score == pytest.approx(1.0)
    # a standing expert (a single point: empty route) -> 1
    assert ego_progress_along_expert_route(_with(_drive(11, 1.0), np.zeros((5, 2)))).score == 1.0


def test_progress_along_a_u_turn_does_not_jump_to_the_return_leg():
    # the expert drives 30 m east on y=0, 1 m north, 30 m back on y=1 (61 m). An ego driving 0.6 m left of the
    # outbound leg to x=28 has progressed 28 m; projected onto the whole path, (28, 0.6) is nearer the return leg
    # (0.4 m) and would read s = 33 m, and the start (0, 0.6) would read s = 61 m.
    out = np.stack([np.linspace(0, 30, 31), np.zeros(31)], axis=1)
    back = np.stack([np.linspace(30, 0, 31), np.ones(31)], axis=1)
    path = np.concatenate([out, back])
    assert LineString(path).project(Point(28.0, 0.6)) == pytest.approx(33.0)
    res = ego_progress_along_expert_route(_with(_drive(15, 20.0, y=0.6), path))  # x = 0, 2, .., 28
    assert res.ego_progress_m == pytest.approx(28.0)
    assert res.expert_progress_m == pytest.approx(61.0)
    assert res.score == pytest.approx(28.0 / 61.0)


def test_ego_standing_still_makes_no_progress_and_scores_zero():
    # the ego stands still while the expert drives 30 m: ratio max(0, 2) / 30 = 0.067 < 0.2 -> making progress 0,
    # a multiplier -> score 0
    tr = _drive(31, 0.0)
    res = ego_is_making_progress(_with(tr, _expert_path(30.0)))
    assert res.value == pytest.approx(2 / 30) and res.score == 0.0
    assert score_episode(_with(tr, _expert_path(30.0))).score == 0.0
    # 9 m of 30: 0.3 >= 0.2 -> 1
    assert ego_is_making_progress(_with(_drive(31, 3.0), _expert_path(30.0))).score == 1.0


# ---------------------------------------------------------------- time_to_collision_within_bound


def test_ttc_to_a_standing_car_ahead():
    # a car standing 10.5 m ahead (gap between the boxes 10.5 - 2 - 2 = 6.5 m). At 10 m/s the ego front passes
    # 8.5 m between t = 0.6 (8.0) and 0.7 s (9.0): TTC = 0.7 s <= 0.95 -> 0
    tr = _one(x=0.0, y=0.0, speed=10.0, objs=[Obj("c", 10.5, 0.0)])
    res = time_to_collision_within_bound(tr)
    assert res.value == pytest.approx(0.7) and res.score == 0.0
    # at 2 m/s the gap takes 3.25 s > 2.9 s (and the 3 s-elongated boxes [-2, 8] / [8.5, 12.5] do not meet) -> 1
    res = time_to_collision_within_bound(_one(x=0.0, y=0.0, speed=2.0, objs=[Obj("c", 10.5, 0.0)]))
    assert res.value == math.inf and res.score == 1.0


def test_ttc_counts_boxes_that_meet_corner_to_corner():
    # a car standing at (11, 2): its rear-right corner (9, 1) meets the ego's front-left corner (2 + 10 t, 1) at
    # t = 0.7 s, where the centres are exactly the two half-diagonals apart (the closest two boxes' circumscribed
    # circles can be while the boxes meet): TTC 0.7 s
    res = time_to_collision_within_bound(_one(x=0.0, y=0.0, speed=10.0, objs=[Obj("c", 11.0, 2.0)]))
    assert res.value == pytest.approx(0.7) and res.score == 0.0


def test_ttc_ignores_stopped_ego_tracks_behind_and_no_tracks():
    # stopped ego (0.004 <= 0.005 m/s) -> inf even with a car 6 m ahead
    assert time_to_collision_within_bound(_one(x=0.0, y=0.0, speed=0.004, objs=[Obj("c", 6.0, 0.0)])).score == 1.0
    # a car 8 m behind closing at 15 m/s would hit in ~0.3 s, but it is behind (180 deg) and the ego is in its lane
    behind = _one(x=0.0, y=0.0, speed=5.0, objs=[Obj("c", -8.0, 0.0, speed=20.0)])
    assert time_to_collision_within_bound(behind).score == 1.0
    assert time_to_collision_within_bound(_one(x=0.0, y=0.0, speed=5.0)).value == math.inf


def test_ttc_counts_side_tracks_only_when_not_within_one_lane():
    # a car at (6, 6) crossing southwards at 5 m/s, box x [5, 7], y [4 - 5t, 8 - 5t]; ego at 10 m/s along +x.
    # In lane A (centre y=0): the car is at atan2(6, 6) = 45 deg > 30 -> not ahead, and the ego is within one lane
    # -> ignored -> 1 (it would otherwise be hit at t = 0.6 s).
    crossing = Obj("x", 6.0, 6.0, speed=5.0, yaw=-math.pi / 2)
    assert time_to_collision_within_bound(_one(x=0.0, y=0.0, speed=10.0, objs=[crossing])).score == 1.0
    # Straddling (centre y=1.75, box y [0.75, 2.75]): the car at atan2(4.25, 6) = 35 deg <= 150 counts; the boxes
    # meet once x overlaps (10t + 2 >= 5) and y overlaps (4 - 5t <= 2.75): t = 0.3-0.4 s -> 0
    res = time_to_collision_within_bound(_one(x=0.0, y=1.75, speed=10.0, objs=[crossing]))
    assert res.value <= 0.4 + 1e-9 and res.score == 0.0


def test_ttc_is_zero_at_an_at_fault_collision_and_then_ignores_that_track():
    # frame 0: the ego (10 m/s) overlaps a standing car -> at fault -> TTC 0 there; frame 1: the same track is
    # excluded from then on -> inf
    tr = episode_trace([_scene(0.0, 0.0, speed=10.0, objs=[Obj("c", 3.9, 0.0)]),
                        _scene(1.0, 0.0, speed=10.0, objs=[Obj("c", 3.9, 0.0)])], DT)
    assert time_to_collision_per_frame(tr).tolist() == [0.0, math.inf]


# ---------------------------------------------------------------- speed_limit_compliance


def test_speed_limit_compliance():
    # 11 frames (T = 1.0 s), limit 10 m/s. 12.23 m/s throughout: sum(over) dt = 11 * 2.23 * 0.1;
    # / (2.23 * 1.0) = 1.1 -> max(0, 1 - 1.1) = 0
    tr = _drive(11, 12.23)
    assert speed_limit_compliance(_with(tr, limits=np.full(11, 10.0))).score == 0.0
    # 2.23 m/s over for half the episode (5 of the 10 intervals' worth: 5 frames) -> 5 * 2.23 * 0.1 / 2.23 = 0.5
    speeds = [12.23] * 5 + [10.0] * 6
    tr = episode_trace([_scene(float(i), 0.0, speed=v) for i, v in enumerate(speeds)], DT)
    res = speed_limit_compliance(_with(tr, limits=[10.0] * 11))
    assert res.score == pytest.approx(0.5) and res.value == pytest.approx(2.23 / 2)
    # no limit (None, NaN, None entries) -> no violation -> 1
    assert speed_limit_compliance(tr).score == 1.0
    assert speed_limit_compliance(_with(tr, limits=np.full(11, np.nan))).score == 1.0
    assert speed_limit_compliance(_with(tr, limits=[None] * 5 + [10.0] * 6)).score == 1.0
    with pytest.raises(ValueError, match="11 limits"):
        _with(tr, limits=[10.0] * 3)


# ---------------------------------------------------------------- ego_is_comfortable


def test_comfort_constant_speed_straight_and_hard_braking():
    # constant 10 m/s straight: every signal is 0 -> all checks pass -> 1
    res = ego_is_comfortable(_drive(20, 10.0))
    assert res.score == 1.0 and res.failed_checks == ()
    # braking at 6 m/s^2 from 12 m/s: smoothed lon accel -6 < -4.05 -> 0 (the constant deceleration has no jerk)
    scenes = [_scene(12.0 * i * DT - 3.0 * (i * DT) ** 2, 0.0, speed=12.0 - 6.0 * i * DT, accel=-6.0)
              for i in range(20)]
    res = ego_is_comfortable(episode_trace(scenes, DT))
    assert res.score == 0.0 and res.failed_checks == ("ego_lon_acceleration",)


def test_comfort_turning_too_fast():
    # a circle at 5 m/s with yaw rate 1.2 rad/s: |yaw rate| 1.2 >= 0.95 and lateral accel 5 * 1.2 = 6 >= 4.89 -> 0
    r = 5.0 / 1.2
    scenes = []
    for i in range(20):
        a = 1.2 * i * DT
        scenes.append(_scene(r * math.sin(a), r * (1 - math.cos(a)), yaw=a, speed=5.0, yaw_rate=1.2))
    res = ego_is_comfortable(episode_trace(scenes, DT))
    assert res.score == 0.0 and set(res.failed_checks) == {"ego_lat_acceleration", "ego_yaw_rate"}


def _braking_pulse(first: int, frames: int, n: int = 80, speed: float = 25.0) -> list[Scene]:
    """n frames at `speed` along +x, braking at -2 m/s^2 (nuPlan IDM's decel_max) over `frames` frames from `first`."""
    accel = np.zeros(n)
    accel[first:first + frames] = -2.0
    v = speed + np.concatenate([[0.0], np.cumsum(accel[:-1]) * DT])
    x = np.concatenate([[0.0], np.cumsum(v[:-1]) * DT])
    return [_scene(float(x[i]), 0.0, speed=float(v[i]), accel=float(accel[i])) for i in range(n)]


def test_comfort_counts_a_braking_pulse_at_the_first_frames_as_jerk_and_the_same_pulse_later_not():
    """nuPlan's lon jerk is the Savitzky-Golay derivative (window 15, order 2, scipy's 'interp' ends) of the
    smoothed acceleration: at the episode's start it is the slope of a parabola fitted to the first 15 frames, so a
    1.1 s pulse at -2 m/s^2 from frame 1 reads -4.7 m/s^3 at frame 0 (bound 4.13: fails), a 1.5 s one -2.8, and
    the 1.1 s pulse mid-episode at most 2.0. highway-env's lane-idm seed 1 at 5 / 10 Hz against 2 Hz
    (docs/results.md "Replanning rate and tracker")."""
    assert ego_is_comfortable(episode_trace(_braking_pulse(1, 11), DT)).failed_checks == ("ego_lon_jerk",)
    assert ego_is_comfortable(episode_trace(_braking_pulse(1, 15), DT)).score == 1.0
    assert ego_is_comfortable(episode_trace(_braking_pulse(40, 11), DT)).score == 1.0


def test_comfort_needs_four_frames():
    assert ego_is_comfortable(_drive(3, 10.0)) is None
    assert ego_is_comfortable(_drive(4, 10.0)).score == 1.0


# ---------------------------------------------------------------- the score


ALL_ONE = {n: 1.0 for n in ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                            "driving_direction_compliance", "ego_progress_along_expert_route",
                            "time_to_collision_within_bound", "speed_limit_compliance", "ego_is_comfortable")}
MULTIPLIERS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
               "driving_direction_compliance")


def test_score_combinations():
    assert closed_loop_score(ALL_ONE) == 1.0
    # two 0.5 multipliers: 0.5 * 0.5 * 16/16 = 0.25
    two_halves = {**ALL_ONE, "no_ego_at_fault_collisions": 0.5, "driving_direction_compliance": 0.5}
    assert closed_loop_score(two_halves) == pytest.approx(0.25)
    # progress 0.5, ttc 1, speed None (dropped), comfort 0: (5 * 0.5 + 5 * 1 + 2 * 0) / (5 + 5 + 2) = 7.5 / 12
    mixed = {**ALL_ONE, "ego_progress_along_expert_route": 0.5, "speed_limit_compliance": None,
             "ego_is_comfortable": 0.0}
    assert closed_loop_score(mixed) == pytest.approx(0.625)
    # weights: speed only 0 and comfort 1 -> (4 * 0 + 2 * 1) / 6 = 1/3
    assert closed_loop_score({"speed_limit_compliance": 0.0, "ego_is_comfortable": 1.0}) == pytest.approx(1 / 3)
    # no weighted metric -> the weighted part is 0
    assert closed_loop_score({n: 1.0 for n in MULTIPLIERS}) == 0.0


def test_score_episode_of_a_clean_drive_is_one_and_a_crash_is_zero():
    # 31 frames at 10 m/s in lane A, the expert on the same path: every metric 1 -> 1
    tr = _drive(31, 10.0)
    res = score_episode(_with(tr, tr))
    assert res.score == pytest.approx(1.0)
    assert res.values == pytest.approx(ALL_ONE)
    # the same drive into a car standing at x=20: at-fault vehicle collision -> 0
    tr = _drive(31, 10.0, objs=lambda i: [Obj("c", 20.0, 0.0)])
    res = score_episode(_with(tr, _drive(31, 10.0)))
    assert res.values["no_ego_at_fault_collisions"] == 0.0 and res.score == 0.0
    # without an expert the progress metrics are dropped; a 0.5 speed score then gives 4 * 0.5 + 5 + 2 over 11
    speeds = [12.23] * 5 + [10.0] * 6
    tr = episode_trace([_scene(float(i), 0.0, speed=v) for i, v in enumerate(speeds)], DT)
    res = score_episode(_with(tr, limits=[10.0] * 11))
    assert res.values["ego_progress_along_expert_route"] is None and res.values["ego_is_making_progress"] is None
    assert res.score == pytest.approx((4 * 0.5 + 5 + 2) / 11)


# ---------------------------------------------------------------- the trace from real Scenes


def test_episode_trace_from_scenes_on_a_rotated_road():
    # a straight two-lane road heading 0.5 rad; the ego drives lane A at 10 m/s, a car 20 m ahead at 5 m/s
    th = 0.5
    d, n = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
    lane_a = np.array([d * -50.0, d * 150.0])
    lane_b = lane_a + 3.5 * n
    road = np.array([d * -50 - 1.75 * n, d * 150 - 1.75 * n, d * 150 + 5.25 * n, d * -50 + 5.25 * n])
    lanes = (("A", lane_a), ("B", lane_b))
    scenes, car_xy = [], []
    for i in range(11):
        ego = d * 10.0 * i * DT
        car = d * (20.3 + 5.0 * i * DT)
        car_xy.append(car)
        scenes.append(_scene(*ego, yaw=th, speed=10.0, lanes=lanes, road=road,
                             objs=[Obj("car", *car, speed=5.0, yaw=th)]))
    tr = episode_trace(scenes, DT)
    assert len(tr) == 11 and tr.dt_s == DT and (tr.ego_length_m, tr.ego_width_m) == (EGO_L, EGO_W)
    np.testing.assert_allclose(tr.ego_xy_m, [(s.pose.x_m, s.pose.y_m) for s in scenes])
    np.testing.assert_allclose(tr.ego_yaw_rad, th)
    np.testing.assert_allclose(np.concatenate([t.xy_m for t in tr.tracks]), car_xy, atol=1e-9)
    np.testing.assert_allclose(np.concatenate([t.yaw_rad for t in tr.tracks]), th, atol=1e-12)
    np.testing.assert_allclose(tr.tracks[0].velocity_mps, [5.0 * d], atol=1e-12)
    assert tr.tracks[0].tokens == ("car",) and tr.tracks[0].categories == ("vehicle.car",)
    assert tr.ego_within_one_lane.all() and tr.ego_corner_in_drivable.all()
    assert tr.ego_lane_tokens == ("A",) * 11
    np.testing.assert_allclose(tr.ego_lane_xy_m[5], lane_a, atol=1e-9)
    # lane progress 1 m per frame; closing at 5 m/s, the box gap 16.3 m at frame 0 (3.26 s: none within 2.9 s)
    # shrinks to 11.3 m at frame 10: first overlap at 2.3 s > 0.95 -> 1
    np.testing.assert_allclose(lane_progress_increments(tr), [0.0] + [1.0] * 10, atol=1e-9)
    ttc = time_to_collision_per_frame(tr)
    assert ttc[0] == math.inf and ttc[-1] == pytest.approx(2.3)
    assert time_to_collision_within_bound(tr).score == 1.0
    # the same road, ego straddling the lane line: not within one lane
    straddle = episode_trace([_scene(*(1.75 * n), yaw=th, lanes=lanes, road=road)], DT)
    assert not straddle.ego_within_one_lane[0]
    # frozen, read-only
    with pytest.raises(dataclasses.FrozenInstanceError):
        tr.dt_s = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        tr.ego_xy_m[0, 0] = 1.0


def test_within_one_lane_across_a_lane_and_its_successor():
    # lane A1 ends at x=0 where its outgoing lane A2 begins; the ego centred at x=0 has its rear corners in A1
    # and front corners in A2 -> within one lane (connected); with A2 only a nearby lane -> not
    a1, a2 = ("A1", [[-100.0, 0.0], [0.0, 0.0]]), ("A2", [[0.0, 0.0], [100.0, 0.0]])
    tr = _one(x=0.0, y=0.0, lanes=(a1, a2), outgoing=(a2,))
    assert tr.ego_within_one_lane[0]
    tr = _one(x=0.0, y=0.0, lanes=(a1, a2))
    assert not tr.ego_within_one_lane[0]
    # a lane polygon is the centreline buffered by 1.75 m: a corner 1.8 m from it is outside
    assert LANE_HALF_WIDTH_M == 1.75
    assert not _one(x=10.0, y=0.8, lanes=(LANES[0],)).ego_within_one_lane[0]  # corner at y = 1.8


def test_trace_validation():
    with pytest.raises(ValueError, match="at least one Scene"):
        episode_trace([], DT)
    with pytest.raises(ValueError, match="categories"):
        TrackBoxes(tokens=("a",), categories=(), xy_m=[[0, 0]], yaw_rad=[0], length_m=[1], width_m=[1],
                   velocity_mps=[[0, 0]])
    # the per-step constructor of arrays checked by the caller keeps the names' checks and the shapes'
    one, two = np.zeros(1), np.zeros((1, 2))
    with pytest.raises(ValueError, match="categories"):
        TrackBoxes.of_checked_arrays(("a",), (), two, one, one, one, two)
    with pytest.raises(ValueError, match="unique"):
        TrackBoxes.of_checked_arrays(("a", "a"), ("c", "c"), np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.zeros(2),
                                     np.zeros((2, 2)))
    with pytest.raises(ValueError, match="expected shapes"):
        TrackBoxes.of_checked_arrays(("a",), ("c",), two, one, one, np.zeros(2), two)
    boxes = TrackBoxes.of_checked_arrays(("a",), ("c",), two, one, one, one, two)
    assert len(boxes) == 1 and not boxes.xy_m.flags.writeable
    with pytest.raises(ValueError, match="dt_s"):
        episode_trace([_scene(0.0, 0.0)], 0.0)
