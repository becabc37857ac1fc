"""Any predictor as a driving policy: a plan from its predicted modes, tracked at every 0.1 s step by an LQR.

`PredictorPolicy.act(state)` is called at every environment step (10 Hz). At each replanning step (every
1 / replan_hz s, default 2 Hz) it predicts from a Scene, selects one trajectory (`select`: the arg-max mode, a
mode kept with hysteresis, the probability-weighted mean of the top modes, or the cheapest of the top modes by a
safety cost along its plan) and turns it into a world-frame `simeval.tracking.Plan` through the current pose. At
every step the plan is tracked by `simeval.tracking.track` (LQR on lateral and heading error, speed tracking),
which gives highway-env ContinuousAction [acceleration, steering] in [-1, 1]. With `meta_actions` the policy
returns a DiscreteMetaAction index instead: the meta action of the selected trajectory at replanning steps, IDLE
between.

Between replans the tracker reads only the ego's pose, speed and length, so `act` then also takes an `EgoState`
instead of a Scene: a harness asks `policy.replans_next` and builds the (costly) Scene only when it is True.

`tracker` picks the tracker (TRACKERS): "simeval" (the default above) or "lqr", nuPlan's LQR tracker
(`simeval.lqr`) on nuPlan's rear-axle bicycle, which reads the vehicle's rear-axle state (`vehicle_state`, e.g.
NuScenesReplay's with vehicle="nuplan") and returns nuPlan's commands [acceleration [m/s^2], steering rate [rad/s]].

`plan_start` moves where each plan starts: by default at the ego (its pose, course and speed), so a plan carries
the ego's drift with it; nuPlan's log-future planner starts its plan at the *logged* state now and lets the tracker
pull the ego back onto it, which is what the `log` baseline in replay does (`NuScenesReplay.logged_ego_state`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import shapely

from simeval.closed_loop import OFFROAD_TOLERANCE_M
from simeval.metric.time_to_collision import TTC_LEAST_MIN_S
from simeval.dynamics import (RearAxleState, action_to_controls, centre_slip_angle_rad, controls_to_action,
                              rear_axle_to_centre_m, steering_for_curvature, wheelbase_m)
from simeval.lqr import LqrReference, LqrSettings, lqr_controls, reference_from_plan
from simeval.geometry import agent_to_world, box_corners, boxes_overlap, drivable_geometry, world_to_agent
from simeval.predictor import Prediction, Predictor, valid_prediction, valid_predictions
from simeval.representations import DEFAULT_CONFIG
from simeval.scene import HISTORY_HZ, Pose, Scene
from simeval.tracking import (CONTROL_DT_S, Plan, TrackerGains, plan_array, plan_from_trajectory, plan_state,
                              prediction_times_s, track, tracking_errors)
from simeval.traces import TRACE_TOP_MODES, Replan

META_ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
# the trackers and the vehicle model each drives (simeval.gym.replay VEHICLE_MODELS): simeval's own on highway-env's
# bicycle, nuPlan's LQR on nuPlan's rear-axle bicycle
TRACKER_VEHICLES = {"simeval": "highway", "lqr": "nuplan"}
TRACKERS = tuple(TRACKER_VEHICLES)
SELECT_STRATEGIES = ("argmax", "hysteresis", "expected", "safe")
# [Hz] the model replans at 2 Hz, its inputs' rate (nuPlan calls its planner at 10 Hz: --replan-hz 10); kept after
# measuring both: the same conclusions but 5x the predictions (docs/results.md "Replanning rate and tracker")
DEFAULT_REPLAN_HZ = 2.0
HYSTERESIS_MARGIN = 0.1  # a new mode must beat the current mode's probability by this much to replace it
MODE_MATCH_M = 4.0  # [m] mean distance beyond which no predicted mode continues the current plan (it is gone)
TOP_K = 5  # modes averaged by `expected` and re-ranked by `safe`
AGENT_FRAME = Pose(0.0, 0.0, math.pi / 2)  # the agent frame as a world pose: plans built with it stay in it

# `safe`: integer costs along a plan, so a mode's probability decides among equally safe modes
SAFE_DT_S = 0.1  # [s] time step of the collision / TTC checks along the plan (at 25 m/s: 2.5 m, half a car)
COST_COLLISION = 4  # the plan's box overlaps another agent projected at constant velocity
COST_OFFROAD = 2  # a corner of the plan's box leaves the drivable area by more than nuPlan's 0.3 m
COST_TTC = 1  # time to collision along the plan below nuPlan's least_min_ttc


def trajectory_speed_mps(trajectory: np.ndarray, hz: float = HISTORY_HZ) -> float:
    """[m/s] the trajectory's speed between its first and second points (0.5 s .. 1 s)."""
    traj = np.asarray(trajectory, dtype=np.float64)
    if len(traj) < 2:
        return float(np.linalg.norm(traj[0]) * hz) if len(traj) else 0.0
    return float(np.linalg.norm(traj[1] - traj[0]) * hz)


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


