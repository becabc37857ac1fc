"""highway-env -> Scene on every highway-env environment, the right-handed frame (left lane change), history."""
from __future__ import annotations

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon

from scenarios.highway import (ENV_NAMES, History, SceneTracker, ego_to_idm, make_env, sim_time_s, vehicle_pose,
                               vehicle_scene)
from simeval.errors import UserError
from simeval.geometry import agent_to_world, wrap_angle
from simeval.representations import DEFAULT_CONFIG, bezier_prompt, rasterize


def _drivable(scene):
    area = shapely.union_all([Polygon(p) for p in scene.map.drivable_area])
    if scene.map.drivable_holes:
        area = area.difference(shapely.union_all([Polygon(h) for h in scene.map.drivable_holes]))
    return area


@pytest.mark.parametrize("name", ENV_NAMES)
def test_scene_of_every_environment(name):
    env = make_env(name)
    env.reset(seed=1)
    tracker = SceneTracker(env, backfill=False)
    tracker.observe()
    for _ in range(15):  # 1.5 s of 0.1 s steps
        env.step(np.zeros(2, dtype=np.float32))
        tracker.observe()
    ego = env.unwrapped.vehicle
    scene = tracker.scene()
    assert scene.target.speed_mps == pytest.approx(ego.speed)
    assert len(scene.target.past_xy) == 3  # 1.5 s driven: 3 past points at 2 Hz
    assert np.all(scene.target.past_xy[:, 1] < 0)  # driving forwards: the past is behind (+y is the heading)
    # the current lane passes under the ego, along its heading
    lane = scene.current_lane.points
    lateral = abs(ego.lane.local_coordinates(ego.position)[1])
    assert shapely.LineString(lane).distance(Point(0.0, 0.0)) == pytest.approx(lateral, abs=0.1)
    assert lane[-1, 1] > lane[0, 1]
    assert any(l.token.startswith(scene.current_lane.token) for l in scene.nearby_lanes)
    # the drivable area covers the ego and every lane centre sample in the window
    area = _drivable(scene)
    assert area.contains(Point(0.0, 0.0))
    inside = [p for l in scene.nearby_lanes for p in l.points if abs(p[0]) < 29 and -14 < p[1] < 44]
    assert np.mean([area.buffer(0.05).contains(Point(p)) for p in inside]) > 0.99
    # other vehicles are where highway-env has them
    for agent in scene.agents:
        obj = next(v for v in env.unwrapped.road.vehicles + env.unwrapped.road.objects
                   if str(tracker.token_of(v)) == agent.token)
        world = agent_to_world(agent.xy, scene.pose)
        assert world == pytest.approx([obj.position[0], -obj.position[1]], abs=1e-6)


def test_left_lane_change_is_on_the_left_of_raster_and_prompt():
    env = make_env("highway-fast-v0", action="meta")
    env.reset(seed=0)
    u = env.unwrapped
    u.road.vehicles = [u.vehicle]
    tracker = SceneTracker(env)
    tracker.observe()
    start_lane = u.vehicle.lane_index
    assert start_lane[2] >= 1, "the test needs a lane on the ego's left"
    scene = tracker.scene()
    left_token = f"{start_lane[0]}->{start_lane[1]}:{start_lane[2] - 1}"
    left = next(l for l in scene.nearby_lanes if l.token == left_token)
    assert np.allclose(left.points[:, 0], -4.0, atol=1e-6)  # highway-env's lane id - 1 is 4 m to the left: x < 0
    raster = rasterize(scene)
    row, col = DEFAULT_CONFIG.agent_pixel
    px_per_m = 1 / DEFAULT_CONFIG.resolution_m_per_px
    left_px = raster[row - 30, int(col - 4 * px_per_m)]
    right_px = raster[row - 30, int(col + 4 * px_per_m)]
    assert left_px.any() and not right_px.any()  # ego in the rightmost lane: road on the left, nothing on the right

    env.step(u.action_type.actions_indexes["LANE_LEFT"])
    tracker.observe()
    for _ in range(4):  # 0.5 s into the lane change
        env.step(u.action_type.actions_indexes["IDLE"])
        tracker.observe()
    mid = tracker.scene()
    assert mid.pose.yaw_rad > 0  # veering left turns counter-clockwise in the right-handed world
    for _ in range(15):  # 2 s after the decision
        env.step(u.action_type.actions_indexes["IDLE"])
        tracker.observe()
    after = tracker.scene()
    assert u.vehicle.lane_index[2] == start_lane[2] - 1
    assert after.current_lane.token == left_token
    assert np.all(after.target.past_xy[:, 0] > 0)  # it came from the right
    prompt = bezier_prompt(after)
    past_rows = prompt.split("sampled at 2 Hertz:")[1].split("\n\n")[0].strip().splitlines()[1:]
    assert past_rows and all(float(r.split("\t")[1]) > 0 for r in past_rows)


