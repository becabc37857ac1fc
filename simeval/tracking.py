"""Plans and their tracker: a predicted trajectory as a smooth world-frame plan, followed by an LQR at 10 Hz.

A predictor's trajectory (agent frame, 12 points at 0.5 .. 6 s) becomes a `Plan`: a C2 cubic spline in time
through the current position (t = 0, its slope a start velocity: a policy's plan starts at the ego's speed and body
heading, leaving in the course that body moves in on the plan's own initial curvature, `body_course_rad`) and the
12 points, in the world frame; such a plan from the body joins the points' path no sooner than half the steering
rate can follow from the ego's offset to it (`join_knot`: the points before are skipped). `plan_state` gives its
position, heading, speed and curvature at any t (past its end the plan goes on straight at its last speed).

`track` is one control step on a plan, after nuPlan's LQR tracker (`lqr.py`; differences: docs/closed-loop.md rows
10-13), on the kinematic bicycle of `simeval.dynamics` (highway-env's, pivoting on half the vehicle length,
explicit Euler at dt):

- lateral: state x = [lateral error e [m], heading error psi [rad]] against the plan at the current time, input
  the lateral acceleration a = v^2 (kappa - kappa_ref) [m/s^2] added to the plan's curvature as feedforward.
  The bicycle's centre moves along yaw + beta (beta ~ kappa L / 2), so the heading reference is the plan's
  course minus its slip angle (plus half a step's course change: an Euler step moves along the chord) and one
  Euler step is e' = e + v dt (psi + L/2 (kappa - kappa_ref)), psi' = psi + v dt (kappa - kappa_ref). Gains from
  the discrete-time Riccati equation (scipy), cached per speed. A plan curving tighter than the car can at full
  steering is aimed at with the tightest curvature it can drive.
- longitudinal: a = -(10/11) (v - v_ref(t + 1.1 s)) - 1.0 e_s: nuPlan's one-step LQR with q 10, r 1 (its reference
  1 s ahead), plus a feedback on the along-track error e_s [m] (ego ahead of the plan now: positive) that nuPlan
  lacks (`TrackerGains`); stopping mode (nuPlan's)
  when both the speed and the reference speed are at most 0.2 m/s: a = -0.5 (v - v_ref), steering held.
- limits (nuPlan's LQR clips nothing; the simulators here do): acceleration +-5 m/s^2 (highway-env's action
  range), never a deceleration that would reverse within the step, steering +-pi/4 and its rate
  `MAX_STEERING_RATE_RADPS`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.linalg import solve_discrete_are

from simeval.dynamics import (ACCELERATION_RANGE_MPS2, MAX_SIN_SLIP, SIMULATION_STEP_S, STEERING_RANGE_RAD,
                               steering_for_curvature)
from simeval.geometry import agent_to_world
from simeval.scene import FUTURE_STEPS, HISTORY_HZ, Pose

CONTROL_DT_S = SIMULATION_STEP_S  # [s] the tracker's step: one control per simulation step (nuPlan's discretization_time)
# [rad/s] front-wheel angle rate limit: NHTSA's fishhook rollover manoeuvre turns the hand wheel at 720 deg/s, which
# over a typical 16:1 steering ratio is 0.79 rad/s at the road wheels, about the fastest a driver or steering robot
# steers. highway-env's sharpest corner, the roundabout entry meeting the ring at ~0.9 rad, needs >= 0.7 rad/s at its
# 8 m/s (0.5 rad/s runs wide and off the road there); a 1 m correction on the highway needs only ~0.05 rad/s.
MAX_STEERING_RATE_RADPS = 0.8
PLAN_TABLE_DT_S = 0.05  # [s] resolution of a plan's heading / speed / curvature tables
HEADING_MIN_SPEED_MPS = 0.2  # [m/s] below this the spline's direction is noise: the plan keeps its last heading
CURVATURE_MIN_SPEED_MPS = 0.5  # [m/s] below this the plan's curvature is taken as 0
MAX_PLAN_CURVATURE_PER_M = 1.0  # [1/m] curvature clip (a 1 m radius: beyond any car's turning circle)
# [rad] a plan whose initial slip is below this is straight (its points' rounding: agent_to_world leaves ~1e-15 m)
# and leaves in the body heading itself, so a straight road is driven with the heading exactly unchanged
STRAIGHT_SLIP_RAD = 1e-9


@dataclass(frozen=True, eq=False)
class Plan:
    """A world-frame plan: a cubic spline in time through the current position and the predicted points.

    t_s:   (N,) [s] knot times since the plan's start, 0 first, increasing.
    xy:    (N, 2) [m] world-frame knots, the current position first.
    table_t_s, table_yaw_rad, table_speed_mps, table_curvature_per_m: (M,) the heading [rad] (unwrapped),
           speed along the heading [m/s] (>= 0) and signed curvature [1/m] (left positive) every
           PLAN_TABLE_DT_S from 0 to the last knot, which `plan_state` interpolates.
    spline: the scipy CubicSpline x(t), y(t): clamped to the start velocity at t = 0, not-a-knot at the end (so
            it goes on with the trend of the last points).
    """

    t_s: np.ndarray
    xy: np.ndarray
    table_t_s: np.ndarray
    table_yaw_rad: np.ndarray
    table_speed_mps: np.ndarray
    table_curvature_per_m: np.ndarray
    spline: CubicSpline

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


@dataclass(frozen=True)
class PlanState:
    """The plan at one time: position [m], heading [rad], speed [m/s], curvature [1/m] (left positive)."""

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    curvature_per_m: float


def make_plan(t_s, xy, yaw_rad: float, speed_mps: float) -> Plan:
    """The plan through `xy` (N, 2) [m] at times `t_s` (N,) [s] (t_s[0] = 0: the current position), leaving
    the first point at heading `yaw_rad` [rad] and speed `speed_mps` [m/s].

    The heading of the plan is the direction of the spline's velocity; where the spline is slower than
    HEADING_MIN_SPEED_MPS or turns back on itself (a stop that overshoots), the heading is held and the speed
    along it is 0, so a plan never asks to reverse.
    """
    t = np.asarray(t_s, dtype=np.float64)
    pts = np.asarray(xy, dtype=np.float64)
    if t.ndim != 1 or pts.shape != (len(t), 2) or len(t) < 2:
        raise ValueError(f"make_plan: expected t_s (N,) and xy (N, 2) with N >= 2, got {t.shape} and {pts.shape}")
    if abs(t[0]) > 1e-9 or np.any(np.diff(t) <= 0) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(pts))):
        raise ValueError("make_plan: t_s must start at 0 and increase, and all values must be finite")
    v0 = max(0.0, float(speed_mps)) * np.array([math.cos(yaw_rad), math.sin(yaw_rad)])
    spline = CubicSpline(t, pts, axis=0, bc_type=((1, v0), "not-a-knot"))
    n = int(round(t[-1] / PLAN_TABLE_DT_S))
    tt = np.append(np.arange(n) * PLAN_TABLE_DT_S, t[-1]) if n >= 1 else np.array([0.0, t[-1]])
    vel, acc = spline(tt, 1), spline(tt, 2)
    norm = np.hypot(vel[:, 0], vel[:, 1])
    raw = np.arctan2(vel[:, 1], vel[:, 0])
    yaw = np.empty(len(tt))
    prev = float(yaw_rad)
    for i in range(len(tt)):
        d = math.remainder(raw[i] - prev, 2 * math.pi)
        if norm[i] >= HEADING_MIN_SPEED_MPS and abs(d) < math.pi / 2:
            prev = prev + d
        yaw[i] = prev
    speed = np.maximum(0.0, vel[:, 0] * np.cos(yaw) + vel[:, 1] * np.sin(yaw))
    with np.errstate(divide="ignore", invalid="ignore"):
        curvature = (vel[:, 0] * acc[:, 1] - vel[:, 1] * acc[:, 0]) / norm**3
    curvature = np.where(speed >= CURVATURE_MIN_SPEED_MPS, curvature, 0.0)
    curvature = np.clip(np.nan_to_num(curvature), -MAX_PLAN_CURVATURE_PER_M, MAX_PLAN_CURVATURE_PER_M)
    for arr in (t, pts, tt, yaw, speed, curvature):
        arr.setflags(write=False)
    return Plan(t, pts, tt, yaw, speed, curvature, spline)


def prediction_times_s(n: int = FUTURE_STEPS, hz: float = HISTORY_HZ) -> np.ndarray:
    """(n,) [s] the times of a predicted trajectory's points: 0.5 s .. 6 s."""
    return np.arange(1, n + 1) / hz