# ---------------------------------------------------------------- mode selection


def top_k(prediction: Prediction, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the k most probable modes (most probable first, the first of equals first) and their probabilities."""
    order = np.argsort(-prediction.probabilities, kind="stable")[:max(1, k)]
    return order, prediction.probabilities[order]


def expected_trajectory(prediction: Prediction, k: int = TOP_K) -> np.ndarray:
    """(12, 2) the probability-weighted mean of the k most probable modes (weights renormalised over them)."""
    idx, p = top_k(prediction, k)
    w = p / p.sum() if p.sum() > 0 else np.full(len(p), 1.0 / len(p))
    return np.tensordot(w, prediction.trajectories[idx], axes=1)


def hysteresis_mode(prediction: Prediction, current: np.ndarray | None, margin: float = HYSTERESIS_MARGIN) -> int:
    """The mode to follow: the one continuing `current` ((12, 2), the current plan at the new prediction's times,
    in the new agent frame) unless the arg-max mode's probability beats it by more than `margin`.

    The current mode is the predicted mode closest to `current` (mean distance), if within MODE_MATCH_M.
    """
    best = int(np.argmax(prediction.probabilities))
    if current is None:
        return best
    d = np.linalg.norm(prediction.trajectories - current[None], axis=2).mean(axis=1)
    match = int(np.argmin(d))
    if d[match] > MODE_MATCH_M:
        return best
    p = prediction.probabilities
    return best if p[best] > p[match] + margin else match


def plan_cost(scene: Scene, trajectory: np.ndarray, drivable=None, horizon_s: float = 6.0) -> int:
    """Safety cost of following `trajectory` (12, 2) [m] agent frame: COST_COLLISION if the plan's box overlaps
    another agent moved at constant velocity, + COST_OFFROAD if a box corner leaves the drivable area by more than
    0.3 m (checked where the scene's map reaches: the raster extent), + COST_TTC if the time to collision with an
    agent ahead drops below TTC_LEAST_MIN_S along the plan. `drivable`: the scene's drivable geometry (computed if None).
    """
    tgt = scene.target
    plan = plan_from_trajectory(trajectory, AGENT_FRAME, tgt.speed_mps)
    times = np.arange(1, int(round(horizon_s / SAFE_DT_S)) + 1) * SAFE_DT_S
    st = plan_array(plan, times)  # (T, 5) x, y, yaw, speed, curvature in the agent frame
    ego = box_corners(st[:, :2], st[:, 2], tgt.length_m, tgt.width_m)  # (T, 4, 2)
    cost = 0
    if scene.agents:
        a_xy = np.array([a.xy for a in scene.agents], dtype=np.float64)  # (A, 2)
        a_yaw = np.array([a.yaw_rad for a in scene.agents])
        a_v = np.array([a.speed_mps for a in scene.agents])
        a_l = np.array([a.length_m for a in scene.agents])
        a_w = np.array([a.width_m for a in scene.agents])
        heading = np.stack([np.cos(a_yaw), np.sin(a_yaw)], axis=1)
        pos = a_xy[None] + times[:, None, None] * (a_v[:, None] * heading)[None]  # (T, A, 2)
        boxes = box_corners(pos, a_yaw, a_l, a_w)  # (T, A, 4, 2)
        if boxes_overlap(ego[:, None], boxes).any():
            cost += COST_COLLISION
        # time to collision from each pose of the plan: gap / closing speed to an agent ahead within the ego's
        # width (a 1-D estimate, cheap enough for every pose of every top-k mode)
        rel = pos - st[:, None, :2]
        c, s = np.cos(st[:, 2])[:, None], np.sin(st[:, 2])[:, None]
        forward = rel[..., 0] * c + rel[..., 1] * s
        lateral = -rel[..., 0] * s + rel[..., 1] * c
        ahead = (forward > 0) & (np.abs(lateral) <= (tgt.width_m + a_w[None]) / 2)
        gap = forward - tgt.length_m / 2 - a_l[None] / 2
        closing = st[:, 3, None] - a_v[None] * np.cos(a_yaw[None] - st[:, 2, None])
        with np.errstate(divide="ignore", invalid="ignore"):
            ttc = np.where(gap <= 0, 0.0, np.where(closing > 1e-6, gap / closing, np.inf))
        if np.any(ahead & (ttc < TTC_LEAST_MIN_S)):
            cost += COST_TTC
    area = drivable_geometry(scene.map) if drivable is None else drivable
    if area is not None and not area.is_empty:
        cfg = DEFAULT_CONFIG
        keyframes = ego[np.round(prediction_times_s() / SAFE_DT_S).astype(int) - 1]  # (12, 4, 2) at 0.5 s .. 6 s
        inside = ((keyframes[..., 0] >= -cfg.meters_left) & (keyframes[..., 0] <= cfg.meters_right)
                  & (keyframes[..., 1] >= -cfg.meters_behind) & (keyframes[..., 1] <= cfg.meters_ahead)).all(axis=1)
        if inside.any():
            corners = shapely.points(keyframes[inside].reshape(-1, 2))
            if np.any(shapely.distance(corners, area) > OFFROAD_TOLERANCE_M):
                cost += COST_OFFROAD
    return cost


def safe_mode(scene: Scene, prediction: Prediction, k: int = TOP_K) -> int:
    """The cheapest of the k most probable modes by `plan_cost` (ties: the more probable)."""
    idx, _ = top_k(prediction, k)
    drivable = drivable_geometry(scene.map)
    costs = [plan_cost(scene, prediction.trajectories[i], drivable) for i in idx]
    return int(idx[int(np.argmin(costs))])  # argmin takes the first minimum: the most probable of the cheapest


# ---------------------------------------------------------------- the policy


def replan_every(replan_hz: float, dt_s: float) -> int:
    """Steps of `dt_s` between replans at `replan_hz`; ValueError unless that is a whole number >= 1."""
    every = 1.0 / (replan_hz * dt_s) if replan_hz > 0 and dt_s > 0 else 0.0
    if every < 1 - 1e-9 or abs(every - round(every)) > 1e-6:
        raise ValueError(f"replan_hz {replan_hz:g} must divide the {1 / dt_s:g} Hz step rate into whole steps "
                         "(e.g. 10, 5, 2 or 1)")
    return int(round(every))


@dataclass(frozen=True)
class Choice:
    """What a replan's `select` picked from a Prediction.

    trajectory: (12, 2) [m] agent frame, the trajectory to plan from.
    mode:       its mode's index in prediction.trajectories; -1 where it is a mean of modes (`expected`).
    best:       the arg-max mode's index.
    prediction: the Prediction, checked (simeval.predictor.valid_prediction).
    """

    trajectory: np.ndarray
    mode: int
    best: int
    prediction: Prediction

    @property
    def overridden(self) -> bool:
        """Whether a mode other than the arg-max one was taken (a mean of modes is none)."""
        return self.mode >= 0 and self.mode != self.best


@dataclass(frozen=True)
class EgoState:
    """What `PredictorPolicy.act` reads from the ego when it does not replan (a Scene holds it too: `of`).

    pose:           the ego's centre and heading, world frame.
    speed_mps:      [m/s] current speed.
    yaw_rate_radps: [rad/s] current yaw rate, counter-clockwise positive (the initial steering angle).
    length_m:       [m] the ego's length (the bicycle's wheelbase as highway-env models it).
    """

    pose: Pose
    speed_mps: float
    yaw_rate_radps: float
    length_m: float

    def __post_init__(self) -> None:
        if not isinstance(self.pose, Pose):
            raise ValueError(f"EgoState.pose: expected a Pose, got {type(self.pose).__name__}")
        for name in ("speed_mps", "yaw_rate_radps", "length_m"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or (name == "length_m" and v <= 0):
                raise ValueError(f"EgoState.{name}: expected a finite{' positive' if name == 'length_m' else ''} "
                                 f"number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)

    @classmethod
    def of(cls, scene: Scene) -> EgoState:
        """The ego state of a Scene's target."""
        tgt = scene.target
        return cls(scene.pose, tgt.speed_mps, tgt.yaw_rate_radps, tgt.length_m)


class PredictorPolicy:
    """Drives by tracking a plan made from a predictor's modes (see the module docstring).

    predictor:    any Predictor; called with one Scene per replanning step.
    gains:        the tracker's weights and limits (simeval.tracking.TrackerGains).
    meta_actions: DiscreteMetaAction name -> index of the environment (its `action_type.actions_indexes`);
                  given, `act` returns that index instead of a continuous action.
    replan_hz:    [Hz] replanning rate; 1 / (replan_hz * dt_s) must be a whole number of steps.
    dt_s:         [s] the environment's step (one `act` per step).
    select:       one of SELECT_STRATEGIES; margin: hysteresis margin; top_k: modes for expected / safe.
    tracker:      one of TRACKERS; "lqr" needs `vehicle_state`, a callable giving the vehicle's RearAxleState now.
    plan_start:   a callable giving (pose, speed [m/s]) where each plan starts now (its heading is the plan's
                  initial course); None: the ego's own pose and speed. The predicted points stay in the ego's frame.
    After an episode: `replans` replanning steps, `overrides` of them where `safe` did not take the arg-max mode;
    `replan_log`, one simeval.traces.Replan per replanning step, and `errors_to_plan`, (lateral [m], heading [rad])
    error of the ego to the plan at each step's `act` (simeval.tracking.tracking_errors): the trace file's.
    `prediction`, `prediction_pose`: the last replan's Prediction and the pose of its agent frame (None before any).
    """

    def __init__(self, predictor: Predictor, gains: TrackerGains | None = None,
                 meta_actions: dict[str, int] | None = None, replan_hz: float = DEFAULT_REPLAN_HZ, dt_s: float = CONTROL_DT_S,
                 select: str = "argmax", margin: float = HYSTERESIS_MARGIN, top_k: int = TOP_K,
                 tracker: str = "simeval", vehicle_state: Callable[[], RearAxleState] | None = None,
                 plan_start: Callable[[], tuple[Pose, float]] | None = None) -> None:
        if select not in SELECT_STRATEGIES:
            raise ValueError(f"PredictorPolicy: unknown select {select!r}; choose one of {', '.join(SELECT_STRATEGIES)}")
        if tracker not in TRACKERS:
            raise ValueError(f"PredictorPolicy: unknown tracker {tracker!r}; choose one of {', '.join(TRACKERS)}")
        if tracker == "lqr" and (vehicle_state is None or meta_actions is not None):
            raise ValueError("PredictorPolicy: the lqr tracker needs vehicle_state and drives continuous actions only")
        self.tracker, self.vehicle_state, self.plan_start = tracker, vehicle_state, plan_start
        self.lqr_settings = LqrSettings()
        every = replan_every(replan_hz, dt_s)
        self.predictor = predictor
        self.gains = gains or TrackerGains()
        self.meta_actions = meta_actions
        self.replan_hz, self.dt_s, self.replan_every = replan_hz, dt_s, every
        self.select, self.margin, self.top_k = select, margin, top_k
        self.reset()

    @property
    def name(self) -> str:
        return getattr(self.predictor, "name", "") or type(self.predictor).__name__

    def reset(self) -> None:
        self.plan: Plan | None = None
        self.reference: LqrReference | None = None  # the lqr tracker's fit of the plan
        self.steps = 0
        self._plan_step = 0
        self.steering_rad: float | None = None
        self._meta_index: int | None = None
        self.replans = 0
        self.overrides = 0
        self.prediction: Prediction | None = None
        self.prediction_pose: Pose | None = None
        self.replan_log: list[Replan] = []
        self.errors_to_plan: list[tuple[float, float]] = []

    @property
    def override_share(self) -> float | None:
        """Share of the replanning steps where the selection did not take the arg-max mode (None before any)."""
        return self.overrides / self.replans if self.replans else None

    def plan_ahead_xy(self) -> np.ndarray | None:
        """(P, 2) [m] world: the plan being tracked, every step from now (the next `act`'s time) to its end, the
        way `act` reads it (None: no plan yet)."""
        if self.plan is None:
            return None
        now_s = (self.steps - self._plan_step) * self.dt_s
        times = np.arange(now_s, max(now_s, self.plan.duration_s) + 1e-9, self.dt_s)
        return plan_array(self.plan, times)[:, :2]

    def top_modes_xy(self, k: int) -> tuple[np.ndarray, np.ndarray] | None:
        """((k', T, 2) [m] world, (k',)): the last replan's k most probable modes (k' <= k: the ones it has) and
        their probabilities, most probable first (None: no replan yet)."""
        if self.prediction is None:
            return None
        order, probabilities = top_k(self.prediction, k)
        return self._modes_world(order), probabilities

    def _modes_world(self, order: np.ndarray) -> np.ndarray:
        """(k, 12, 2) [m] world: the last replan's modes `order`."""
        return agent_to_world(self.prediction.trajectories[order], self.prediction_pose)

    def trajectory(self, scene: Scene) -> np.ndarray:
        """(12, 2) [m] agent frame: the trajectory `select` picks from the predictor's modes for `scene`."""
        return self._choose(scene).trajectory

    def _choose(self, scene: Scene, prediction: Prediction | None = None) -> Choice:
        """What `select` picks from the modes of `prediction`, the predictor's for `scene` (None: asked for here)."""
        if prediction is None:
            prediction = valid_predictions(self.name, [scene], self.predictor.predict([scene]))[0]
        else:
            prediction = valid_prediction(self.name, scene, prediction)
        best = int(np.argmax(prediction.probabilities))
        if self.select == "expected":
            return Choice(expected_trajectory(prediction, self.top_k), -1, best, prediction)
        if self.select == "hysteresis":
            chosen = hysteresis_mode(prediction, self._continuation(scene), self.margin)
        elif self.select == "safe":
            chosen = safe_mode(scene, prediction, self.top_k)
        else:
            chosen = best
        return Choice(prediction.trajectories[chosen], int(chosen), best, prediction)

    def _continuation(self, scene: Scene) -> np.ndarray | None:
        """(12, 2) the current plan at the next prediction's times, in the agent frame of `scene` (None: no plan)."""
        if self.plan is None:
            return None
        t = (self.steps - self._plan_step) * self.dt_s + prediction_times_s()
        return world_to_agent(plan_array(self.plan, t)[:, :2], scene.pose)

    @staticmethod
    def _initial_steering(ego: EgoState) -> float:
        """[rad] the front-wheel angle the vehicle has at the start, from its yaw rate (0 when nearly stopped)."""
        return steering_for_curvature(ego.yaw_rate_radps / ego.speed_mps, ego.length_m) if ego.speed_mps > 0.5 else 0.0

    @property
    def replans_next(self) -> bool:
        """Whether the next `act` replans, and so needs a full Scene (after `reset`: True)."""
        return self.plan is None or (self.steps - self._plan_step) >= self.replan_every

    def act(self, state: Scene | EgoState, prediction: Prediction | None = None):
        """The action for this step: float32 (2,) [acceleration, steering] in [-1, 1], or a meta index.

        state: the ego's Scene; where `replans_next` is False, its EgoState is enough (ValueError otherwise).
        prediction: at a replanning step, the predictor's Prediction for `state`, made beforehand in one batch
        with other episodes' Scenes (simeval.app.batched); None: the policy asks its predictor for this Scene.
        """
        replan = self.replans_next
        if replan and not isinstance(state, Scene):
            raise ValueError(f"PredictorPolicy.act: this step replans and needs a Scene, got {type(state).__name__}")
        ego = EgoState.of(state) if isinstance(state, Scene) else state
        if replan:
            choice = self._choose(state, prediction)
            traj, self.prediction = choice.trajectory, choice.prediction
            self.prediction_pose = ego.pose
            self.replans += 1
            self.overrides += choice.overridden
            if self.plan_start is not None:
                start, start_speed = self.plan_start()
                course = start.yaw_rad
            elif self.tracker == "lqr":
                start, start_speed = ego.pose, ego.speed_mps
                steering_now = self.vehicle_state().steering_rad
                course = ego.pose.yaw_rad + centre_slip_angle_rad(steering_now, wheelbase_m(ego.length_m),
                                                                  rear_axle_to_centre_m(ego.length_m))
            else:  # from the ego's body heading, moving as the car will on the plan's initial curvature
                start, start_speed, course = ego.pose, ego.speed_mps, None
            self.plan = plan_from_trajectory(traj, ego.pose, start_speed, course_rad=course, start=start,
                                             length_m=ego.length_m)
            if self.tracker == "lqr":
                self.reference = reference_from_plan(self.plan, ego.length_m, start.yaw_rad, self.lqr_settings)
            self._plan_step = self.steps
            top, _ = top_k(self.prediction, TRACE_TOP_MODES)
            knots = np.full((len(traj) + 1, 2), np.nan)  # (13, 2): the knots the plan's join skips stay NaN
            knots[np.round(self.plan.t_s * HISTORY_HZ).astype(int)] = self.plan.xy
            self.replan_log.append(Replan(self.steps, knots, choice.mode, choice.best,
                                          choice.prediction.probabilities, top, self._modes_world(top)))
            if self.meta_actions is not None:
                name = meta_action(traj, ego.speed_mps)
                self._meta_index = int(self.meta_actions.get(name, self.meta_actions.get("IDLE", 0)))
        t = (self.steps - self._plan_step) * self.dt_s
        ref = plan_state(self.plan, t)  # the plan now: for the trace's errors and the tracker alike
        self.errors_to_plan.append(tracking_errors(ref, ego.pose.x_m, ego.pose.y_m, ego.pose.yaw_rad, ego.length_m,
                                                   step_m=max(0.0, ego.speed_mps) * self.dt_s))
        self.steps += 1
        if self.meta_actions is not None:
            return self._meta_index if replan else int(self.meta_actions.get("IDLE", 0))
        if self.tracker == "lqr":
            accel, steering_rate = lqr_controls(self.reference, t, self.vehicle_state(), wheelbase_m(ego.length_m),
                                                self.lqr_settings)
            return np.array([accel, steering_rate])
        if self.steering_rad is None:
            self.steering_rad = self._initial_steering(ego)
        pose = ego.pose
        accel, steering = track(self.plan, t, pose.x_m, pose.y_m, pose.yaw_rad, ego.speed_mps, self.steering_rad,
                                ego.length_m, self.dt_s, self.gains, ref=ref)
        action = controls_to_action(accel, steering)
        self.steering_rad = action_to_controls(action)[1]  # what the simulator applies (float32)
        return action