def test_history_is_resampled_at_2_hz():
    h = History()
    for k in range(11):  # 0 .. 5 s, one record per 0.5 s, moving 10 m/s along x
        h.record(0.5 * k, 7, (10.0 * 0.5 * k, 0.0), 0.0)
    xy, yaw = h.past(7, 5.0)
    assert xy[:, 0] == pytest.approx([30.0, 35.0, 40.0, 45.0])
    h2 = History()
    for k in range(6):  # one record per second: interpolated at the half seconds
        h2.record(float(k), 1, (float(k), 0.0), 0.0)
    assert h2.past(1, 5.0)[0][:, 0] == pytest.approx([3.0, 3.5, 4.0, 4.5])
    assert len(h2.past(1, 0.0)[0]) == 0 and len(h.past(99, 5.0)[0]) == 0


@pytest.mark.parametrize("headings", [[3.0, 3.1, -3.1, -3.0, -2.9], [0.1, 0.2, -0.0, 0.3, 0.25]])
def test_history_headings_are_interpolated_across_pi_and_without_a_jump(headings):
    """past() unwraps the headings only when one jumps by pi or more (np.unwrap changes nothing otherwise): the
    headings across +-pi are interpolated the short way round, the others as they are."""
    h = History()
    for k, yaw in enumerate(headings):  # one record per second
        h.record(float(k), 3, (float(k), 0.0), yaw)
    _, yaw = h.past(3, 4.0)  # at 2, 2.5, 3, 3.5 s
    unwrapped = np.unwrap(headings)
    expected = wrap_angle(np.interp([2.0, 2.5, 3.0, 3.5], np.arange(5.0), unwrapped))
    np.testing.assert_array_equal(yaw, expected)
    assert np.abs(yaw).max() <= np.pi


def test_a_lane_in_the_window_only_at_its_far_corner_is_kept_and_one_beyond_reach_is_not():
    """_window_lanes skips a lane whose bounding box is out of the window's reach: the farthest corner of the
    window still counts, a lane just beyond it gives nothing."""
    from scenarios.highway.scene import WINDOW_AHEAD_M, WINDOW_HALF_WIDTH_M, LaneSample, _window_lanes
    from simeval.scene import Pose

    pose = Pose(10.0, -4.0, 0.7)
    corner = np.array([-WINDOW_HALF_WIDTH_M, WINDOW_AHEAD_M])  # the far left corner, agent frame
    outward = corner + np.arange(1.0, 20.0)[:, None] * np.array([-1.0, 1.0])  # (19, 2) away from the window
    for pts, kept in ((np.concatenate([[corner + (0.02, -0.02), corner + (0.01, -0.01)], outward]), 1),
                      (outward + (-1.0, 1.0), 0)):
        world = agent_to_world(pts, pose)
        sample = LaneSample(("a", "b", 0), np.arange(len(world), dtype=float), world, world + (0, 2), world - (0, 2))
        assert len(_window_lanes(sample, pose)) == kept


