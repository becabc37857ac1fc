"""The one vehicle model: highway-env's kinematic bicycle, its inverse, and the action convention.

highway-env moves every vehicle with a kinematic bicycle that pivots on half the vehicle's length
(`Vehicle.step`): slip angle beta = atan(tan(steering) / 2), yaw rate = speed * sin(beta) / (length / 2).
simeval uses the same model for the nuScenes-replay ego, for the yaw rate of highway-env vehicles and, inverted,
in the tracking controller, so one policy drives both simulators. Angles here are right-handed
(counter-clockwise, i.e. left, positive); highway-env's ContinuousAction steers clockwise-positive on its
y-down screen, which `action_to_controls` / `controls_to_action` translate.
"""
from __future__ import annotations

import math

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

