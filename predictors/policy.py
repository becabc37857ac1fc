"""Any predictor as a driving policy: follow its most probable trajectory with pure pursuit and a speed PID.

At each policy step `PredictorPolicy.act(scene)` predicts, takes the most
probable mode (agent frame, 0.5 s .. 6 s at 2 Hz) and turns it into highway-env
actions: ContinuousAction ([acceleration, steering] scaled to [-1, 1]) or, with
`meta_actions`, a DiscreteMetaAction index (lane left / right, faster / slower).
Steering is pure pursuit on the trajectory, speed a PID on the trajectory's
speed one step ahead. The geometry is plain functions; the classes only hold
gains and the PID's state.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from predictors.base import Predictor
from simeval.geometry import polyline_lengths
from simeval.scene import HISTORY_HZ, Scene

# highway-env ContinuousAction ranges: [-1, 1] maps linearly onto these
ACCELERATION_RANGE_MPS2 = 5.0  # [m/s^2] +-
STEERING_RANGE_RAD = np.pi / 4  # [rad] +-
META_ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")


def lookahead_point(trajectory: np.ndarray, distance_m: float) -> np.ndarray | None:
    """(2,) point at arc length `distance_m` along origin -> trajectory (agent frame); the end if shorter.

    None when the trajectory barely moves (< 0.5 m): there is nothing to steer towards.
    """
    path = np.concatenate([np.zeros((1, 2)), np.asarray(trajectory, dtype=np.float64)])
    s = polyline_lengths(path)
    if s[-1] < 0.5:
        return None
    d = min(distance_m, s[-1])
    return np.array([np.interp(d, s, path[:, 0]), np.interp(d, s, path[:, 1])])


def pure_pursuit_steering(trajectory: np.ndarray, speed_mps: float, wheelbase_m: float = 5.0,
                          lookahead_s: float = 1.0, min_lookahead_m: float = 5.0,
                          max_steering_rad: float = STEERING_RANGE_RAD) -> float:
    """[rad] front-wheel angle, counter-clockwise (left) positive, that arcs onto the lookahead point.

    trajectory: (T, 2) [m] agent frame (heading +y, left -x). Curvature of the arc through the
    lookahead point (x, y) at distance d: k = 2 * (-x) / d^2. The angle is that of highway-env's
    kinematic bicycle (yaw rate = v sin(beta) / (L / 2), tan(delta) = 2 tan(beta)) for that curvature.
    """
    target = lookahead_point(trajectory, max(min_lookahead_m, lookahead_s * abs(speed_mps)))
    if target is None:
        return 0.0
    d2 = float(target @ target)
    curvature = 2.0 * (-target[0]) / d2  # [1/m], left positive
    sin_beta = np.clip(curvature * wheelbase_m / 2.0, -0.99, 0.99)
    delta = np.arctan(2.0 * np.tan(np.arcsin(sin_beta)))
    return float(np.clip(delta, -max_steering_rad, max_steering_rad))


def trajectory_speed_mps(trajectory: np.ndarray, hz: float = HISTORY_HZ) -> float:
    """[m/s] the trajectory's speed between its first and second points (0.5 s .. 1 s)."""
    traj = np.asarray(trajectory, dtype=np.float64)
    if len(traj) < 2:
        return float(np.linalg.norm(traj[0]) * hz) if len(traj) else 0.0
    return float(np.linalg.norm(traj[1] - traj[0]) * hz)


@dataclass
class PID:
    """Discrete PID on an error signal; output clipped to +-limit.

    kp [1/s], ki [1/s^2], kd [-]: gains for a speed error [m/s] -> acceleration [m/s^2].
    dt_s: [s] controller period (the policy step).
    """

    kp: float = 1.2
    ki: float = 0.05
    kd: float = 0.0
    dt_s: float = 0.5
    limit: float = ACCELERATION_RANGE_MPS2
    _integral: float = field(default=0.0, repr=False)
    _previous: float | None = field(default=None, repr=False)

    def reset(self) -> None:
        self._integral, self._previous = 0.0, None

    def step(self, error: float) -> float:
        self._integral = float(np.clip(self._integral + error * self.dt_s, -self.limit, self.limit))
        derivative = 0.0 if self._previous is None else (error - self._previous) / self.dt_s
        self._previous = error
        return float(np.clip(self.kp * error + self.ki * self._integral + self.kd * derivative, -self.limit, self.limit))