def plan_from_trajectory(trajectory, pose: Pose, speed_mps: float, hz: float = HISTORY_HZ,
                         course_rad: float | None = None, start: Pose | None = None,
                         length_m: float | None = None) -> Plan:
    """The world-frame plan of an agent-frame trajectory (T, 2) [m] at 1/hz .. T/hz s, from `pose` at `speed_mps`.

    course_rad: [rad] the world direction the plan leaves its start in (default the start's heading). Pass
    Pose(0, 0, pi / 2) for a plan in the agent frame itself.
    length_m: [m] given (and no course_rad), the plan starts at the body heading of a bicycle of this length: it
    leaves in `body_course_rad`, the direction that body moves in when it steers the plan's own initial curvature,
    and passes through the points from `join_knot` on (those before ask for more than the steering rate gives).
    start: where the plan starts (default `pose`): the trajectory stays in `pose`'s frame, its first knot moves
    (nuPlan's log-future planner starts at the logged state, not at the ego).
    """
    traj = np.asarray(trajectory, dtype=np.float64).reshape(-1, 2)
    world = agent_to_world(traj, pose)
    times = prediction_times_s(len(traj), hz)
    origin = pose if start is None else start
    if course_rad is None and length_m is not None:  # a plan from the body: it joins its path where the car can
        first = join_knot(times, world, origin, speed_mps)
        times, world = times[first:], world[first:]
    t = np.concatenate([[0.0], times])
    xy = np.concatenate([[[origin.x_m, origin.y_m]], world])
    if course_rad is None:
        course_rad = origin.yaw_rad if length_m is None else body_course_rad(t, xy, origin.yaw_rad, speed_mps, length_m)
    return make_plan(t, xy, course_rad, speed_mps)


