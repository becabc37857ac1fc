"""Any predictor as a driving policy: follow its most probable trajectory with pure pursuit and a speed PI controller.

At each policy step `PredictorPolicy.act(scene)` predicts, takes the most
probable mode (agent frame, 0.5 s .. 6 s at 2 Hz) and turns it into highway-env
actions: ContinuousAction ([acceleration, steering] scaled to [-1, 1]) or, with
`meta_actions`, a DiscreteMetaAction index (lane left / right, faster / slower).
Steering is pure pursuit on the trajectory, speed a PI controller on the trajectory's
speed one step ahead. The geometry is plain functions; the classes only hold
gains and the PI state.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from simeval.dynamics import ACCELERATION_RANGE_MPS2, STEERING_RANGE_RAD, controls_to_action, steering_for_curvature
from simeval.geometry import polyline_lengths
from simeval.predictor import Predictor
from simeval.scene import HISTORY_HZ, Scene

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


def pure_pursuit_steering(trajectory: np.ndarray, speed_mps: float, length_m: float,
                          lookahead_s: float = 1.0, min_lookahead_m: float = 5.0,
                          max_steering_rad: float = STEERING_RANGE_RAD) -> float:
    """[rad] front-wheel angle, counter-clockwise (left) positive, that arcs onto the lookahead point.

    trajectory: (T, 2) [m] agent frame (heading +y, left -x); length_m: the vehicle's length, on which
    the bicycle of `simeval.dynamics` pivots. Curvature of the arc through the lookahead point (x, y) at
    distance d: k = 2 * (-x) / d^2, turned into a steering angle by `steering_for_curvature`.
    """
    target = lookahead_point(trajectory, max(min_lookahead_m, lookahead_s * abs(speed_mps)))
    if target is None:
        return 0.0
    d2 = float(target @ target)
    curvature = 2.0 * (-target[0]) / d2  # [1/m], left positive
    return steering_for_curvature(curvature, length_m, max_steering_rad)


def trajectory_speed_mps(trajectory: np.ndarray, hz: float = HISTORY_HZ) -> float:
    """[m/s] the trajectory's speed between its first and second points (0.5 s .. 1 s)."""
    traj = np.asarray(trajectory, dtype=np.float64)
    if len(traj) < 2:
        return float(np.linalg.norm(traj[0]) * hz) if len(traj) else 0.0
    return float(np.linalg.norm(traj[1] - traj[0]) * hz)


@dataclass
class SpeedPI:
    """Discrete PI controller on an error signal; output clipped to +-limit.

    kp [1/s], ki [1/s^2]: gains for a speed error [m/s] -> acceleration [m/s^2].
    dt_s: [s] controller period (the policy step).
    """

    kp: float = 1.2
    ki: float = 0.05
    dt_s: float = 0.5
    limit: float = ACCELERATION_RANGE_MPS2
    _integral: float = field(default=0.0, repr=False)

    def reset(self) -> None:
        self._integral = 0.0

    def step(self, error: float) -> float:
        self._integral = float(np.clip(self._integral + error * self.dt_s, -self.limit, self.limit))
        return float(np.clip(self.kp * error + self.ki * self._integral, -self.limit, self.limit))


@dataclass
class TrackingController:
    """Pure pursuit for steering, a PI controller for speed.

    lookahead_s: [s] lookahead distance = speed * lookahead_s, at least min_lookahead_m [m].
    """

    lookahead_s: float = 1.0
    min_lookahead_m: float = 5.0
    speed_pi: SpeedPI = field(default_factory=SpeedPI)

    def reset(self) -> None:
        self.speed_pi.reset()

    def control(self, trajectory: np.ndarray, speed_mps: float, length_m: float) -> tuple[float, float]:
        """(acceleration [m/s^2], steering [rad], left positive) to follow `trajectory` (12, 2) agent frame
        with a vehicle `length_m` long."""
        steering = pure_pursuit_steering(trajectory, speed_mps, length_m, self.lookahead_s, self.min_lookahead_m)
        accel = self.speed_pi.step(trajectory_speed_mps(trajectory) - speed_mps)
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
    controller:   the tracking controller (default: pure pursuit + PI).
    meta_actions: DiscreteMetaAction name -> index of the environment (its `action_type.actions_indexes`);
                  given, `act` returns that index instead of a continuous action.
    """

    def __init__(self, predictor: Predictor, controller: TrackingController | None = None,
                 meta_actions: dict[str, int] | None = None) -> None:
        self.predictor = predictor
        self.controller = controller or TrackingController()
        self.meta_actions = meta_actions

    @property
    def name(self) -> str:
        return self.predictor.name

    def reset(self) -> None:
        self.controller.reset()

    def trajectory(self, scene: Scene) -> np.ndarray:
        """(12, 2) [m] agent frame: the predictor's most probable trajectory for `scene`."""
        return self.predictor.predict([scene])[0].most_probable()

    def act(self, scene: Scene):
        """The action for highway-env: float32 (2,) [acceleration, steering] in [-1, 1], or a meta index."""
        traj = self.trajectory(scene)
        speed = scene.target.speed_mps
        if self.meta_actions is not None:
            name = meta_action(traj, speed)
            return int(self.meta_actions.get(name, self.meta_actions.get("IDLE", 0)))
        accel, steering_left = self.controller.control(traj, speed, scene.target.length_m)
        return controls_to_action(accel, steering_left)
