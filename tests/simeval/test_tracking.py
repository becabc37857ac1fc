"""simeval.tracking: the plan through the predicted points, and the LQR tracker on the bicycle of simeval.dynamics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from simeval.dynamics import ACCELERATION_RANGE_MPS2, bicycle_step
from simeval.geometry import world_to_agent
from simeval.scene import Pose
from simeval.tracking import (CONTROL_DT_S, MAX_STEERING_RATE_RADPS, TrackerGains, join_knot, join_time_s, lqr_gain,
                              make_plan, plan_array, plan_from_trajectory, plan_state, track, tracking_errors)

LENGTH_M = 5.0
T = np.arange(13) * 0.5  # the plan's knots: now and the 12 predicted points


def _drive(plan, state, seconds, steering=0.0, gains=TrackerGains()):
    """Track `plan` from state (x, y, yaw, v) on the bicycle at 10 Hz; rows (t, x, y, yaw, v, accel, steering)."""
    x, y, yaw, v = state
    rows = []
    for k in range(int(round(seconds / CONTROL_DT_S))):
        accel, new = track(plan, k * CONTROL_DT_S, x, y, yaw, v, steering, LENGTH_M, gains=gains)
        assert abs(new - steering) <= MAX_STEERING_RATE_RADPS * CONTROL_DT_S + 1e-9  # the rate limit holds
        steering = new
        x, y, yaw, v = bicycle_step(x, y, yaw, v, accel, steering, LENGTH_M, CONTROL_DT_S)
        rows.append(((k + 1) * CONTROL_DT_S, x, y, yaw, v, accel, steering))
    return np.array(rows)


def _straight(speed):
    return make_plan(T, np.stack([speed * T, np.zeros_like(T)], axis=1), 0.0, speed)


def test_plan_starts_at_the_current_pose_and_passes_through_the_points():
    pose = Pose(100.0, -20.0, 0.7)
    t = np.arange(1, 13) * 0.5
    traj = np.stack([-0.05 * t**2, 12.0 * t], axis=1)  # agent frame: 12 m/s, drifting left
    plan = plan_from_trajectory(traj, pose, 12.0)
    start = plan_state(plan, 0.0)
    assert (start.x_m, start.y_m, start.yaw_rad, start.speed_mps) == pytest.approx((100.0, -20.0, 0.7, 12.0), abs=1e-9)
    from simeval.geometry import agent_to_world

    np.testing.assert_allclose(plan_array(plan, t)[:, :2], agent_to_world(traj, pose), atol=1e-9)
    # the heading turns left (the drift), the speed stays near 12 m/s; past the end it goes straight on
    assert plan_state(plan, 6.0).yaw_rad > 0.7
    end, later = plan_state(plan, 6.0), plan_state(plan, 7.0)
    assert math.hypot(later.x_m - end.x_m, later.y_m - end.y_m) == pytest.approx(end.speed_mps, rel=1e-6)


def test_a_stopping_plan_never_asks_to_reverse():
    s = np.where(T <= 4.0, 10.0 * T - 1.25 * T**2, 20.0)  # 10 m/s to a stop at 20 m, then standing
    plan = make_plan(T, np.stack([s, np.zeros_like(T)], axis=1), 0.0, 10.0)
    states = plan_array(plan, np.linspace(0, 8, 81))
    assert np.all(states[:, 3] >= 0.0) and np.allclose(states[:, 2], 0.0)  # speed >= 0, heading kept


def test_lqr_converges_on_a_straight_plan_from_an_offset_and_a_heading_error():
    for heading in (0.1, -0.1):  # driving away from the plan, and towards it
        rows = _drive(_straight(15.0), (0.0, 1.0, heading, 15.0), 6.0)
        lateral = rows[:, 2]
        assert np.all(np.abs(lateral[rows[:, 0] >= 3.0 - 1e-9]) < 0.1)  # below 0.1 m within 3 s
        assert lateral.min() > -0.3  # no overshoot beyond 0.3 m to the other side
        assert abs(rows[-1, 3]) < 0.01  # heading back on the plan


def test_lqr_tracks_a_constant_curvature_arc():
    radius, speed = 50.0, 15.0
    theta = speed * T / radius
    plan = make_plan(T, np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], axis=1), 0.0, speed)
    rows = _drive(plan, (0.0, 0.0, 0.0, speed), 6.0)
    steady = rows[rows[:, 0] >= 3.0]
    errors = [tracking_errors(plan_state(plan, t), x, y, yaw, LENGTH_M)[0] for t, x, y, yaw, *_ in steady]
    assert np.max(np.abs(errors)) < 0.2
    assert np.all(np.abs(np.hypot(steady[:, 1], steady[:, 2] - radius) - radius) < 0.2)


def test_speed_step_is_reached_within_3_s_inside_the_acceleration_limits():
    plan = _straight(15.0)  # the ego drives 10 m/s: a 5 m/s step
    speed_only = TrackerGains(position_gain_per_s2=0.0)  # nuPlan's law: the speed, not the place
    rows = _drive(plan, (0.0, 0.0, 0.0, 10.0), 6.0, gains=speed_only)
    assert rows[rows[:, 0] >= 3.0 - 1e-9, 4].min() > 14.5  # within 0.5 m/s of 15 from 3 s on
    assert rows[:, 4].max() < 15.0 + 0.05  # no overshoot
    assert np.abs(rows[:, 5]).max() <= ACCELERATION_RANGE_MPS2
    assert 15.0 * 6.0 - rows[-1, 1] > 4.0  # and it stays metres behind the plan's place


def test_the_along_track_feedback_catches_up_with_the_plan():
    # on the plan's line 2 m ahead of its place at its speed: a = -(10/11) (v - v_ref) - 1.0 * 2 m = -2 m/s^2
    plan = _straight(10.0)
    assert track(plan, 0.0, 2.0, 0.0, 0.0, 10.0, 0.0, LENGTH_M)[0] == pytest.approx(-TrackerGains().position_gain_per_s2 * 2.0)
    assert TrackerGains().position_gain_per_s2 == 1.0
    # the 5 m/s step above: the ego catches up with the plan's place (overshooting its speed to do so)
    rows = _drive(_straight(15.0), (0.0, 0.0, 0.0, 10.0), 12.0)
    assert abs(15.0 * 12.0 - rows[-1, 1]) < 0.3 and abs(rows[-1, 4] - 15.0) < 0.5
    assert np.abs(rows[:, 5]).max() <= ACCELERATION_RANGE_MPS2


def test_stop_brings_the_speed_to_zero_without_reversing():
    s = np.where(T <= 4.0, 10.0 * T - 1.25 * T**2, 20.0)
    plan = make_plan(T, np.stack([s, np.zeros_like(T)], axis=1), 0.0, 10.0)
    rows = _drive(plan, (0.0, 0.0, 0.0, 10.0), 12.0)
    speed = rows[:, 4]
    assert speed.min() >= 0.0 and np.all(np.diff(speed) <= 1e-12)  # never speeds up, never reverses
    assert speed[-1] < 0.05
    assert np.all(np.diff(rows[:, 1]) >= 0.0)  # x never decreases: no backing up
    assert np.abs(rows[:, 5]).max() <= ACCELERATION_RANGE_MPS2


def test_gains_are_finite_at_every_speed_and_stiffer_in_heading_at_speed():
    for v in (0.0, 0.5, 5.0, 30.0, 60.0):
        k = lqr_gain(v, LENGTH_M)
        assert all(np.isfinite(k)) and all(g > 0 for g in k)
    assert lqr_gain(30.0, LENGTH_M)[1] > lqr_gain(5.0, LENGTH_M)[1]
    # a stiffer lateral weight gives a stiffer lateral gain
    assert lqr_gain(15.0, LENGTH_M, gains=TrackerGains(q_lateral=(10.0, 10.0)))[0] > lqr_gain(15.0, LENGTH_M)[0]


@pytest.mark.parametrize("speed", [3.0, 8.0, 15.0])
def test_a_plan_from_the_body_heading_starts_without_a_heading_error(speed):
    """`length_m` given, the plan leaves in the course the body moves in on the plan's initial curvature: the
    tracker's heading error at its start is 0, whatever the points (here 0.5 m to the left at 0.5 s, then on)."""
    pose = Pose(10.0, 5.0, 0.3)
    t = np.arange(1, 13) * 0.5
    traj = np.stack([-np.minimum(t, 0.5), speed * t], axis=1)  # agent frame: x right, y ahead
    plan = plan_from_trajectory(traj, pose, speed, length_m=LENGTH_M)
    start = plan_state(plan, 0.0)
    assert start.curvature_per_m > 0 and start.yaw_rad > pose.yaw_rad  # a left turn, moving left of the body
    assert tracking_errors(start, pose.x_m, pose.y_m, pose.yaw_rad, LENGTH_M) == pytest.approx((0.0, 0.0), abs=1e-9)
    # without the length the plan leaves in the pose's heading: the body would have to turn right of it
    heading_error = tracking_errors(plan_state(plan_from_trajectory(traj, pose, speed), 0.0), pose.x_m, pose.y_m,
                                    pose.yaw_rad, LENGTH_M)[1]
    assert heading_error > 0.01


@pytest.mark.parametrize("offset_m, speed, first", [(0.0, 2.0, 0), (0.1, 2.0, 2), (0.1, 25.0, 0), (-0.5, 10.0, 2)])
def test_a_plan_joins_its_path_where_half_the_steering_rate_can_follow(offset_m, speed, first):
    """A plan from `offset_m` beside the points' path passes through them from the first at or after
    sqrt(24 |offset| / (v steering_rate)) (0.1 m at 2 m/s: 1.22 s, the point at 1.5 s; at 25 m/s: 0.24 s, all)."""
    t = np.arange(1, 13) * 0.5
    points = np.stack([speed * t, np.zeros_like(t)], axis=1)  # world: along +x
    start = Pose(0.0, offset_m, 0.0)
    assert join_knot(t, points, start, speed) == first
    assert t[first] >= join_time_s(offset_m, speed) and (first == 0 or t[first - 1] < join_time_s(offset_m, speed))
    plan = plan_from_trajectory(world_to_agent(points, start), start, speed, length_m=LENGTH_M)
    assert len(plan.t_s) == 13 - first and plan.t_s[1] == t[first]