def join_knot(times_s, xy, start: Pose, speed_mps: float,
              max_steering_rate_radps: float = MAX_STEERING_RATE_RADPS) -> int:
    """The index of the first of the predicted points `xy` (N, 2) [m] world at `times_s` (N,) [s] that a plan from
    `start` at `speed_mps` [m/s] may pass through: the first at or after `join_time_s` of the start's offset from
    the path of the points (their not-a-knot spline, extrapolated to t = 0); 0 where that is at most the first
    point's time, the last point at most, and 0 below CURVATURE_MIN_SPEED_MPS (where a plan's curvature is 0 and
    no steering moves the car sideways).

    Why: the plan's spline joins the path at its first point, 0.5 s ahead, which is 1 m at 2 m/s; from 0.1 m beside
    the path that join asks for more lateral acceleration than the steering rate builds, the tracker falls behind
    it, the next replan starts from a steering angle 0.3-0.5 s late and at 2 Hz the ego swung about its lane
    (docs/closed-loop.md, "Tracker and vehicle options")."""
    t = np.asarray(times_s, dtype=np.float64)
    pts = np.asarray(xy, dtype=np.float64)
    if len(t) < 2 or speed_mps < CURVATURE_MIN_SPEED_MPS:
        return 0
    path = CubicSpline(t, pts, axis=0)  # not-a-knot: the path the points lie on, back to t = 0
    p0, d0 = path(0.0), path(0.0, 1)
    norm = math.hypot(float(d0[0]), float(d0[1]))
    if norm < HEADING_MIN_SPEED_MPS:
        return 0
    offset = (-(start.x_m - p0[0]) * d0[1] + (start.y_m - p0[1]) * d0[0]) / norm  # [m] left of the path
    join = join_time_s(offset, speed_mps, max_steering_rate_radps)
    return min(int(np.searchsorted(t, join - 1e-9)), len(t) - 1)


def join_time_s(offset_m: float, speed_mps: float, max_steering_rate_radps: float = MAX_STEERING_RATE_RADPS) -> float:
    """[s] the shortest join onto a path from `offset_m` [m] beside it at `speed_mps` [m/s] that the steering rate
    can follow with half its rate, leaving the other half to the tracker's feedback.

    A join y(t) = offset (1 - 3 u^2 + 2 u^3), u = t / T, starts with the lateral acceleration 6 offset / T^2. The
    bicycle's centre moves sideways at v sin(beta) (beta the slip angle, tan beta = tan(steering) / 2), so the
    lateral acceleration it builds at once is v beta' <= v steering_rate / 2; with half that rate,
    T = sqrt(24 |offset| / (v steering_rate)): 1.7 s for 0.1 m at 1 m/s, 0.5 s at 10 m/s for 0.08 m, at 25 m/s for
    0.21 m."""
    return math.sqrt(24.0 * abs(offset_m) / (max(speed_mps, 1e-9) * max_steering_rate_radps))