def test_scene_of_another_vehicle_sees_the_ego():
    env = make_env("highway-fast-v0")
    env.reset(seed=2)
    tracker = SceneTracker(env)
    tracker.observe()
    ego = env.unwrapped.vehicle
    other = min((v for v in env.unwrapped.road.vehicles if v is not ego),
                key=lambda v: np.linalg.norm(v.position - ego.position))
    scene = tracker.scene(other)
    assert scene.pose == vehicle_pose(other)
    assert str(tracker.token_of(ego)) in {a.token for a in scene.agents}


def test_idm_takes_over_the_ego():
    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    ego_to_idm(env)
    from highway_env.vehicle.behavior import IDMVehicle

    assert isinstance(env.unwrapped.vehicle, IDMVehicle) and env.unwrapped.vehicle in env.unwrapped.road.vehicles
    env.step(np.array([1.0, 1.0], dtype=np.float32))  # ignored: IDM drives
    assert abs(env.unwrapped.vehicle.heading) < 0.05


def test_bad_names_are_user_errors():
    with pytest.raises(UserError, match="highway-v0"):
        make_env("highway-v9")
    with pytest.raises(UserError, match="continuous or meta"):
        make_env("highway-v0", action="discrete")


def _lanes():
    from highway_env.road.lane import CircularLane, PolyLane, SineLane, StraightLane

    return {
        "straight": StraightLane([0, 0], [30.5, 10], width=3.5),
        "sine": SineLane([0, 0], [40, 0], amplitude=2.0, pulsation=0.2, phase=0.0),
        "circular": CircularLane([0, 0], 20.0, 0.0, np.pi / 2, clockwise=True),
        "poly": PolyLane([[0, 0], [10, 2], [20, 6], [30, 12]], [[0, -2], [10, 0], [20, 4], [30, 10]],
                         [[0, 2], [10, 4], [20, 8], [30, 14]]),
    }


@pytest.mark.parametrize("kind", ["straight", "sine", "circular", "poly"])
def test_every_lane_type_is_sampled_every_metre_with_its_left_on_the_left(kind):
    from scenarios.highway.scene import hw_to_world_xy, sample_lane

    lane = _lanes()[kind]
    smp = sample_lane(lane, ("a", "b", 0))
    assert smp.centre[0] == pytest.approx(hw_to_world_xy(lane.position(0.0, 0.0)))
    assert smp.centre[-1] == pytest.approx(hw_to_world_xy(lane.position(lane.length, 0.0)))
    steps = np.linalg.norm(np.diff(smp.centre, axis=0), axis=1)  # every 1 m of arc length (chords a hair shorter)
    assert steps[:-1] == pytest.approx(1.0, abs=0.01) and steps[-1] <= 1.0 + 1e-6
    direction = np.gradient(smp.centre, axis=0)
    to_left = smp.left - smp.centre
    cross = direction[:, 0] * to_left[:, 1] - direction[:, 1] * to_left[:, 0]
    assert np.all(cross > 0)  # counter-clockwise from the direction of travel: the left in a right-handed world
    widths = np.linalg.norm(smp.left - smp.right, axis=1)
    assert widths == pytest.approx([lane.width_at(s) for s in smp.s_m], rel=1e-6)


def test_vehicles_spawned_moving_get_a_constant_velocity_past():
    env = make_env("highway-fast-v0", action="continuous")
    env.reset(seed=2)
    tracker = SceneTracker(env)
    tracker.observe()
    scene = tracker.scene()
    v = env.unwrapped.vehicle.speed
    past = scene.target.past_xy
    assert len(past) == 4  # a full 2 s at 2 Hz right after the reset
    expected_y = -v * np.array([2.0, 1.5, 1.0, 0.5])  # straight behind (+y is the heading), at the current speed
    np.testing.assert_allclose(past[:, 1], expected_y, atol=1e-6)
    np.testing.assert_allclose(past[:, 0], 0.0, atol=1e-6)
    assert all(len(a.past_xy) == 4 for a in scene.agents)
    env.step(np.zeros(2, dtype=np.float32))
    tracker.observe()
    assert len(tracker.scene().target.past_xy) == 4  # the real record takes over from there


