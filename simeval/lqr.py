"""nuPlan's LQR tracker (`--tracker lqr`): a plan's rear-axle poses, refit into speed and curvature profiles, tracked
on nuPlan's rear-axle kinematic bicycle (`simeval.dynamics.rear_axle_step`).

As nuplan-devkit's `LQRTracker` (nuplan/planning/simulation/controller/tracker/lqr.py, tracker_utils.py) with the
settings of its `lqr_tracker.yaml` (`LqrSettings`):

- reference: the plan's rear-axle poses (x, y, heading) resampled every dt = 0.1 s from its start to its end
  (`get_interpolated_reference_trajectory_poses`); nothing else of the plan is used. A simeval plan is of the box
  centre (`simeval.tracking.Plan`), so the rear axle is the one that drives that centre: towed behind it from the
  vehicle's own heading (`reference_from_plan`).
- profiles (`speed_curvature_profiles`): the initial speed and the accelerations by least squares on the pose
  displacements with a jerk penalty 1e-4, then the initial curvature and curvature rates by least squares on the
  heading displacements with a curvature-rate penalty 1e-2 (and 1e-10 on the initial curvature).
- longitudinal: one-step LQR, q 10, r 1, on the speed 10 steps (1 s) ahead with the acceleration held:
  a = -(B q / (B^2 q + r)) (v - v_ref(t + 1 s)), B = 1 s, i.e. -(10/11) (v - v_ref).
- lateral: state [lateral error, heading error, steering angle] of the rear axle against the reference pose at the
  current time, input the steering rate held over the 10 steps; the linear time-varying model
  e' = e + v dt psi, psi' = psi + v dt (steering / wheelbase - kappa_ref), steering' = steering + dt u, along the
  speeds v0 + k a dt and the reference curvatures; one-step LQR on the state after 10 steps, q [1, 10, 0], r 1,
  heading and steering differences wrapped.
- stopping: when both the speed and the reference speed are at most 0.2 m/s, a = -0.5 (v - v_ref), steering rate 0.
- limits: none in the tracker, as nuPlan's (its commands are not clipped); the bicycle clips the steering angle to
  +-pi/3 and lags both commands (0.2 s, 0.05 s). The replay env keeps the speed from going below 0 (nuPlan's can).

Differences from nuPlan: nuPlan replans at every step, so its reference always starts now; simeval's plan starts at
its replanning step (`--replan-hz`) and the tracker reads it at the time since then, as nuPlan's code does for any
current time. The wheelbase is the vehicle's length scaled as nuPlan's car (`simeval.dynamics.wheelbase_m`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simeval.dynamics import SIMULATION_STEP_S, RearAxleState, principal_angle_rad, rear_axle_to_centre_m
from simeval.tracking import Plan, plan_array


@dataclass(frozen=True)
class LqrSettings:
    """nuPlan's lqr_tracker.yaml, each field under its name there.

    q_longitudinal, r_longitudinal: speed-error and acceleration weights [10], [1].
    q_lateral: weights of [lateral error [m], heading error [rad], steering angle [rad]] [1, 10, 0].
    r_lateral: steering-rate weight [1].
    discretization_time_s: [s] 0.1; tracking_horizon: steps of it the LQR looks ahead (10: 1 s).
    jerk_penalty, curvature_rate_penalty, initial_curvature_penalty: the profile fit's regularisation
        (1e-4, 1e-2, tracker_utils' INITIAL_CURVATURE_PENALTY 1e-10).
    stopping_proportional_gain [1/s] 0.5, stopping_velocity_mps [m/s] 0.2: the stopping controller.
    """

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    discretization_time_s: float = SIMULATION_STEP_S
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_proportional_gain: float = 0.5
    stopping_velocity_mps: float = 0.2

    def __post_init__(self) -> None:
        if self.tracking_horizon < 2:
            raise ValueError(f"LqrSettings.tracking_horizon {self.tracking_horizon}: must be at least 2 (with one "
                             "Euler step the steering rate cannot move the lateral error)")
        if not (self.discretization_time_s > 0 and self.jerk_penalty > 0 and self.curvature_rate_penalty > 0
                and self.initial_curvature_penalty > 0 and self.r_longitudinal > 0 and self.r_lateral > 0):
            raise ValueError(f"LqrSettings: the step, the penalties and the r weights must be positive, got {self}")


# ---------------------------------------------------------------- the profile fit


def integrate_profile(initial: float, derivatives, dt_s: float) -> np.ndarray:
    """(M + 1,) the profile from `initial` and M derivatives held over `dt_s` each (first value `initial`)."""
    return initial + np.concatenate([[0.0], np.cumsum(np.asarray(derivatives, dtype=np.float64) * dt_s)])


def _difference_matrix(rows: int) -> np.ndarray:
    """(rows, rows + 1): x -> [x1 - x0, ..., x_rows - x_(rows-1)]."""
    return np.eye(rows, rows + 1, k=1) - np.eye(rows, rows + 1)


def _regularised_least_squares(normal: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The solution of the normal equations `normal` x = `rhs` (nuPlan: pinv(normal) @ rhs). The penalties make
    `normal` positive definite, where pinv is its inverse: a linear solve gives the same x and is far cheaper than
    pinv's SVD (150 ms for 60 unknowns on a busy CPU, per replan); pinv stays the fallback for a singular one."""
    try:
        return np.linalg.solve(normal, rhs)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(normal) @ rhs


def fit_speed_profile(xy_displacements, headings_rad, dt_s: float, jerk_penalty: float) -> tuple[float, np.ndarray]:
    """(initial speed [m/s], accelerations (M - 1,) [m/s^2]) whose Euler motion along `headings_rad` (M,) best gives
    the M displacements `xy_displacements` (M, 2) [m]: least squares with `jerk_penalty` on the acceleration steps.

    Displacement k = (v0 + dt sum_{j<k} a_j) dt (cos h_k, sin h_k)."""
    d = np.asarray(xy_displacements, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(headings_rad, dtype=np.float64)
    m = len(d)
    if h.shape != (m,) or m < 3:
        raise ValueError(f"fit_speed_profile: expected M >= 3 displacements and M headings, got {d.shape} and {h.shape}")
    direction = np.stack([np.cos(h), np.sin(h)], axis=1) * dt_s  # (M, 2)
    a = np.zeros((m, 2, m))
    a[:, :, 0] = direction
    lower = np.tri(m, m - 1, k=-1)  # step k uses the accelerations before it
    a[:, :, 1:] = direction[:, :, None] * dt_s * lower[:, None, :]
    a = a.reshape(2 * m, m)
    jerk = np.hstack([np.zeros((m - 2, 1)), _difference_matrix(m - 2)])
    x = _regularised_least_squares(a.T @ a + jerk_penalty * jerk.T @ jerk, a.T @ d.reshape(-1))
    return float(x[0]), x[1:]


def fit_curvature_profile(heading_displacements_rad, speeds_mps, dt_s: float, curvature_rate_penalty: float,
                          initial_curvature_penalty: float) -> tuple[float, np.ndarray]:
    """(initial curvature [1/m], curvature rates (M - 1,) [1/(m s)]) whose heading change v_k kappa_k dt best gives
    the M heading displacements at the M speeds `speeds_mps`: least squares with `curvature_rate_penalty` on the
    rates and `initial_curvature_penalty` on the initial curvature (so a standing start is still determined)."""
    y = np.asarray(heading_displacements_rad, dtype=np.float64)
    v = np.asarray(speeds_mps, dtype=np.float64)
    m = len(y)
    if v.shape != (m,) or m < 2:
        raise ValueError(f"fit_curvature_profile: expected M >= 2 heading displacements and M speeds, got {y.shape}, {v.shape}")
    a = np.tri(m) * (v * dt_s**2)[:, None]  # heading change k = v_k dt (kappa_0 + dt sum_{j<k} rate_j)
    a[:, 0] = v * dt_s
    q = curvature_rate_penalty * np.eye(m)
    q[0, 0] = initial_curvature_penalty
    x = _regularised_least_squares(a.T @ a + q, a.T @ y)
    return float(x[0]), x[1:]


def speed_curvature_profiles(poses, dt_s: float, jerk_penalty: float, curvature_rate_penalty: float,
                             initial_curvature_penalty: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(speeds (N-1,) [m/s], accelerations (N-2,), curvatures (N-1,) [1/m], curvature rates (N-2,)) of N poses
    (N, 3) [x [m], y [m], heading [rad]] `dt_s` apart: `fit_speed_profile` on their displacements along the
    headings they start from, then `fit_curvature_profile` on their heading changes at those speeds
    (get_velocity_curvature_profiles_with_derivatives_from_poses)."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 4:
        raise ValueError(f"speed_curvature_profiles: expected (N >= 4, 3) poses, got {p.shape}")
    diff = np.diff(p, axis=0)
    turns = np.array([principal_angle_rad(a) for a in diff[:, 2]])
    v0, accel = fit_speed_profile(diff[:, :2], p[:-1, 2], dt_s, jerk_penalty)
    speeds = integrate_profile(v0, accel, dt_s)
    k0, rates = fit_curvature_profile(turns, speeds, dt_s, curvature_rate_penalty, initial_curvature_penalty)
    return speeds, accel, integrate_profile(k0, rates, dt_s), rates


# ---------------------------------------------------------------- the reference of a plan


@dataclass(frozen=True, eq=False)
class LqrReference:
    """What the LQR tracks of one plan, world frame, times since the plan's start.

    t_s:             (N,) [s] 0, dt, ... up to the plan's end.
    poses:           (N, 3) the rear axle's [x [m], y [m], heading [rad] (unwrapped)] at those times.
    speed_mps:       (N-1,) [m/s] the fitted speed profile at t_s[:-1].
    curvature_per_m: (N-1,) [1/m] the fitted curvature profile at t_s[:-1].
    """

    t_s: np.ndarray
    poses: np.ndarray
    speed_mps: np.ndarray
    curvature_per_m: np.ndarray


def reference_from_poses(t_s, poses, settings: LqrSettings = LqrSettings()) -> LqrReference:
    """The LqrReference of rear-axle poses (N, 3) at times `t_s` (N,) [s], `settings.discretization_time_s` apart."""
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(poses, dtype=np.float64)
    if p.shape != (len(t), 3):
        raise ValueError(f"reference_from_poses: expected (N, 3) poses for N = {len(t)} times, got {p.shape}")
    speeds, _, curvatures, _ = speed_curvature_profiles(p, settings.discretization_time_s, settings.jerk_penalty,
                                                        settings.curvature_rate_penalty,
                                                        settings.initial_curvature_penalty)
    return LqrReference(t, p, speeds, curvatures)


REAR_AXLE_SUBSTEPS = 10  # Euler substeps per reference step of the rear axle towed behind the plan's centre


def reference_from_plan(plan: Plan, length_m: float, yaw_rad: float,
                        settings: LqrSettings = LqrSettings()) -> LqrReference:
    """The LqrReference of a (box-centre) plan for a vehicle of `length_m` heading `yaw_rad` [rad] at its start: the
    rear axle that drives the plan's centre, every dt from 0 to the plan's end.

    A rear axle moves along the body heading and the centre lies d = `rear_axle_to_centre_m` ahead of it, so the
    heading follows the centre like a towed trailer, yaw' = (c' . n(yaw)) / d (n: the heading's left normal),
    integrated from the vehicle's own heading (Euler, REAR_AXLE_SUBSTEPS per dt): the reference starts at the
    vehicle's rear axle, as nuPlan's (which starts at the current state) does."""
    dt = settings.discretization_time_s
    n = int(math.floor(plan.duration_s / dt + 1e-9))
    h = dt / REAR_AXLE_SUBSTEPS
    fine = np.arange(n * REAR_AXLE_SUBSTEPS + 1) * h
    velocity = plan.spline(fine, 1)  # (F, 2) [m/s] the centre's
    d = rear_axle_to_centre_m(length_m)
    yaw = np.empty(len(fine))
    yaw[0] = float(yaw_rad)
    for i in range(len(fine) - 1):
        normal_speed = -velocity[i, 0] * math.sin(yaw[i]) + velocity[i, 1] * math.cos(yaw[i])
        yaw[i + 1] = yaw[i] + normal_speed / d * h
    body = yaw[::REAR_AXLE_SUBSTEPS]
    centre = plan_array(plan, fine[::REAR_AXLE_SUBSTEPS])[:, :2]
    poses = np.stack([centre[:, 0] - d * np.cos(body), centre[:, 1] - d * np.sin(body), body], axis=1)
    return reference_from_poses(np.arange(n + 1) * dt, poses, settings)


# ---------------------------------------------------------------- the controller


def _one_step_lqr(x0: np.ndarray, reference: np.ndarray, a: np.ndarray, b: np.ndarray, g: np.ndarray, q: np.ndarray,
                  r: float, angle_indices: tuple[int, ...] = ()) -> float:
    """The input u minimising |A x0 + B u + g - reference|_Q^2 + r u^2 (LQRTracker._solve_one_step_lqr), with the
    zero-input error's `angle_indices` wrapped to [-pi, pi)."""
    error = a @ x0 + g - reference
    for i in angle_indices:
        error[i] = principal_angle_rad(float(error[i]))
    return float(-np.linalg.solve(b.T @ q @ b + r, b.T @ q @ error)[0])


def longitudinal_accel_mps2(speed_mps: float, reference_speed_mps: float, settings: LqrSettings = LqrSettings()) -> float:
    """[m/s^2] the acceleration that, held over the horizon, best reaches the reference speed (one-step LQR)."""
    horizon_s = settings.tracking_horizon * settings.discretization_time_s
    return _one_step_lqr(np.array([speed_mps]), np.array([reference_speed_mps]), np.eye(1), np.array([[horizon_s]]), np.zeros(1),
                         np.array([[settings.q_longitudinal]]), settings.r_longitudinal)


def lateral_steering_rate_radps(lateral_state, speeds_mps, curvatures_per_m, wheelbase: float,
                                settings: LqrSettings = LqrSettings()) -> float:
    """[rad/s] the steering rate that, held over the horizon, best zeroes the lateral state [lateral error [m],
    heading error [rad], steering angle [rad]] along the horizon's speeds and reference curvatures (H,) each."""
    dt = settings.discretization_time_s
    a, b, g = np.eye(3), np.zeros((3, 1)), np.zeros(3)
    steer_input = np.array([[0.0], [0.0], [dt]])
    for v, kappa in zip(np.asarray(speeds_mps, dtype=np.float64), np.asarray(curvatures_per_m, dtype=np.float64)):
        step = np.eye(3)
        step[0, 1] = v * dt
        step[1, 2] = v * dt / wheelbase
        a, b, g = step @ a, step @ b + steer_input, step @ g + np.array([0.0, -v * kappa * dt, 0.0])
    return _one_step_lqr(np.asarray(lateral_state, dtype=np.float64), np.zeros(3), a, b, g, np.diag(settings.q_lateral),
                         settings.r_lateral, angle_indices=(1, 2))


def reference_pose_at(reference: LqrReference, t_s: float) -> tuple[float, float, float]:
    """(x [m], y [m], heading [rad]) of the reference's rear axle at `t_s` [s] (linear, held past the ends)."""
    return tuple(float(np.interp(t_s, reference.t_s, reference.poses[:, i])) for i in range(3))


def lqr_controls(reference: LqrReference, t_s: float, state: RearAxleState, wheelbase: float,
                 settings: LqrSettings = LqrSettings()) -> tuple[float, float]:
    """(acceleration [m/s^2], steering rate [rad/s]) commands for the bicycle in `state` at `t_s` [s] since the
    reference's start (LQRTracker.track_trajectory; see the module docstring)."""
    dt, horizon = settings.discretization_time_s, settings.tracking_horizon
    x_ref, y_ref, heading_ref = reference_pose_at(reference, t_s)
    dx, dy = state.x_m - x_ref, state.y_m - y_ref
    lateral = np.array([-dx * math.sin(heading_ref) + dy * math.cos(heading_ref),
                        principal_angle_rad(state.yaw_rad - heading_ref), state.steering_rad])
    knots = reference.t_s[:-1]
    v_ref = float(np.interp(t_s + horizon * dt, knots, reference.speed_mps))
    curvatures = np.interp(t_s + np.arange(horizon) * dt, knots, reference.curvature_per_m)
    v0 = state.speed_mps
    if v_ref <= settings.stopping_velocity_mps and v0 <= settings.stopping_velocity_mps:
        return -settings.stopping_proportional_gain * (v0 - v_ref), 0.0
    accel = longitudinal_accel_mps2(v0, v_ref, settings)
    speeds = integrate_profile(v0, np.full(horizon, accel), dt)[:horizon]
    return accel, lateral_steering_rate_radps(lateral, speeds, curvatures, wheelbase, settings)