def body_course_rad(t_s, xy, body_yaw_rad: float, speed_mps: float, length_m: float,
                    max_steering_rad: float = STEERING_RANGE_RAD) -> float:
    """[rad] the course c a plan through `xy` (N, 2) [m] at `t_s` (N,) [s] (`make_plan`'s) leaves its start in, so
    that a bicycle of `length_m` with body heading `body_yaw_rad` moves in it when it steers the plan's initial
    curvature kappa_0(c): c = yaw + beta(kappa_0(c)), beta the slip angle of that curvature (as `track` aims at it:
    at most the car's tightest).

    Why not the course the car moves in now (yaw + the slip of its last steering angle): the tracker then starts
    each plan with a heading error of beta(kappa_0) - beta(last steering), which at low speed it corrects by
    steering further the same way (gain k_heading L / (2 v^2) > 1 below ~4 m/s), and a plan made at every step
    (`--replan-hz 10`) fed the slip back into the next plan's course until the car left its lane.

    A clamped spline's second derivative at t = 0 is A + m v0, linear in the start velocity v0 (A: the one
    starting at rest), and v0 x v0 = 0, so kappa_0(c) = (u(c) x A) / v^2, u(c) the unit vector of c: c is found
    by bisection on c - yaw - beta(kappa_0(c)), which is below 0 at yaw - beta_max and above at yaw + beta_max,
    between yaw and the side of beta(kappa_0(yaw)) (a plan straight ahead, its slip below STRAIGHT_SLIP_RAD, leaves in the body heading exactly).
    Below CURVATURE_MIN_SPEED_MPS the plan's curvature is 0 and the course is the body heading.
    """
    v = max(0.0, float(speed_mps))
    if v < CURVATURE_MIN_SPEED_MPS:
        return float(body_yaw_rad)
    at_rest = CubicSpline(np.asarray(t_s, dtype=np.float64), np.asarray(xy, dtype=np.float64), axis=0,
                          bc_type=((1, np.zeros(2)), "not-a-knot"))(0.0, 2)  # (2,) [m/s^2] A
    k_max = max_curvature_per_m(length_m, max_steering_rad)

    def excess(course: float) -> float:
        curvature = (math.cos(course) * at_rest[1] - math.sin(course) * at_rest[0]) / v**2
        return course - body_yaw_rad - slip_for_curvature(float(np.clip(curvature, -k_max, k_max)), length_m)

    at_body = excess(body_yaw_rad)  # -beta(kappa_0(yaw)): the root lies on the side of the slip there
    if abs(at_body) < STRAIGHT_SLIP_RAD:
        return float(body_yaw_rad)  # a straight plan leaves in the body heading exactly
    beta_max = slip_for_curvature(k_max, length_m)
    lo, hi = (body_yaw_rad, body_yaw_rad + beta_max) if at_body < 0 else (body_yaw_rad - beta_max, body_yaw_rad)
    for _ in range(40):  # 2^-40 of the bracket: below 1e-12 rad
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) < 0 else (lo, mid)
    return 0.5 * (lo + hi)


def plan_array(plan: Plan, times_s) -> np.ndarray:
    """(T, 5) [x [m], y [m], yaw [rad], speed [m/s], curvature [1/m]] of the plan at each of `times_s` [s] since
    its start (clamped at 0; past the end the plan goes on straight at its last heading and speed)."""
    t = np.maximum(0.0, np.atleast_1d(np.asarray(times_s, dtype=np.float64)))
    out = np.empty((len(t), 5))
    end = plan.duration_s
    inside = t <= end
    if inside.any():
        ti = t[inside]
        out[inside, :2] = plan.spline(ti)
        out[inside, 2] = np.interp(ti, plan.table_t_s, plan.table_yaw_rad)
        out[inside, 3] = np.interp(ti, plan.table_t_s, plan.table_speed_mps)
        out[inside, 4] = np.interp(ti, plan.table_t_s, plan.table_curvature_per_m)
    if not inside.all():
        yaw, speed = float(plan.table_yaw_rad[-1]), float(plan.table_speed_mps[-1])
        dt = t[~inside] - end
        out[~inside, 0] = plan.xy[-1, 0] + speed * dt * math.cos(yaw)
        out[~inside, 1] = plan.xy[-1, 1] + speed * dt * math.sin(yaw)
        out[~inside, 2], out[~inside, 3], out[~inside, 4] = yaw, speed, 0.0
    return out


