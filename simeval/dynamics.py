"""The one vehicle model: highway-env's kinematic bicycle, its inverse, the action convention, and nuPlan's bicycle.

highway-env moves every vehicle with a kinematic bicycle that pivots on half the vehicle's length
(`Vehicle.step`): slip angle beta = atan(tan(steering) / 2), yaw rate = speed * sin(beta) / (length / 2).
simeval uses the same model for the nuScenes-replay ego, for the yaw rate of highway-env vehicles and, inverted,
in the tracking controller, so one policy drives both simulators. Angles here are right-handed
(counter-clockwise, i.e. left, positive); highway-env's ContinuousAction steers clockwise-positive on its
y-down screen, which `action_to_controls` / `controls_to_action` translate.

nuPlan's ego model (`RearAxleState`, `rear_axle_step`; the replay ego of `--tracker lqr`) is its
`KinematicBicycleModel` (nuplan/planning/simulation/controller/motion_model/kinematic_bicycle.py): the state is the
rear axle's pose and longitudinal speed, the applied acceleration and the front-wheel angle; yaw rate =
v tan(steering) / wheelbase; the commands (acceleration, steering rate) pass first-order lags (0.2 s, 0.05 s)
before they act, and the steering angle is clipped to +-pi/3. Its geometry scales nuPlan's one car (the Pacifica
of vehicle_parameters.py: length 4.049 + 1.127 = 5.176 m, wheelbase 3.089 m, rear axle 1.127 m ahead of the rear
bumper) to the vehicle's length: nuPlan never derives a wheelbase (its ego is always that car), and scaling both
its wheelbase and rear overhang with the length is the one rule that gives nuPlan's car exactly and stays valid
for every length (a fixed 1.127 m overhang and 0.96 m front overhang would leave a 1.7 m bicycle no wheelbase).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# [s] the one simulation step of simeval's closed loop (10 Hz, highway-env's and nuPlan's): the replay env, the
# highway-env settings, the tracker and the IDM integrate at it; everything that steps a vehicle imports it
SIMULATION_STEP_S = 0.1
ACCELERATION_RANGE_MPS2 = 5.0  # [m/s^2] highway-env ContinuousAction: action[0] = +-1 maps to +-this
STEERING_RANGE_RAD = math.pi / 4  # [rad] highway-env ContinuousAction: action[1] = +-1 maps to +-this
MAX_SIN_SLIP = 0.99  # |sin(beta)| the inverse model asks for at most (beyond: no steering angle reaches it)


def slip_angle_rad(steering_left_rad: float) -> float:
    """[rad] slip angle beta of the bicycle for a front-wheel angle (left positive)."""
    return math.atan(0.5 * math.tan(steering_left_rad))


def yaw_rate_radps(speed_mps: float, steering_left_rad: float, length_m: float) -> float:
    """[rad/s] counter-clockwise yaw rate of the bicycle at `speed_mps` with front-wheel angle `steering_left_rad`."""
    return speed_mps * math.sin(slip_angle_rad(steering_left_rad)) / (length_m / 2.0)


def bicycle_step(x_m: float, y_m: float, yaw_rad: float, speed_mps: float, accel_mps2: float,
                 steering_left_rad: float, length_m: float, dt_s: float) -> tuple[float, float, float, float]:
    """One explicit-Euler step of highway-env's bicycle (`Vehicle.step`) in a right-handed frame.

    Returns (x [m], y [m], yaw [rad], speed [m/s]); the speed does not go below 0 (no reversing).
    """
    beta = slip_angle_rad(steering_left_rad)
    x_m += speed_mps * math.cos(yaw_rad + beta) * dt_s
    y_m += speed_mps * math.sin(yaw_rad + beta) * dt_s
    yaw_rad += speed_mps * math.sin(beta) / (length_m / 2.0) * dt_s
    speed_mps = max(0.0, speed_mps + accel_mps2 * dt_s)
    return x_m, y_m, yaw_rad, speed_mps


def steering_for_curvature(curvature_per_m: float, length_m: float,
                           max_steering_rad: float = STEERING_RANGE_RAD) -> float:
    """[rad] front-wheel angle (left positive) whose steady-state path has curvature `curvature_per_m` [1/m].

    The inverse of the bicycle: curvature = sin(beta) / (length / 2), tan(steering) = 2 tan(beta); clipped to
    +-max_steering_rad.
    """
    sin_beta = float(np.clip(curvature_per_m * length_m / 2.0, -MAX_SIN_SLIP, MAX_SIN_SLIP))
    steering = math.atan(2.0 * math.tan(math.asin(sin_beta)))
    return float(np.clip(steering, -max_steering_rad, max_steering_rad))


def action_to_controls(action) -> tuple[float, float]:
    """highway-env ContinuousAction [acceleration, steering] in [-1, 1] -> (accel [m/s^2], steering left [rad]).

    Values outside [-1, 1] are clipped, as highway-env clips them.
    """
    a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
    return float(a[0]) * ACCELERATION_RANGE_MPS2, -float(a[1]) * STEERING_RANGE_RAD


def controls_to_action(accel_mps2: float, steering_left_rad: float) -> np.ndarray:
    """(accel [m/s^2], steering left [rad]) -> float32 (2,) highway-env ContinuousAction in [-1, 1]."""
    return np.clip(np.array([accel_mps2 / ACCELERATION_RANGE_MPS2, -steering_left_rad / STEERING_RANGE_RAD],
                            dtype=np.float32), -1.0, 1.0)


# ---------------------------------------------------------------- nuPlan's ego: the rear-axle kinematic bicycle

NUPLAN_LENGTH_M = 5.176  # [m] nuPlan's car (get_pacifica_parameters): front_length 4.049 + rear_length 1.127
NUPLAN_WHEELBASE_M = 3.089  # [m] its wheel_base
NUPLAN_REAR_OVERHANG_M = 1.127  # [m] its rear_length: rear axle to rear bumper
WHEELBASE_PER_LENGTH = NUPLAN_WHEELBASE_M / NUPLAN_LENGTH_M  # 0.597: wheelbase = this x the vehicle's length
# 0.282: the box centre lies this x the length ahead of the rear axle (nuPlan's rear_axle_to_center 1.461 m)
REAR_AXLE_TO_CENTRE_PER_LENGTH = (NUPLAN_LENGTH_M / 2.0 - NUPLAN_REAR_OVERHANG_M) / NUPLAN_LENGTH_M
ACCEL_TIME_CONSTANT_S = 0.2  # [s] KinematicBicycleModel accel_time_constant
STEERING_TIME_CONSTANT_S = 0.05  # [s] KinematicBicycleModel steering_angle_time_constant
MAX_STEERING_ANGLE_RAD = math.pi / 3  # [rad] KinematicBicycleModel max_steering_angle


def wheelbase_m(length_m: float) -> float:
    """[m] the rear-axle bicycle's wheelbase for a vehicle of `length_m` (nuPlan's car scaled: 3.089 of 5.176 m)."""
    return WHEELBASE_PER_LENGTH * float(length_m)


def rear_axle_to_centre_m(length_m: float) -> float:
    """[m] how far the box centre lies ahead of the rear axle for a vehicle of `length_m` (1.461 of 5.176 m)."""
    return REAR_AXLE_TO_CENTRE_PER_LENGTH * float(length_m)


def principal_angle_rad(angle_rad: float) -> float:
    """[rad] `angle_rad` wrapped to [-pi, pi) (nuPlan's principal_value)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class RearAxleState:
    """nuPlan's ego state as its kinematic bicycle propagates it, world frame.

    x_m, y_m, yaw_rad: the rear axle's position [m] and the heading [rad] (wrapped to [-pi, pi) by each step).
    speed_mps:     [m/s] the rear axle's longitudinal speed (its lateral speed is 0).
    accel_mps2:    [m/s^2] the longitudinal acceleration acting now (the lagged command).
    steering_rad:  [rad] the front-wheel angle, left positive, within +-MAX_STEERING_ANGLE_RAD.
    """

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    accel_mps2: float
    steering_rad: float


def rear_axle_yaw_rate_radps(speed_mps: float, steering_rad: float, wheelbase: float) -> float:
    """[rad/s] the rear-axle bicycle's yaw rate v tan(steering) / wheelbase (nuPlan's angular velocity)."""
    return speed_mps * math.tan(steering_rad) / wheelbase


def rear_axle_step(state: RearAxleState, accel_cmd_mps2: float, steering_rate_cmd_radps: float, wheelbase: float,
                   dt_s: float, accel_time_constant_s: float = ACCEL_TIME_CONSTANT_S,
                   steering_time_constant_s: float = STEERING_TIME_CONSTANT_S,
                   max_steering_rad: float = MAX_STEERING_ANGLE_RAD) -> RearAxleState:
    """One step of nuPlan's `KinematicBicycleModel.propagate_state` for the commands (acceleration [m/s^2], steering
    rate [rad/s]) of its tracker.

    First the lags (`_update_commands`): a' = a + dt / (dt + tau_a) (a_cmd - a); the steering target
    steering + dt * rate_cmd is approached as steering + dt / (dt + tau_s) (target - steering), which gives the
    steering rate applied. Then forward Euler from the state *before* the step, its steering angle included:
    x += v cos(yaw) dt, y += v sin(yaw) dt, yaw += v tan(steering) / wheelbase dt (wrapped), v += a' dt, steering
    += rate dt clipped to +-max_steering_rad. Nothing else is clipped: the speed may go below 0, as nuPlan's.
    """
    lag_a = dt_s / (dt_s + accel_time_constant_s)
    lag_s = dt_s / (dt_s + steering_time_constant_s)
    accel = state.accel_mps2 + lag_a * (accel_cmd_mps2 - state.accel_mps2)
    steering_target = state.steering_rad + dt_s * steering_rate_cmd_radps
    steering_rate = lag_s * (steering_target - state.steering_rad) / dt_s
    v, yaw = state.speed_mps, state.yaw_rad
    return RearAxleState(
        x_m=state.x_m + v * math.cos(yaw) * dt_s,
        y_m=state.y_m + v * math.sin(yaw) * dt_s,
        yaw_rad=principal_angle_rad(yaw + rear_axle_yaw_rate_radps(v, state.steering_rad, wheelbase) * dt_s),
        speed_mps=v + accel * dt_s,
        accel_mps2=accel,
        steering_rad=float(np.clip(state.steering_rad + steering_rate * dt_s, -max_steering_rad, max_steering_rad)),
    )


def centre_slip_angle_rad(steering_rad: float, wheelbase: float, centre_ahead_m: float) -> float:
    """[rad] the angle between the rear-axle bicycle's heading and the direction its box centre moves in, at
    `centre_ahead_m` [m] ahead of the rear axle: atan(centre_ahead tan(steering) / wheelbase)."""
    return math.atan(centre_ahead_m * math.tan(steering_rad) / wheelbase)


def centre_of_rear_axle(state: RearAxleState, length_m: float) -> tuple[float, float, float, float]:
    """(x [m], y [m], yaw [rad], speed [m/s]) of the box centre of a vehicle of `length_m` in `state`: the rear axle
    moved `rear_axle_to_centre_m` along the heading; the speed is the centre's, |v + yaw rate x offset|."""
    d = rear_axle_to_centre_m(length_m)
    omega = rear_axle_yaw_rate_radps(state.speed_mps, state.steering_rad, wheelbase_m(length_m))
    return (state.x_m + d * math.cos(state.yaw_rad), state.y_m + d * math.sin(state.yaw_rad), state.yaw_rad,
            math.copysign(math.hypot(state.speed_mps, omega * d), state.speed_mps))


def rear_axle_of_centre(x_m: float, y_m: float, yaw_rad: float, speed_mps: float, accel_mps2: float,
                        yaw_rate_radps: float, length_m: float,
                        max_steering_rad: float = MAX_STEERING_ANGLE_RAD) -> RearAxleState:
    """The RearAxleState of a vehicle of `length_m` whose box centre is at (x, y) with heading `yaw_rad`, moving at
    `speed_mps` (the centre's) and turning at `yaw_rate_radps` (the inverse of `centre_of_rear_axle`): the steering
    angle is the one that turns at that rate (0 below 0.5 m/s, where the yaw rate says nothing of it)."""
    d = rear_axle_to_centre_m(length_m)
    speed = math.sqrt(max(speed_mps**2 - (yaw_rate_radps * d) ** 2, 0.0))
    steering = math.atan(yaw_rate_radps * wheelbase_m(length_m) / speed) if speed > 0.5 else 0.0
    return RearAxleState(x_m - d * math.cos(yaw_rad), y_m - d * math.sin(yaw_rad), yaw_rad, speed, accel_mps2,
                         float(np.clip(steering, -max_steering_rad, max_steering_rad)))