def _drive(env, tracker, steps: int) -> None:
    for _ in range(steps):
        env.step(np.zeros(2, dtype=np.float32))
        tracker.observe()


def _driven(env_name: str, steps: int):
    """(env, its SceneTracker) after seed 0's reset, the ego handed to IDM and `steps` steps observed."""
    env = make_env(env_name)
    env.reset(seed=0)
    ego_to_idm(env)
    tracker = SceneTracker(env)
    tracker.observe()
    _drive(env, tracker, steps)
    return env, tracker


def test_the_scene_map_holds_every_lane_in_the_window():
    # intersection-v0, seed 0, 4.1 s: a union of the Scene's 20 rotated lane footprints once lost two lanes (2730 of
    # the road's 3530 m^2); the Scene's map is now the road's drivable area (the frames' own) cut to the window
    env, tracker = _driven("intersection-v0", 41)
    scene = tracker.scene()
    window = shapely.box(-29.0, -14.0, 29.0, 44.0)
    # each lane's footprint, a little narrower than the lane (the centreline buffered): all of it drivable
    footprints = shapely.union_all([shapely.LineString(lane.points).buffer(lane.width_m / 2 - 0.05, cap_style="flat")
                                    for lane in scene.nearby_lanes]).intersection(window)
    assert footprints.difference(_drivable(scene)).area < 1e-3


def test_a_kept_road_is_not_reused_for_another_road():
    # the tracker keeps the road's drivable area and lane samples per network: after a reset onto another road
    # (another lane count) its Scenes and rasters are those of a tracker that never saw the first road
    env = make_env("highway-fast-v0")
    tracker = SceneTracker(env)
    for seed, lanes in ((0, 4), (1, 2)):
        env.unwrapped.config["lanes_count"] = lanes
        env.reset(seed=seed)
        ego_to_idm(env)
        tracker.observe()
        _drive(env, tracker, 5)
        kept = tracker.scene()
        u = env.unwrapped
        scratch = vehicle_scene(u.road, u.vehicle, tracker.history, sim_time_s(u), tracker.token_of)  # no kept road
        assert len(kept.nearby_lanes) == lanes
        assert ([r.tolist() for r in kept.map.drivable_area + kept.map.drivable_holes]
                == [r.tolist() for r in scratch.map.drivable_area + scratch.map.drivable_holes])
        assert ([lane.points.tolist() for lane in kept.nearby_lanes]
                == [lane.points.tolist() for lane in scratch.nearby_lanes])
        np.testing.assert_array_equal(rasterize(kept), rasterize(scratch))
    env.close()


def test_a_kept_road_s_straight_lanes_are_not_reused_for_another_network():
    # the light frame keeps each straight lane's terms per road network: a new network under the same lane indices
    # (the road turned by 1 mrad) gives the frame of a tracker that never saw the first one
    from highway_env.road.road import RoadNetwork

    from scenarios.highway.scene import vehicle_frame

    env, tracker = _driven("highway-fast-v0", 3)
    first = tracker.frame()
    u = env.unwrapped
    u.road.network = RoadNetwork.straight_road_network(u.config["lanes_count"], angle=1e-3)
    kept, scratch = tracker.frame(), vehicle_frame(u.road, u.vehicle, tracker.token_of)  # scratch: nothing kept
    assert kept.ego_lane_token == scratch.ego_lane_token == first.ego_lane_token
    assert not np.array_equal(kept.ego_lane_xy_m, first.ego_lane_xy_m)
    np.testing.assert_array_equal(kept.ego_lane_xy_m, scratch.ego_lane_xy_m)
    assert kept.current_lane_heading_rad == scratch.current_lane_heading_rad
    env.close()