def plan_state(plan: Plan, t_s: float) -> PlanState:
    """The plan at time `t_s` [s] since its start (see `plan_array`)."""
    return PlanState(*map(float, plan_array(plan, t_s)[0]))


# ---------------------------------------------------------------- the tracker


@dataclass(frozen=True)
class TrackerGains:
    """Weights and limits of `track` (see the module docstring).

    q_lateral:        weights of [lateral error [m], heading error [rad]]: nuPlan's q_lateral [1, 10].
    r_lateral:        [(m/s^2)^-2] weight of the lateral-acceleration input. nuPlan weighs the steering *rate*
                      (r 1) of a 3-state model; here the input is v^2 (kappa - kappa_ref), so one weight gives
                      the same time response at every speed (a curvature weight is ~v^4 times stiffer at speed).
                      0.2: 1 m of lateral error costs as much as 2.2 m/s^2 of lateral acceleration; a 1 m offset
                      with a 0.1 rad heading error settles below 0.1 m in 1.0-2.6 s at 5-25 m/s (overshoot < 0.3 m),
                      where nuPlan's r 1 on curvature would ask for 40 m/s^2 at 15 m/s.
    speed_gain_per_s: nuPlan's longitudinal law a = -gain (v - v_ref), gain = q / (q + r) = 10 / 11.
    position_gain_per_s2: [1/s^2] the along-track position feedback a -= gain * (ego ahead of the plan now) [m],
                      which nuPlan's law lacks: with speed feedback alone an ego that starts behind or ahead of
                      its plan (a logged plan starts at the logged state) stays so. 1.0 with the speed gain
                      damps the along-track error at 0.45 of critical (natural period ~6 s); measured on 12
                      replay episodes of the tracked log, 0.4 / 0.8 / 1.5 leave 0.18 / 0.15 / 0.12 m to the log.
    lookahead_s:      [s] the reference speed is the plan's at t + lookahead: 1.1 s = 1 / speed_gain, so that a
                      steady acceleration is tracked without an along-track lag (nuPlan's 10 steps of 0.1 s feed
                      only 10/11 of it forward: 0.18 m behind at 2 m/s^2 against the position gain 1.0).
    stopping_speed_mps, stopping_gain_per_s: nuPlan's stopping mode (0.2 m/s, 0.5).
    max_accel_mps2:   [m/s^2] |acceleration| limit (highway-env's ContinuousAction range).
    max_steering_rad, max_steering_rate_radps: front-wheel angle and its rate limit.
    min_model_speed_mps: [m/s] the lateral model's speed floor (at 0 the heading cannot be steered).
    """

    q_lateral: tuple[float, float] = (1.0, 10.0)
    r_lateral: float = 0.2
    speed_gain_per_s: float = 10.0 / 11.0
    position_gain_per_s2: float = 1.0
    lookahead_s: float = 1.1
    stopping_speed_mps: float = 0.2
    stopping_gain_per_s: float = 0.5
    max_accel_mps2: float = ACCELERATION_RANGE_MPS2
    max_steering_rad: float = STEERING_RANGE_RAD
    max_steering_rate_radps: float = MAX_STEERING_RATE_RADPS
    min_model_speed_mps: float = 1.0


@lru_cache(maxsize=4096)
def _lqr_gain_cached(speed_mps: float, length_m: float, dt_s: float, q: tuple[float, float], r: float) -> tuple[float, float]:
    v = speed_mps
    a = np.array([[1.0, v * dt_s], [0.0, 1.0]])
    # input: lateral acceleration u = v^2 (kappa - kappa_ref); kappa - kappa_ref = u / v^2
    b = np.array([[dt_s * length_m / (2.0 * v)], [dt_s / v]])
    qm, rm = np.diag(q), np.array([[r]])
    p = solve_discrete_are(a, b, qm, rm)
    k = np.linalg.solve(rm + b.T @ p @ b, b.T @ p @ a)
    return float(k[0, 0]), float(k[0, 1])


def lqr_gain(speed_mps: float, length_m: float, dt_s: float = CONTROL_DT_S,
             gains: TrackerGains = TrackerGains()) -> tuple[float, float]:
    """(k_lateral [1/s^2], k_heading [m/s^2/rad]): the lateral acceleration command is -(k_lat e + k_head psi).

    The infinite-horizon discrete LQR of the module docstring's error model at `speed_mps` (floored at
    gains.min_model_speed_mps, rounded to 0.05 m/s for the cache).
    """
    v = max(gains.min_model_speed_mps, round(float(speed_mps) * 20.0) / 20.0)
    return _lqr_gain_cached(v, float(length_m), float(dt_s), tuple(map(float, gains.q_lateral)), float(gains.r_lateral))


