"""The one vehicle model: simeval.dynamics equals highway-env's Vehicle.step, and its inverse inverts it."""
from __future__ import annotations

import math

import numpy as np
import pytest

from simeval import dynamics


@pytest.mark.parametrize("steering, accel", [(0.0, 0.0), (0.3, 1.0), (-0.5, -2.0), (0.78, 4.0)])
def test_bicycle_step_equals_highway_env_vehicle_step(steering, accel):
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    road = Road(RoadNetwork.straight_road_network(2))
    v = Vehicle(road, [10.0, 2.0], heading=0.2, speed=15.0)
    v.act({"steering": steering, "acceleration": accel})
    dt = 0.1
    v.step(dt)
    # highway-env's frame is y-down (clockwise headings): mirror it into the right-handed frame
    x, y, yaw, speed = dynamics.bicycle_step(10.0, -2.0, -0.2, 15.0, accel, -steering, Vehicle.LENGTH, dt)
    assert (x, -y, -yaw, speed) == pytest.approx((v.position[0], v.position[1], v.heading, v.speed), abs=1e-9)


def test_steering_for_curvature_inverts_the_yaw_rate():
    for length in (5.0, 12.0):  # a car, a bus: the wheelbase comes from the vehicle
        for curvature in (-0.05, -0.01, 0.0, 0.02, 0.08):
            steering = dynamics.steering_for_curvature(curvature, length, max_steering_rad=math.pi / 2 - 1e-3)
            speed = 10.0
            assert dynamics.yaw_rate_radps(speed, steering, length) / speed == pytest.approx(curvature, abs=1e-9)


def test_actions_round_trip_and_steer_left_with_negative_highway_env_steering():
    accel, steering_left = dynamics.action_to_controls([0.5, -0.5])
    assert accel == pytest.approx(2.5) and steering_left == pytest.approx(math.pi / 8)  # left: counter-clockwise
    np.testing.assert_allclose(dynamics.controls_to_action(accel, steering_left), [0.5, -0.5], atol=1e-7)
    assert dynamics.action_to_controls([3.0, 0.0])[0] == dynamics.ACCELERATION_RANGE_MPS2  # clipped as highway-env does


# ---------------------------------------------------------------- nuPlan's rear-axle bicycle


def _drive(state, accel_cmd, steering_rate_cmd, wheelbase, dt, steps):
    for _ in range(steps):
        state = dynamics.rear_axle_step(state, accel_cmd, steering_rate_cmd, wheelbase, dt)
    return state


def test_nuplans_car_is_the_scaled_geometry_at_its_own_length():
    assert dynamics.wheelbase_m(5.176) == pytest.approx(3.089, abs=1e-12)
    assert dynamics.rear_axle_to_centre_m(5.176) == pytest.approx(5.176 / 2 - 1.127, abs=1e-12)  # 1.461 m
    assert dynamics.wheelbase_m(10.0) == pytest.approx(2 * dynamics.wheelbase_m(5.0))


def test_one_rear_axle_step_is_nuplans_propagate_state_by_hand():
    state = dynamics.RearAxleState(x_m=1.0, y_m=2.0, yaw_rad=0.3, speed_mps=4.0, accel_mps2=0.5, steering_rad=0.1)
    nxt = dynamics.rear_axle_step(state, accel_cmd_mps2=2.0, steering_rate_cmd_radps=0.4, wheelbase=3.089, dt_s=0.1)
    # lags: a' = 0.5 + 0.1/0.3 (2 - 0.5) = 1.0; steering target 0.1 + 0.1 * 0.4 = 0.14, reached as
    # 0.1 + 0.1/0.15 (0.14 - 0.1) = 0.12667 (rate 0.26667 rad/s); Euler from the old state: cos 0.3 = 0.955336,
    # sin 0.3 = 0.295520, tan 0.1 = 0.100335
    assert nxt.accel_mps2 == pytest.approx(1.0, abs=1e-12)
    assert nxt.steering_rad == pytest.approx(0.1 + 0.04 / 1.5, abs=1e-12)
    assert nxt.x_m == pytest.approx(1.0 + 4.0 * 0.955336 * 0.1, abs=1e-6)
    assert nxt.y_m == pytest.approx(2.0 + 4.0 * 0.295520 * 0.1, abs=1e-6)
    assert nxt.yaw_rad == pytest.approx(0.3 + 4.0 * 0.100335 / 3.089 * 0.1, abs=1e-6)
    assert nxt.speed_mps == pytest.approx(4.0 + 1.0 * 0.1, abs=1e-12)