@pytest.mark.parametrize("env_name", ["highway-fast-v0", "roundabout-v0"])
def test_lanes_sampled_together_are_the_lanes_sampled_alone(env_name):
    # sample_lanes samples the straight lanes in one array pass (and their width and bounds): every lane of the
    # network (roundabout-v0: straight, sine and circular ones) bit for bit as sampled alone, with the
    # LaneSample's width and bounds as computed from its own borders
    from scenarios.highway.scene import LaneSample, sample_lanes

    env = make_env(env_name)
    env.reset(seed=0)
    net = env.unwrapped.road.network
    indices = [(a, b, i) for a, tos in net.graph.items() for b, lanes in tos.items() for i in range(len(lanes))]
    stretches = [(net.get_lane(idx), idx, 3.7 * k, 3.7 * k + 60.2) for k, idx in enumerate(indices)]
    together = sample_lanes(stretches)
    for (lane, idx, s_from, s_to), smp in zip(stretches, together):
        alone = sample_lanes([(lane, idx, s_from, s_to)])[0]
        fresh = LaneSample(smp.index, smp.s_m, smp.centre, smp.left, smp.right)  # nothing cached
        for name in ("s_m", "centre", "left", "right"):
            assert np.array_equal(getattr(smp, name), getattr(alone, name)), (idx, name)
        assert smp.width_m == alone.width_m == fresh.width_m and smp.bounds == alone.bounds == fresh.bounds, idx
    assert len(together) >= 3
    env.close()


@pytest.mark.parametrize("env_name", ["roundabout-v0", "racetrack-v0"])
def test_circular_lanes_are_placed_as_their_own_position_bit_for_bit(env_name):
    # _positions restates CircularLane.position's arithmetic for all points at once (array cos / sin): every
    # circular lane's points, centre and off it, equal highway-env's own per-point calls bit for bit
    from highway_env.road.lane import CircularLane

    from scenarios.highway.scene import _positions

    env = make_env(env_name)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    circular = [lane for tos in env.unwrapped.road.network.graph.values() for lanes in tos.values() for lane in lanes
                if type(lane) is CircularLane]
    assert circular
    for lane in circular:
        s, lateral = rng.uniform(-5.0, lane.length + 5.0, 200), rng.uniform(-3.0, 3.0, 200)
        lateral[:20] = 0.0
        own = np.array([lane.position(a, b) for a, b in zip(s, lateral)], dtype=np.float64)
        assert np.array_equal(_positions(lane, s, lateral), own)
    env.close()


def test_history_records_a_whole_observation_when_next_read():
    # record_all keeps observations until the history is read (past) or written (record): the same tracks as
    # recording each object at once, also across the bound on kept observations and a clear
    rng = np.random.default_rng(0)
    at_once, kept = History(), History()
    for step in range(3 * History.MAX_PENDING):
        t = 0.1 * step
        keys = [0, 1, 2] if step % 7 else [0, 2]  # an object missing from some observations
        xy, yaw = rng.normal(size=(len(keys), 2)).tolist(), rng.normal(size=len(keys)).tolist()
        for key, p, h in zip(keys, xy, yaw):
            at_once.record(t, key, p, h)
        kept.record_all(t, keys, xy, yaw)
        assert len(kept._pending) <= History.MAX_PENDING
        if step % 40 == 39:
            for key in (0, 1, 2):
                a, b = at_once.past(key, t), kept.past(key, t)
                assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert kept._pending and kept._tracks != at_once._tracks  # the last observations are not recorded yet
    kept.past(0, t)
    assert not kept._pending and kept._tracks == at_once._tracks
    kept.record_all(99.0, [5], [(1.0, 2.0)], [0.0])
    kept.clear()
    assert kept.past(5, 99.0)[0].shape == (0, 2)  # a clear drops what was not recorded yet