def max_curvature_per_m(length_m: float, max_steering_rad: float = STEERING_RANGE_RAD) -> float:
    """[1/m] the tightest curvature the bicycle drives at its steering limit: sin(beta_max) / (L / 2)."""
    return math.sin(math.atan(0.5 * math.tan(max_steering_rad))) / (length_m / 2.0)


def slip_for_curvature(curvature_per_m: float, length_m: float) -> float:
    """[rad] the bicycle's slip angle on a path of `curvature_per_m` (sin beta = kappa L / 2)."""
    return math.asin(float(np.clip(curvature_per_m * length_m / 2.0, -MAX_SIN_SLIP, MAX_SIN_SLIP)))


def tracking_errors(ref: PlanState, x_m: float, y_m: float, yaw_rad: float, length_m: float,
                    step_m: float = 0.0) -> tuple[float, float]:
    """(lateral error [m], left of the plan positive; heading error [rad]) of a pose against a plan state.

    The heading error is against the body heading that drives along the plan: its course minus the slip angle,
    turned by half the course change over the next `step_m` [m] of travel (an Euler step moves along the chord,
    not the tangent: without it a curve is tracked with a steady offset to its outside, 0.17 m on R 50 m at 15 m/s).
    """
    dx, dy = x_m - ref.x_m, y_m - ref.y_m
    lateral = -dx * math.sin(ref.yaw_rad) + dy * math.cos(ref.yaw_rad)
    body_ref = ref.yaw_rad + 0.5 * ref.curvature_per_m * step_m - slip_for_curvature(ref.curvature_per_m, length_m)
    return lateral, math.remainder(yaw_rad - body_ref, 2 * math.pi)


def track(plan: Plan, t_s: float, x_m: float, y_m: float, yaw_rad: float, speed_mps: float, steering_rad: float,
          length_m: float, dt_s: float = CONTROL_DT_S, gains: TrackerGains = TrackerGains(),
          ref: PlanState | None = None) -> tuple[float, float]:
    """One tracker step: (acceleration [m/s^2], front-wheel angle [rad], left positive) for the next `dt_s`.

    t_s: [s] the time since the plan's start; (x, y, yaw, speed): the ego's world state; steering_rad: the
    front-wheel angle applied in the last step (for the rate limit); length_m: the bicycle's length;
    ref: `plan_state(plan, t_s)` where the caller has it already (None: computed here).
    """
    ref = plan_state(plan, t_s) if ref is None else ref
    k_max = max_curvature_per_m(length_m, gains.max_steering_rad)
    if abs(ref.curvature_per_m) > k_max:  # the plan turns tighter than the car can: aim at what it can
        ref = replace(ref, curvature_per_m=math.copysign(k_max, ref.curvature_per_m))
    v_ref = plan_state(plan, t_s + gains.lookahead_s).speed_mps
    v = max(0.0, float(speed_mps))
    max_delta = gains.max_steering_rate_radps * dt_s
    if v <= gains.stopping_speed_mps and v_ref <= gains.stopping_speed_mps:
        accel = -gains.stopping_gain_per_s * (v - v_ref)
        steering = float(steering_rad)  # steering rate 0
    else:
        along = (x_m - ref.x_m) * math.cos(ref.yaw_rad) + (y_m - ref.y_m) * math.sin(ref.yaw_rad)
        accel = -gains.speed_gain_per_s * (v - v_ref) - gains.position_gain_per_s2 * along
        lateral, heading = tracking_errors(ref, x_m, y_m, yaw_rad, length_m, step_m=v * dt_s)
        k_lat, k_head = lqr_gain(v, length_m, dt_s, gains)
        v_model = max(gains.min_model_speed_mps, v)
        curvature = ref.curvature_per_m - (k_lat * lateral + k_head * heading) / v_model**2
        steering = steering_for_curvature(curvature, length_m, gains.max_steering_rad)
        steering = float(np.clip(steering, steering_rad - max_delta, steering_rad + max_delta))
    accel = float(np.clip(accel, -gains.max_accel_mps2, gains.max_accel_mps2))
    accel = max(accel, -v / dt_s)  # never reverse within the step
    steering = float(np.clip(steering, -gains.max_steering_rad, gains.max_steering_rad))
    return accel, steering
