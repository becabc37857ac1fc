"""SceneTracker.frame(): the light TraceFrame straight from highway-env equals the one built from the full Scene."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from scenarios.highway import SceneTracker, ego_to_idm, make_env
from simeval.metric import (TraceFrame, TrackBoxes, build_frames, registered, scene_frame, score_episode,
                            trace_from_frames)

FLOAT_ATOL = 1e-6  # the two paths differ by world <-> agent frame round trips only (~1e-14 m)


def _assert_same_frame(light: TraceFrame, full: TraceFrame, where: str) -> None:
    for name in ("ego_length_m", "ego_width_m", "ego_xy_m", "ego_yaw_rad", "ego_speed_mps", "ego_accel_mps2",
                 "ego_yaw_rate_radps", "ego_corner_drivable_distance_m"):
        np.testing.assert_allclose(getattr(light, name), getattr(full, name), atol=FLOAT_ATOL, rtol=0, err_msg=where)
    assert light.ego_within_one_lane == full.ego_within_one_lane, where
    assert light.ego_lane_token == full.ego_lane_token, where
    if full.ego_lane_xy_m is not None:
        np.testing.assert_allclose(light.ego_lane_xy_m, full.ego_lane_xy_m, atol=FLOAT_ATOL, rtol=0, err_msg=where)
    assert (light.current_lane_heading_rad is None) == (full.current_lane_heading_rad is None), where
    if full.current_lane_heading_rad is not None:
        assert math.remainder(light.current_lane_heading_rad - full.current_lane_heading_rad, 2 * math.pi) \
            == pytest.approx(0.0, abs=FLOAT_ATOL), where
    a, b = light.tracks, full.tracks
    assert (a.tokens, a.categories) == (b.tokens, b.categories), where
    for name in ("xy_m", "length_m", "width_m", "velocity_mps"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=FLOAT_ATOL, rtol=0, err_msg=where)
    np.testing.assert_allclose(np.remainder(a.yaw_rad - b.yaw_rad + np.pi, 2 * np.pi) - np.pi, 0.0,
                               atol=FLOAT_ATOL, err_msg=where)  # headings near +-pi may wrap differently


@pytest.mark.parametrize("env_name, steps", [("highway-fast-v0", 80), ("roundabout-v0", 60)])
def test_light_frames_equal_the_frames_of_full_scenes(env_name, steps):
    """highway-fast-v0 with a forced lane change (frames off a single lane, in the gap between simeval's 3.5 m lanes
    on highway-env's 4 m ones); roundabout-v0 for curved lanes, successors and lanes entered before highway-env
    switches the ego's lane index."""
    env = make_env(env_name)
    env.reset(seed=1)
    ego_to_idm(env)
    u = env.unwrapped
    tracker = SceneTracker(env)
    tracker.observe()
    light, full = [], []
    for step in range(steps):
        if env_name == "highway-fast-v0" and step == 10:
            _from, _to, lane_id = u.vehicle.lane_index
            u.vehicle.target_lane_index = (_from, _to, lane_id + 1 if lane_id == 0 else lane_id - 1)
        light.append(tracker.frame())
        full.append(scene_frame(tracker.scene()))
        _assert_same_frame(light[-1], full[-1], f"{env_name} step {step}")
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        tracker.observe()
        if terminated or truncated:
            break
    assert len(light) > 20
    assert not all(f.ego_within_one_lane for f in full)  # the lane change / the roundabout leaves a single lane
    # the metrics cannot tell the two apart
    light_trace, full_trace = trace_from_frames(light, 0.1), trace_from_frames(full, 0.1)
    ours, theirs = score_episode(light_trace), score_episode(full_trace)
    assert ours.score == pytest.approx(theirs.score, abs=FLOAT_ATOL)
    for metric in registered():  # nuPlan's: the statistic each measures, not only its score
        m, n = metric.function(light_trace), metric.function(full_trace)
        assert (m is None) == (n is None)
        if m is not None:
            assert (m.name, m.score) == (n.name, pytest.approx(n.score, abs=FLOAT_ATOL))
            assert m.value == pytest.approx(n.value, abs=FLOAT_ATOL) or m.value == n.value  # inf == inf


def test_highway_lanes_are_scored_as_4_m_polygons():
    # highway-env's lanes are 4 m wide: its 2 m wide car 0.9 m off its lane's centre has its corners 1.9 m out,
    # within its lane on both paths (light frame and full Scene); a 3.5 m polygon (1.75 m) would put them outside
    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    u = env.unwrapped
    lane = u.road.network.get_lane(u.vehicle.lane_index)
    s, _ = lane.local_coordinates(u.vehicle.position)
    u.vehicle.position = lane.position(s, 0.9)
    u.vehicle.heading = lane.heading_at(s)
    tracker = SceneTracker(env)
    tracker.observe()
    scene = tracker.scene()
    assert scene.current_lane.width_m == pytest.approx(lane.width) == pytest.approx(4.0)
    assert 1.75 < 0.9 + scene.target.width_m / 2 < 2.0
    assert tracker.frame().ego_within_one_lane and scene_frame(scene).ego_within_one_lane


def test_frame_needs_a_vehicle():
    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    env.unwrapped.vehicle = None
    with pytest.raises(ValueError, match="no controlled vehicle"):
        SceneTracker(env).frame()


@pytest.mark.parametrize("field", ["speed", "heading", "LENGTH"])
def test_a_road_user_near_the_ego_with_a_non_finite_state_is_refused_and_one_far_away_is_not_read(field):
    # the frame checks the road users' states once, as one array: a non-finite value of a road user the frame holds
    # is a ValueError as TrackBoxes' own check gave it; a road user beyond the window is not held, so not checked
    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    tracker = SceneTracker(env)
    tracker.observe()
    u = env.unwrapped
    near, far = min((v for v in u.road.vehicles if v is not u.vehicle),
                    key=lambda v: np.linalg.norm(v.position - u.vehicle.position)), u.road.vehicles[-1]
    far.position = u.vehicle.position + np.array([1000.0, 0.0])
    setattr(far, field, math.nan)
    assert str(tracker.token_of(far)) not in tracker.frame().tracks.tokens
    setattr(near, field, math.inf)
    with pytest.raises(ValueError, match="non-finite"):
        tracker.frame()


def _assert_identical(a: TraceFrame, b: TraceFrame, where: str) -> None:
    """Every field of two frames bit for bit (np.array_equal of the arrays, their dtypes and shapes too)."""
    for f in dataclasses.fields(TraceFrame):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "tracks":
            for g in dataclasses.fields(TrackBoxes):
                u, v = getattr(x, g.name), getattr(y, g.name)
                if isinstance(v, np.ndarray):
                    assert u.dtype == v.dtype and np.array_equal(u, v), (where, g.name)
                else:
                    assert u == v, (where, g.name)
        elif isinstance(y, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), (where, f.name)
        else:
            assert type(x) is type(y) and (x == y or (x != x and y != y)), (where, f.name)  # NaN never occurs here


@pytest.mark.parametrize("env_name", ["highway-fast-v0", "merge-v0", "roundabout-v0"])
def test_frames_built_in_one_batch_are_the_frames_built_step_by_step(env_name):
    """SceneTracker.observe_frame's pending frames, built together when first read (one GEOS call per test, one
    array pass over every road user of every step), equal frame() at each step bit for bit; highway-fast-v0 with a
    forced lane change (frames off the current lane), roundabout-v0 with curved lanes and successors; a reset in the
    middle puts two road networks into one batch."""
    env = make_env(env_name)
    env.reset(seed=1)
    ego_to_idm(env)
    u = env.unwrapped
    tracker = SceneTracker(env)
    pending, alone = [tracker.observe_frame()], [tracker.frame()]
    for step in range(40):
        if env_name == "highway-fast-v0" and step == 5:
            _from, _to, lane_id = u.vehicle.lane_index
            u.vehicle.target_lane_index = (_from, _to, lane_id + 1 if lane_id == 0 else lane_id - 1)
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        if step == 30 or terminated or truncated:
            env.reset(seed=2)
            ego_to_idm(env)
        pending.append(tracker.observe_frame())
        alone.append(tracker.frame())
    assert {id(p.state.network) for p in pending} == {id(pending[0].state.network), id(pending[-1].state.network)}
    batch = build_frames(pending)
    assert len(batch) == len(alone) == 41
    for step, (a, b) in enumerate(zip(batch, alone)):
        _assert_identical(a, b, f"{env_name} step {step}")
    assert sum(len(f.tracks) for f in batch) > 40  # road users were held
    assert any(f.ego_lane_token is not None for f in batch)
    if env_name == "highway-fast-v0":
        assert not all(f.ego_within_one_lane for f in batch)  # the lane change
    env.close()


def test_a_reader_in_the_middle_of_an_episode_sees_the_frames_so_far():
    """HighwayDrive hands the metrics pending frames; the bird's-eye video reads the trail (metrics.frames) and the
    running progress at every step: each read builds the frames so far, which are the frames of those steps."""
    from simeval.app.episodes import HighwayDrive, IdmPolicy

    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    drive = HighwayDrive(env, IdmPolicy(env), max_steps=6, frames=[], video_view="birdseye")
    assert len(drive.frames) == 1 and len(drive.metrics.frames) == 1  # the reset's frame, read by the first drawing
    xs = []
    while not drive.done:
        drive.step()
        frames = drive.metrics.frames
        assert len(frames) == drive.steps + 1 == len(drive.frames)
        _assert_identical(frames[-1], drive.tracker.frame(), f"step {drive.steps}")
        xs.append(frames[-1].ego_xy_m[0])
    assert drive.metrics.progress_m > 10.0 and np.all(np.diff(xs) > 0)
    assert drive.result().steps == 6
    env.close()