def test_straight_at_constant_acceleration_is_the_euler_sum():
    dt, n, v0, a = 0.1, 30, 5.0, 1.5
    state = dynamics.RearAxleState(0.0, 0.0, 0.0, v0, a, 0.0)  # the lag has settled on the command
    end = _drive(state, a, 0.0, 3.0, dt, n)
    assert end.speed_mps == pytest.approx(v0 + a * n * dt, abs=1e-9)
    assert end.x_m == pytest.approx(v0 * n * dt + a * dt**2 * n * (n - 1) / 2, abs=1e-9)  # position from the old speed
    assert (end.y_m, end.yaw_rad) == (0.0, 0.0)


def test_constant_steering_drives_a_circle_of_radius_wheelbase_over_tan_steering():
    wheelbase, steering, v, dt = 3.0, 0.3, 5.0, 0.001
    radius = wheelbase / math.tan(steering)  # 9.67 m
    state = dynamics.RearAxleState(0.0, 0.0, 0.0, v, 0.0, steering)
    steps = int(round(0.5 * math.pi * radius / v / dt))  # a quarter turn
    end = _drive(state, 0.0, 0.0, wheelbase, dt, steps)
    centre = np.array([0.0, radius])  # left of the start
    assert np.hypot(end.x_m - centre[0], end.y_m - centre[1]) == pytest.approx(radius, rel=2e-3)
    assert end.yaw_rad == pytest.approx(steps * v * math.tan(steering) / wheelbase * dt, abs=1e-9)
    assert end.steering_rad == steering and end.speed_mps == v


@pytest.mark.parametrize("which, tau", [("accel", dynamics.ACCEL_TIME_CONSTANT_S),
                                        ("steering", dynamics.STEERING_TIME_CONSTANT_S)])
def test_the_lags_step_response_reaches_one_minus_1_over_e_at_one_time_constant(which, tau):
    dt = 0.0005
    state = dynamics.RearAxleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(int(round(tau / dt))):
        if which == "accel":
            state = dynamics.rear_axle_step(state, 1.0, 0.0, 3.0, dt)
        else:  # a step of the steering target to 0.5 rad: the rate that would reach it within one step
            state = dynamics.rear_axle_step(state, 0.0, (0.5 - state.steering_rad) / dt, 3.0, dt)
    reached = state.accel_mps2 if which == "accel" else state.steering_rad / 0.5
    assert reached == pytest.approx(1 - math.exp(-1), abs=2e-3)  # the discrete lag's error is O(dt / tau)


def test_steering_is_clipped_at_pi_over_3_and_the_centre_inverts():
    state = _drive(dynamics.RearAxleState(0.0, 0.0, 0.0, 5.0, 0.0, 0.0), 0.0, 10.0, 3.0, 0.1, 20)
    assert state.steering_rad == pytest.approx(math.pi / 3)
    moving = dynamics.RearAxleState(3.0, -1.0, 0.7, 8.0, 0.4, 0.05)
    x, y, yaw, speed = dynamics.centre_of_rear_axle(moving, 4.5)
    back = dynamics.rear_axle_of_centre(x, y, yaw, speed, 0.4,
                                        dynamics.rear_axle_yaw_rate_radps(8.0, 0.05, dynamics.wheelbase_m(4.5)), 4.5)
    assert (back.x_m, back.y_m, back.yaw_rad, back.speed_mps, back.accel_mps2, back.steering_rad) == pytest.approx(
        (3.0, -1.0, 0.7, 8.0, 0.4, 0.05), abs=1e-9)
