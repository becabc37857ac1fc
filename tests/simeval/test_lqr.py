"""nuPlan's LQR tracker (simeval.lqr) on nuPlan's rear-axle bicycle, against hand-made references."""
from __future__ import annotations

import math

import numpy as np
import pytest

from simeval import dynamics, lqr
from simeval.tracking import make_plan

DT = 0.1
SETTINGS = lqr.LqrSettings()


def _euler_poses(speed_mps, curvature_per_m, heading0=0.0):
    """(N + 1, 3) poses of Euler steps at the given speeds and curvatures (N,) each, from the origin."""
    poses = [(0.0, 0.0, heading0)]
    for v, k in zip(speed_mps, curvature_per_m):
        x, y, h = poses[-1]
        poses.append((x + v * DT * math.cos(h), y + v * DT * math.sin(h), h + v * k * DT))
    return np.array(poses)


def _follow(reference, state, wheelbase, steps):
    states = [state]
    for k in range(steps):
        accel, rate = lqr.lqr_controls(reference, k * DT, states[-1], wheelbase)
        states.append(dynamics.rear_axle_step(states[-1], accel, rate, wheelbase, DT))
    return states


def test_the_profile_fit_reproduces_a_known_speed_and_curvature_profile():
    n = 60
    t = np.arange(n) * DT
    speeds = 4.0 + 0.5 * t  # constant acceleration
    curvatures = 0.01 + 0.004 * t  # a clothoid: constant curvature rate
    poses = _euler_poses(speeds, curvatures, heading0=0.4)
    v, a, k, rate = lqr.speed_curvature_profiles(poses, DT, SETTINGS.jerk_penalty, SETTINGS.curvature_rate_penalty,
                                                 SETTINGS.initial_curvature_penalty)
    assert v == pytest.approx(speeds, abs=1e-3) and a == pytest.approx(np.full(n - 1, 0.5), abs=1e-2)
    # nuPlan's curvature-rate penalty (1e-2) pulls the rates at both ends towards 0: within 1e-3 1/m everywhere,
    # within 2e-4 1/m from 0.6 s to 0.6 s before the end
    assert k == pytest.approx(curvatures, abs=1e-3) and k[6:-6] == pytest.approx(curvatures[6:-6], abs=2e-4)
    assert rate[6:-6] == pytest.approx(np.full(n - 13, 0.004), abs=5e-4)
    circle = _euler_poses(np.full(n, 8.0), np.full(n, 1 / 30))
    _, _, k, rate = lqr.speed_curvature_profiles(circle, DT, SETTINGS.jerk_penalty, SETTINGS.curvature_rate_penalty,
                                                 SETTINGS.initial_curvature_penalty)
    assert k == pytest.approx(np.full(n, 1 / 30), abs=1e-9) and rate == pytest.approx(np.zeros(n - 1), abs=1e-9)


def test_the_laws_are_nuplans_one_step_lqr_and_stopping_controller():
    assert lqr.longitudinal_accel_mps2(12.0, 10.0) == pytest.approx(-10.0 / 11.0 * 2.0)
    poses = _euler_poses(np.zeros(20), np.zeros(20))
    still = lqr.reference_from_poses(np.arange(21) * DT, poses)
    assert lqr.lqr_controls(still, 0.0, dynamics.RearAxleState(0.0, 0.0, 0.0, 0.15, 0.0, 0.1), 3.0) == (
        pytest.approx(-0.5 * 0.15, abs=1e-6), 0.0)


def test_a_straight_reference_is_reached_from_a_lateral_offset():
    n = 150
    reference = lqr.reference_from_poses(np.arange(n + 1) * DT, _euler_poses(np.full(n, 10.0), np.zeros(n)))
    wheelbase = dynamics.wheelbase_m(4.5)
    states = _follow(reference, dynamics.RearAxleState(0.0, 1.0, 0.0, 10.0, 0.0, 0.0), wheelbase, 120)
    lateral = np.array([s.y_m for s in states])
    assert np.all(np.abs(lateral[-20:]) < 0.05) and np.abs(lateral).max() <= 1.0  # settles, never veers further
    assert abs(lateral[-1]) < 0.2 * abs(lateral[30])  # the error shrinks, it does not just oscillate
    assert states[-1].x_m == pytest.approx(120 * DT * 10.0, abs=0.1)  # on time along the reference


def test_a_constant_curvature_reference_is_followed_within_a_small_error():
    radius, speed, n = 30.0, 8.0, 150
    poses = _euler_poses(np.full(n, speed), np.full(n, 1.0 / radius))
    reference = lqr.reference_from_poses(np.arange(n + 1) * DT, poses)
    wheelbase = dynamics.wheelbase_m(4.5)
    start = dynamics.RearAxleState(0.0, 0.0, 0.0, speed, 0.0, math.atan(wheelbase / radius))
    states = _follow(reference, start, wheelbase, 130)
    errors = [math.hypot(s.x_m - p[0], s.y_m - p[1]) for s, p in zip(states, poses)]
    assert max(errors) < 0.25 and errors[-1] < 0.1


def test_a_centre_plan_becomes_rear_axle_poses_behind_it():
    t = np.arange(13) * 0.5
    plan = make_plan(t, np.stack([10.0 * t, np.full_like(t, 2.0)], axis=1), yaw_rad=0.0, speed_mps=10.0)
    reference = lqr.reference_from_plan(plan, 5.176, yaw_rad=0.0)
    assert len(reference.t_s) == 61 and reference.t_s[-1] == pytest.approx(6.0)
    back = dynamics.rear_axle_to_centre_m(5.176)  # 1.461 m: nuPlan's car
    assert reference.poses[:, 0] == pytest.approx(10.0 * reference.t_s - back, abs=1e-6)
    assert reference.poses[:, 1] == pytest.approx(2.0, abs=1e-9) and reference.speed_mps == pytest.approx(10.0, abs=1e-6)


def test_the_fits_linear_solve_is_nuplans_pseudo_inverse(monkeypatch):
    t = np.arange(61) * DT
    poses = np.stack([10 * t + 0.2 * t**2, 0.05 * t**3, 0.01 * t**2], axis=1)
    fitted = lqr.speed_curvature_profiles(poses, DT, 1e-4, 1e-2, 1e-10)
    monkeypatch.setattr(lqr, "_regularised_least_squares", lambda normal, rhs: np.linalg.pinv(normal) @ rhs)
    for ours, nuplans in zip(fitted, lqr.speed_curvature_profiles(poses, DT, 1e-4, 1e-2, 1e-10)):
        assert ours == pytest.approx(nuplans, abs=1e-9)
