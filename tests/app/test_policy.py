"""PredictorPolicy: pure pursuit and PI speed control against highway-env's own kinematic vehicle, lane following in real envs."""
from __future__ import annotations

import numpy as np
import pytest

from simeval.predictor import Prediction, Predictor, make as create
from simeval.app.policy import (SpeedPI, PredictorPolicy, TrackingController, meta_action, pure_pursuit_steering,
                               trajectory_speed_mps)
from scenarios.highway import SceneTracker, make_env
from simeval.app.episodes import drive_highway
from simeval.geometry import resample_polyline
from simeval.scene import FUTURE_STEPS, Scene


class LaneFollower(Predictor):
    """Test predictor: the current lane (then its first outgoing lane) at the current speed."""

    name = "lane-follower"

    def predict(self, scenes):
        out = []
        for s in scenes:
            lane = s.current_lane.points
            if s.outgoing_lanes:
                lane = np.concatenate([lane, s.outgoing_lanes[0].points])
            ahead = lane[np.argmin((lane**2).sum(1)):]
            if len(ahead) >= 2:  # continue straight past the lane end so the speed stays the current one
                d = (ahead[-1] - ahead[-2]) / max(np.linalg.norm(ahead[-1] - ahead[-2]), 1e-9)
                ahead = np.concatenate([ahead, ahead[-1] + np.outer(np.arange(1, 80), d)])
            pts = resample_polyline(np.concatenate([[[0.0, 0.0]], ahead]), 0.25)
            step = max(s.target.speed_mps, 1.0) * 0.5
            idx = np.minimum(np.round(np.arange(1, FUTURE_STEPS + 1) * step / 0.25).astype(int), len(pts) - 1)
            out.append(Prediction(pts[idx][None], np.ones(1)))
        return out


def _arc(radius_m: float, speed_mps: float, left: bool) -> np.ndarray:
    """(12, 2) agent-frame points on a circle of `radius_m` tangent to +y at the origin."""
    theta = speed_mps * np.arange(1, 13) * 0.5 / radius_m
    x = radius_m * (1 - np.cos(theta))
    return np.stack([-x if left else x, radius_m * np.sin(theta)], axis=1)


def test_straight_trajectory_needs_no_steering():
    traj = np.stack([np.zeros(12), np.arange(1, 13) * 10.0], axis=1)
    assert pure_pursuit_steering(traj, 20.0, 5.0) == 0.0
    assert trajectory_speed_mps(traj) == pytest.approx(20.0)


@pytest.mark.parametrize("left", [True, False])
def test_pure_pursuit_arc_gives_the_arc_yaw_rate_in_highway_env(left):
    """The steering for an arc of radius R makes highway-env's bicycle turn at v / R, in the arc's direction."""
    from highway_env.vehicle.kinematics import Vehicle

    radius, speed = 60.0, 15.0
    delta_left = pure_pursuit_steering(_arc(radius, speed, left), speed, 5.0)
    assert (delta_left > 0) == left
    v = Vehicle(None, [0.0, 0.0], heading=0.0, speed=speed)
    v.act({"acceleration": 0.0, "steering": -delta_left})  # highway-env steers clockwise-positive
    dt = 0.01
    v.step(dt)
    yaw_rate_ccw = -v.heading / dt
    assert yaw_rate_ccw == pytest.approx((1 if left else -1) * speed / radius, rel=0.02)


def test_pid_brings_speed_to_target():
    pid, speed = SpeedPI(), 10.0
    for _ in range(40):
        speed += pid.step(20.0 - speed) * pid.dt_s
    assert speed == pytest.approx(20.0, abs=0.3)
    assert SpeedPI().step(100.0) == SpeedPI().limit  # clipped to the acceleration range


@pytest.mark.parametrize("traj_x, speed, expected", [(-3.5, 20.0, "LANE_LEFT"), (3.5, 20.0, "LANE_RIGHT"),
                                                      (0.0, 15.0, "FASTER"), (0.0, 25.0, "SLOWER"), (0.0, 20.0, "IDLE")])
def test_meta_action_mapping(traj_x, speed, expected):
    t = np.arange(1, 13) * 0.5
    traj = np.stack([traj_x * np.minimum(t / 3.0, 1.0), 20.0 * t], axis=1)
    assert meta_action(traj, speed) == expected


@pytest.mark.parametrize("env_name", ["racetrack-v0", "roundabout-v0"])
def test_lane_following_policy_stays_on_curved_roads(env_name):
    """End to end: the Scene frame, pure pursuit and highway-env's steering sign agree, on curved lanes."""
    env = make_env(env_name)
    env.reset(seed=3)
    env.unwrapped.road.vehicles = [env.unwrapped.vehicle]  # alone on the road: only steering matters
    metrics = drive_highway(env, PredictorPolicy(LaneFollower()), max_steps=30)
    assert metrics.drivable_area_compliance
    assert metrics.progress_m > 50.0


def test_policy_actions_are_in_the_continuous_action_space():
    env = make_env("highway-fast-v0")
    env.reset(seed=0)
    tracker = SceneTracker(env)
    tracker.observe()
    scene: Scene = tracker.scene()
    policy = PredictorPolicy(create("cv"))
    action = policy.act(scene)
    assert action.dtype == np.float32 and env.action_space.contains(action)
    assert np.allclose(action, 0.0, atol=1e-6)  # constant velocity at the current speed: no throttle, no steering
    meta = PredictorPolicy(create("cv"), meta_actions={"IDLE": 1, "FASTER": 3})
    assert meta.act(scene) == 1


def test_tracking_controller_reset_clears_the_integral():
    c = TrackingController()
    traj = np.stack([np.zeros(12), np.arange(1, 13) * 10.0], axis=1)
    first = c.control(traj, 10.0, 5.0)
    c.control(traj, 10.0, 5.0)
    c.reset()
    assert c.control(traj, 10.0, 5.0) == first