@dataclass
class TrackingController:
    """Pure pursuit for steering, a PID for speed.

    wheelbase_m: [m] highway-env's vehicle length (its bicycle model pivots on half of it).
    lookahead_s: [s] lookahead distance = speed * lookahead_s, at least min_lookahead_m [m].
    """

    wheelbase_m: float = 5.0
    lookahead_s: float = 1.0
    min_lookahead_m: float = 5.0
    speed_pid: PID = field(default_factory=PID)

    def reset(self) -> None:
        self.speed_pid.reset()

    def control(self, trajectory: np.ndarray, speed_mps: float) -> tuple[float, float]:
        """(acceleration [m/s^2], steering [rad], left positive) to follow `trajectory` (12, 2) agent frame."""
        steering = pure_pursuit_steering(trajectory, speed_mps, self.wheelbase_m, self.lookahead_s, self.min_lookahead_m)
        accel = self.speed_pid.step(trajectory_speed_mps(trajectory) - speed_mps)
        return accel, steering


def meta_action(trajectory: np.ndarray, speed_mps: float, lane_change_m: float = 2.0, speed_band_mps: float = 1.0) -> str:
    """DiscreteMetaAction name for a trajectory: a lateral offset beyond `lane_change_m` at 3 s is a lane
    change (left = negative x), else FASTER / SLOWER / IDLE by the trajectory's speed."""
    traj = np.asarray(trajectory, dtype=np.float64)
    x3 = traj[min(5, len(traj) - 1), 0]
    if x3 < -lane_change_m:
        return "LANE_LEFT"
    if x3 > lane_change_m:
        return "LANE_RIGHT"
    dv = trajectory_speed_mps(traj) - speed_mps
    return "FASTER" if dv > speed_band_mps else "SLOWER" if dv < -speed_band_mps else "IDLE"


class PredictorPolicy:
    """Drives by following a predictor's most probable trajectory.

    predictor:    any Predictor; called with one Scene per policy step.
    controller:   the tracking controller (default: pure pursuit + PID).
    meta_actions: DiscreteMetaAction name -> index of the environment (its `action_type.actions_indexes`);
                  given, `act` returns that index instead of a continuous action.
    """

    def __init__(self, predictor: Predictor, controller: TrackingController | None = None,
                 meta_actions: dict[str, int] | None = None) -> None:
        self.predictor = predictor
        self.controller = controller or TrackingController()
        self.meta_actions = meta_actions
        self.last_trajectory: np.ndarray | None = None

    @property
    def name(self) -> str:
        return self.predictor.name

    def reset(self) -> None:
        self.controller.reset()
        self.last_trajectory = None

    def trajectory(self, scene: Scene) -> np.ndarray:
        """(12, 2) [m] agent frame: the predictor's most probable trajectory for `scene`."""
        pred = self.predictor.predict([scene])[0]
        return pred.trajectories[int(np.argmax(pred.probabilities))]

    def act(self, scene: Scene):
        """The action for highway-env: float32 (2,) [acceleration, steering] in [-1, 1], or a meta index."""
        traj = self.trajectory(scene)
        self.last_trajectory = traj
        speed = scene.target.speed_mps
        if self.meta_actions is not None:
            name = meta_action(traj, speed)
            return int(self.meta_actions.get(name, self.meta_actions.get("IDLE", 0)))
        accel, steering_left = self.controller.control(traj, speed)
        # highway-env steers clockwise-positive on its y-down screen: a left turn is negative steering
        return np.array([accel / ACCELERATION_RANGE_MPS2, -steering_left / STEERING_RANGE_RAD], dtype=np.float32)
