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
