"""Closed-loop highway-env episodes: drive a policy through one episode and score it (the `highway` episode kind).

One episode is described by an `EpisodeSpec` (a `simeval.app.episode.Episode`); `EpisodeSpec.run()` gives a
JSON-ready row of `simeval.closed_loop.EpisodeMetrics` fields (or an `error`); `EpisodeSpec.start` sets the
episode up for `simeval.app.batched`, which steps several together (`HighwayDrive` is one episode's step).
highway-env's own IDM drives as `IdmPolicy`, the predictors as `simeval.app.policy.PredictorPolicy`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from scenarios.highway import (VIDEO_VIEWS, SceneTracker, ego_to_idm, make_env, sim_time_s, vehicle_pose,
                               yaw_rate_radps)
from simeval.app.batched import SpecBase, run_batched
from simeval.app.episode import PolicyDrive, birdseye_marks, finished_row, register
from simeval.app.policy import DEFAULT_REPLAN_HZ, EgoState, PredictorPolicy
from simeval.app.request import PredictorRequest
from simeval.app.zoo import load_predictor
from simeval.birdseye import draw_birdseye, overlapping_ego
from simeval.closed_loop import EpisodeMetrics
from simeval.policy import Policy
from simeval.predictor import Prediction
from simeval.scene import Scene

HIGHWAY_IDM = "idm"  # the policy name of highway-env's own driver


@dataclass(frozen=True)
class EpisodeSpec(SpecBase):
    """One highway-env episode to run.

    request: what drives: the predictor's `simeval.app.request.ModelRequest` (a name is taken as one; "idm":
    highway-env's IDM); env: highway-env id; seed: reset seed; action: "continuous" or "meta"; video_dir: where to
    write its mp4 (named by `simeval.app.episode.episode_stem`; None: no video); max_steps: at most this many 0.1 s
    steps (None: until the environment ends the episode); select: how the predictor's mode is chosen
    (simeval.app.policy.SELECT_STRATEGIES; ignored by idm); replan_hz: [Hz] the predictor's replanning rate;
    margin: the hysteresis margin; top_k: the modes `expected` averages and `safe` re-ranks.; metrics: import paths
    `pkg.mod:factory` of metrics beyond the registry's (--metric, resolved in the worker; simeval.metric);
    video_view: what the video shows (scenarios.highway.VIDEO_VIEWS: highway-env's drawing or simeval.birdseye's).
    """

    request: PredictorRequest
    env: str = "highway-fast-v0"
    seed: int = 0
    action: str = "continuous"
    video_dir: str | None = None
    max_steps: int | None = None
    select: str = "argmax"
    replan_hz: float = DEFAULT_REPLAN_HZ
    margin: float = 0.1
    top_k: int = 5
    metrics: tuple[str, ...] = ()
    video_view: str = VIDEO_VIEWS[0]

    @property
    def row_select(self) -> str | None:
        """The `select` an episode row records: None for idm, which drives without the predictor."""
        return None if self.policy == HIGHWAY_IDM else self.select

    @property
    def header(self) -> dict[str, Any]:
        """The fields of the episode's row that tell it apart from every other row."""
        return {"policy": self.policy, "env": self.env, "action": self.action, "seed": self.seed,
                "select": self.row_select}

    def start(self, row: dict[str, Any]) -> HighwayEpisode:
        """The episode set up and reset, ready to step (simeval.app.batched); `row` gains nothing here."""
        return HighwayEpisode(self)


register("highway", EpisodeSpec)


class IdmPolicy:
    """highway-env's own IDM / MOBIL driver as a Policy: `reset` hands the ego to it (scenarios.highway.ego_to_idm),
    then every `act` sends the neutral action, which the IDM vehicle ignores. It never replans nor predicts."""

    name = HIGHWAY_IDM
    predictor = None
    replans_next = False

    def __init__(self, env) -> None:
        self.env = env
        self.neutral = np.zeros(env.action_space.shape, dtype=np.float32) if env.action_space.shape else 1

    def reset(self) -> None:
        ego_to_idm(self.env)

    def act(self, state: Any, prediction: Prediction | None = None):
        return self.neutral


