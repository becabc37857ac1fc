"""Rule-based lane baselines: follow the current lane's centreline at the current speed (`lane-cv`) or with IDM
speed control behind the vehicle ahead (`lane-idm`), from a Scene alone.

They separate the tracker from the predictor in closed loop: driven through the same plan + tracker as the
learned models, their scores say what the harness gives a predictor that is right about the road. `lane-idm`
is the rule-based anchor of the field (nuPlan's 2023 winner PDM-Closed is lane-centreline following with IDM
plus scoring); its IDM is `simeval.idm` (nuPlan's IDM agents' constants), except the desired
speed, which is the agent's current speed (no speed limits in a Scene; nuPlan uses the lane's limit or
10 m/s). A path is the current lane from the point closest to the agent, continued by its first outgoing lane,
then straight on; the prediction leaves the agent's lateral offset and fades onto the centreline within
`SETTLE_S`. Without a current lane both fall back to constant velocity and heading.
"""
from __future__ import annotations

from abc import abstractmethod
from typing import Sequence

import numpy as np

from predictors.physics import constant_velocity_heading
from simeval.geometry import polyline_lengths, resample_polyline
from simeval.idm import IDM_DT_S, idm_acceleration_mps2
from simeval.predictor import Prediction, Predictor
from simeval.scene import FUTURE_S, FUTURE_STEPS, HISTORY_HZ, Scene

PATH_STEP_M = 0.25  # [m] resolution of the lane path
SETTLE_S = 2.0  # [s] the lateral offset to the centreline fades out within this time (a future a car can drive)
MIN_SPEED_MPS = 1.0  # [m/s] a standing agent's lane baselines still move off (else the plan is a point)
LANE_HALF_WIDTH_M = 1.75  # [m] an agent within this of the path is in the lane (half nuScenes' typical 3.5 m)
STRAIGHT_ON_M = 400.0  # [m] the path goes on straight this far past the lane's end


def lane_path(scene: Scene) -> np.ndarray | None:
    """(N, 2) [m] agent frame: the current lane ahead (then its first outgoing lane, then straight on), every
    PATH_STEP_M, starting at the lane point closest to the agent; None without a current lane."""
    if scene.current_lane is None:
        return None
    lane = scene.current_lane.points
    if scene.outgoing_lanes:
        lane = np.concatenate([lane, scene.outgoing_lanes[0].points])
    pts = resample_polyline(lane, PATH_STEP_M)
    if len(pts) < 2:
        return None
    d = (pts[-1] - pts[-2]) / max(np.linalg.norm(pts[-1] - pts[-2]), 1e-9)
    extra = pts[-1] + np.outer(np.arange(1, int(STRAIGHT_ON_M / PATH_STEP_M)) * PATH_STEP_M, d)
    pts = np.concatenate([pts, extra])
    i = int(np.clip(np.argmin((pts**2).sum(1)), 0, len(pts) - 2))
    return pts[i:]


def along_path(path: np.ndarray, stations_m: np.ndarray, settle_s: float = SETTLE_S) -> np.ndarray:
    """(12, 2) [m] the points at arc lengths `stations_m` along `path`, shifted by the agent's lateral offset to
    the path, which fades out smoothly within `settle_s`."""
    tangent = (path[1] - path[0]) / max(np.linalg.norm(path[1] - path[0]), 1e-9)
    left = np.array([-tangent[1], tangent[0]])
    offset = float((-path[0]) @ left)  # [m] the agent's distance left of the centreline
    arc = polyline_lengths(path)
    centre = np.stack([np.interp(stations_m, arc, path[:, 0]), np.interp(stations_m, arc, path[:, 1])], axis=1)
    ahead = np.stack([np.interp(stations_m + 0.5, arc, path[:, 0]), np.interp(stations_m + 0.5, arc, path[:, 1])], axis=1)
    normal = (ahead - centre) @ np.array([[0.0, 1.0], [-1.0, 0.0]])  # the tangent turned left
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    u = np.clip(np.arange(1, FUTURE_STEPS + 1) / HISTORY_HZ / settle_s, 0.0, 1.0)
    fade = 1.0 - (3 * u**2 - 2 * u**3)
    return centre + normal * (offset * fade)[:, None]


def leader(scene: Scene, path: np.ndarray) -> tuple[float, float] | None:
    """(gap [m] bumper to bumper, speed along the path [m/s]) of the nearest agent ahead on the path, or None."""
    arc = polyline_lengths(path)
    best: tuple[float, float] | None = None
    for a in scene.agents:
        d = np.linalg.norm(path - a.xy, axis=1)
        j = int(np.argmin(d))
        if d[j] > LANE_HALF_WIDTH_M or arc[j] <= 0.0:
            continue
        gap = float(arc[j]) - (scene.target.length_m + a.length_m) / 2.0
        k = min(j + 1, len(path) - 1)
        tangent = (path[k] - path[k - 1]) / max(np.linalg.norm(path[k] - path[k - 1]), 1e-9)
        speed = float(a.speed_mps * np.array([np.cos(a.yaw_rad), np.sin(a.yaw_rad)]) @ tangent)
        if best is None or gap < best[0]:
            best = (gap, max(speed, 0.0))
    return best


def idm_stations(speed_mps: float, desired_mps: float, lead: tuple[float, float] | None) -> np.ndarray:
    """(12,) [m] distance travelled at 0.5 .. 6 s under IDM behind a leader moving at constant speed."""
    v, s, t = speed_mps, 0.0, 0.0
    gap, v_lead = (np.inf, 0.0) if lead is None else lead
    out = []
    targets = np.arange(1, FUTURE_STEPS + 1) / HISTORY_HZ
    for target in targets:
        while t < target - 1e-9:
            accel = idm_acceleration_mps2(v, desired_mps, gap, v_lead)
            v_next = max(0.0, v + accel * IDM_DT_S)
            ds = 0.5 * (v + v_next) * IDM_DT_S
            s += ds
            gap = gap - ds + v_lead * IDM_DT_S
            v, t = v_next, t + IDM_DT_S
        out.append(s)
    return np.array(out)


class _LaneBaseline(Predictor):
    """A single mode along `lane_path` at the arc lengths `stations` gives."""

    def predict(self, scenes: Sequence[Scene]) -> list[Prediction]:
        out = []
        for scene in scenes:
            path = lane_path(scene)
            if path is None:
                traj = constant_velocity_heading(scene.target.speed_mps, FUTURE_S)[:FUTURE_STEPS]
            else:
                traj = along_path(path, self.stations(scene, path))
            out.append(Prediction(traj[None], np.ones(1)))
        return out

    @abstractmethod
    def stations(self, scene: Scene, path: np.ndarray) -> np.ndarray:
        """(12,) [m] arc lengths along the path at 0.5 .. 6 s."""


class LaneConstantVelocity(_LaneBaseline):
    """`lane-cv`: the current lane's centreline at the current speed."""

    name = "lane-cv"

    def stations(self, scene: Scene, path: np.ndarray) -> np.ndarray:
        return max(scene.target.speed_mps, MIN_SPEED_MPS) * np.arange(1, FUTURE_STEPS + 1) / HISTORY_HZ


class LaneIDM(_LaneBaseline):
    """`lane-idm`: the current lane's centreline with IDM speed control behind the agent ahead on it."""

    name = "lane-idm"

    def stations(self, scene: Scene, path: np.ndarray) -> np.ndarray:
        speed = scene.target.speed_mps
        return idm_stations(speed, max(speed, MIN_SPEED_MPS), leader(scene, path))