def make_policy(spec: EpisodeSpec, env) -> Policy:
    """The policy of a spec: highway-env's IDM for idm, else a PredictorPolicy stepping at the environment's
    policy frequency."""
    if spec.policy == HIGHWAY_IDM:
        return IdmPolicy(env)
    u = env.unwrapped
    meta = dict(u.action_type.actions_indexes) if spec.action == "meta" else None
    return PredictorPolicy(load_predictor(spec.request), meta_actions=meta, select=spec.select,
                           replan_hz=spec.replan_hz, dt_s=1.0 / u.config["policy_frequency"], margin=spec.margin,
                           top_k=spec.top_k)


def run_highway_episode(spec: EpisodeSpec) -> dict[str, Any]:
    """Run one highway-env episode; returns a JSON-ready row (spec fields + EpisodeMetrics, or `error`).

    Rows of the `safe` strategy also hold `override_share`: the share of replanning steps where it did not take
    the arg-max mode. Deterministic for a spec: the same spec gives the same row, alone or stepped in a batch
    with others (`simeval.app.batched.run_batched`, which this is with one spec).
    """
    return run_batched([spec])[0]


class HighwayEpisode:
    """An EpisodeSpec's episode under way: its environment (reset), policy and `HighwayDrive` (`drive`).

    A runner steps `drive` until it is done, then `finish()` gives the row's results (EpisodeMetrics fields,
    `override_share` for safe; the video written) and `close()` frees the environment.
    """

    def __init__(self, spec: EpisodeSpec) -> None:
        self.spec = spec
        self.env = make_env(spec.env, action=spec.action, render_mode="rgb_array" if spec.video_dir else None)
        try:
            self.env.reset(seed=spec.seed)
            self.policy = make_policy(spec, self.env)
            self.drive = HighwayDrive(self.env, self.policy, max_steps=spec.max_steps,
                                      frames=[] if spec.video_dir else None,
                                      expert_xy_m=highway_expert_path(spec.env, spec.seed, spec.max_steps),
                                      metrics=spec.metrics, video_view=spec.video_view)
        except BaseException:
            self.env.close()
            raise

    def finish(self) -> dict[str, Any]:
        return finished_row(self, fps=self.env.unwrapped.config["policy_frequency"])

    def close(self) -> None:
        self.env.close()


_EXPERT_PATHS: dict[tuple[str, int, int | None], np.ndarray] = {}


def highway_expert_path(env_name: str, seed: int, max_steps: int | None = None) -> np.ndarray:
    """(T + 1, 2) [m] world frame: where the ego drives when highway-env's IDM / MOBIL drives it from the same seed,
    at every 0.1 s step: the expert of nuPlan's progress metrics in highway-env (the log is it in replay).
    Computed once per process and (env, seed, max_steps)."""
    key = (env_name, seed, max_steps)
    if key not in _EXPERT_PATHS:
        env = make_env(env_name)
        try:
            env.reset(seed=seed)
            idm = IdmPolicy(env)
            idm.reset()
            u = env.unwrapped
            pose = vehicle_pose(u.vehicle)
            path = [(pose.x_m, pose.y_m)]
            for _ in range(max_steps or 10**6):
                _, _, terminated, truncated, _ = env.step(idm.act(None))
                pose = vehicle_pose(u.vehicle)
                path.append((pose.x_m, pose.y_m))
                if terminated or truncated:
                    break
        finally:
            env.close()
        _EXPERT_PATHS[key] = np.array(path)
    return _EXPERT_PATHS[key]


def drive_highway(env, policy: Policy, max_steps: int | None = None, frames: list | None = None,
                  expert_xy_m: np.ndarray | None = None) -> EpisodeMetrics:
    """Drive a reset highway-env environment until it terminates or truncates; returns the episode's metrics.

    policy: a `simeval.policy.Policy` (a PredictorPolicy, `IdmPolicy(env)`); it gets the full Scene only at the
    steps where it `replans_next` and an `simeval.app.policy.EgoState` between; the metrics get the light frame
    of every step (`SceneTracker.observe_frame()`: built when first read, the episode's in one pass).
    frames: a list to append the env's rgb_array frames to (the env must render rgb_array), or None.
    expert_xy_m: (M, 2) [m] world path of the expert for nuPlan's progress metrics (`highway_expert_path`), or
    None to leave them out.
    """
    drive = HighwayDrive(env, policy, max_steps=max_steps, frames=frames, expert_xy_m=expert_xy_m)
    while not drive.done:
        drive.step()
    return drive.result()


class HighwayDrive(PolicyDrive):
    """One highway-env episode stepped from outside: `drive_highway` steps one alone, simeval.app.batched
    several together (arguments as `drive_highway`'s; the policy is reset here).

    At each `step` the policy acts once (0.1 s at highway-env's 10 Hz); where `replans_next` it needs the ego's
    `scene()`, and a runner may hand `step` the predictor's Prediction for that Scene, made in a batch.
    `done` after the environment terminated or truncated, or `max_steps`; then `result()` gives the metrics.
    video_view: what a kept frame is (VIDEO_VIEWS): highway-env's drawing (`env.render()`) or `birdseye()`.
    """

    def __init__(self, env, policy: Policy, max_steps: int | None = None, frames: list | None = None,
                 expert_xy_m: np.ndarray | None = None, metrics: Sequence[str] = (),
                 video_view: str = VIDEO_VIEWS[0]) -> None:
        if video_view not in VIDEO_VIEWS:
            raise ValueError(f"HighwayDrive: video_view must be one of {', '.join(VIDEO_VIEWS)}, not {video_view!r}")
        self.env, self.expert_xy_m = env, expert_xy_m
        self.max_steps = max_steps or 10**6
        u = env.unwrapped
        self._scene: Scene | None = None
        super().__init__(policy, 1.0 / u.config["policy_frequency"], self._first_frame, frames,
                         env.render if video_view == "highway-env" else self.birdseye, metrics)
        self.speed_limits = [lane_speed_limit_mps(u.vehicle)]  # per frame, for nuPlan's speed_limit_compliance
        self.steps = 0

    def _first_frame(self):
        self.tracker = SceneTracker(env=self.env)  # after the policy's reset: IdmPolicy replaces the ego vehicle
        frame = self.tracker.observe_frame()  # built when the metrics first read it, with the episode's others
        self.metrics.add_map(self.tracker.world_map())  # the road the frames are measured against, for the trace
        return frame

    def scene(self) -> Scene:
        """The ego's Scene now (the costly part of a step, built once per step and only when asked)."""
        if self._scene is None:
            self._scene = self.tracker.scene()
        return self._scene

    def ego_state(self) -> EgoState:
        ego = self.env.unwrapped.vehicle
        return EgoState(vehicle_pose(ego), float(ego.speed), yaw_rate_radps(ego), float(ego.LENGTH))

    def step(self, prediction: Prediction | None = None) -> None:
        """One step; prediction: the predictor's for `scene()` where the policy replans (None: it predicts)."""
        u = self.env.unwrapped
        _, _, terminated, truncated, _ = self.env.step(self.action(prediction))
        self._scene = None
        self.steps += 1
        self.metrics.update(self.tracker.observe_frame(), collided=bool(u.vehicle.crashed))
        self.speed_limits.append(lane_speed_limit_mps(u.vehicle))
        self.keep_frame()
        self.done = bool(terminated or truncated) or self.steps >= self.max_steps

    def birdseye(self) -> np.ndarray:
        """The bird's-eye view of the current step (simeval.birdseye; the Scene it needs is the one a replan reuses):
        the ego's trail since the reset, the plan and modes, the road users whose box overlaps the ego's."""
        scene = self.scene()
        trail = np.array([f.ego_xy_m for f in self.metrics.frames])
        return draw_birdseye(scene, birdseye_marks(self.policy, self.metrics, sim_time_s(self.env), trail,
                                                   overlapping_ego(scene)))

    def result(self) -> EpisodeMetrics:
        return self.metrics.result(expert_xy_m=self.expert_xy_m, speed_limit_mps=np.array(self.speed_limits))


def lane_speed_limit_mps(vehicle) -> float:
    """[m/s] the speed limit of a highway-env vehicle's lane (NaN: none)."""
    limit = getattr(getattr(vehicle, "lane", None), "speed_limit", None)
    return float(limit) if limit is not None else float("nan")
