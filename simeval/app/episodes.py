"""Closed-loop highway-env episodes: drive a policy through one episode and score it.

One episode is described by an `EpisodeSpec`; `EpisodeSpec.run()` gives a JSON-ready row of
`simeval.closed_loop.EpisodeMetrics` fields (or an `error`); `EpisodeSpec.start` sets the episode up for
`simeval.app.batched`, which steps several together (`HighwayDrive` is one episode's step). `row_key` tells rows
apart for every kind of episode (simeval.app.replay's too). `write_video` keeps the frames as mp4.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from predictors.encoders import LoraSettings
from scenarios.highway import SceneTracker, ego_to_idm, make_env, vehicle_pose, yaw_rate_radps
from simeval.app.batched import run_batched
from simeval.app.policy import EgoState, PredictorPolicy
from simeval.app.zoo import load_predictor
from simeval.closed_loop import EpisodeMetrics, MetricsAccumulator, row_label
from simeval.predictor import Prediction
from simeval.scene import Scene


@dataclass(frozen=True)
class EpisodeSpec:
    """One highway-env episode to run.

    policy: "idm", or a predictor name ("cv", "joint", ...); env: highway-env id; seed: reset seed;
    action: "continuous" or "meta"; video_dir: where to write <label>_<env>_<seed>.mp4 (None: no video);
    checkpoint: trained checkpoint folder for the predictor (None: its default); trajectory_set: an
    official-format trajectory-set file the predictor is trained for (None: its default, or the checkpoint's
    own); decoder / mtp_modes: the trained predictor's decoder (predictors.decoders; None: its default, or the
    checkpoint's own); finetune / lora: how its encoder trained (simeval.app.zoo.finetune_settings); max_steps: at most this many 0.1 s steps (None: until the environment ends the episode); select: how
    the predictor's mode is chosen
    (simeval.app.policy.SELECT_STRATEGIES; ignored by idm); replan_hz: [Hz] the predictor's replanning rate;
    margin: the hysteresis margin; top_k: the modes `expected` averages and `safe` re-ranks; metrics: import
    paths `pkg.mod:factory` of metrics beyond the registry's (--metric, resolved in the worker; simeval.metric).
    """

    policy: str
    env: str = "highway-fast-v0"
    seed: int = 0
    action: str = "continuous"
    video_dir: str | None = None
    checkpoint: str | None = None
    trajectory_set: str | None = None
    decoder: str | None = None
    mtp_modes: int | None = None
    finetune: str | None = None
    lora: LoraSettings | None = None
    max_steps: int | None = None
    select: str = "argmax"
    replan_hz: float = 2.0
    margin: float = 0.1
    top_k: int = 5
    metrics: tuple[str, ...] = ()

    @property
    def row_select(self) -> str | None:
        """The `select` an episode row records: None for idm, which drives without the predictor."""
        return None if self.policy == "idm" else self.select

    @property
    def header(self) -> dict[str, Any]:
        """The fields of the episode's row that tell it apart from every other row."""
        return {"policy": self.policy, "env": self.env, "action": self.action, "seed": self.seed,
                "select": self.row_select}

    def run(self) -> dict[str, Any]:
        return run_highway_episode(self)

    def start(self, row: dict[str, Any]) -> HighwayEpisode:
        """The episode set up and reset, ready to step (simeval.app.batched); `row` gains nothing here."""
        return HighwayEpisode(self)

    @property
    def label(self) -> str:
        """The policy's name in tables: the predictor, with the strategy when it is not argmax (`joint[safe]`)."""
        return row_label(self.policy, self.row_select)


KEY_FIELDS = ("policy", "env", "action", "seed", "select", "agents", "token")  # a row's identity (row_key)


def row_key(row: dict[str, Any]) -> tuple:
    """The identity of an episode row or of a spec's `header` (rows written before `select` existed are argmax
    rows; fields a kind of episode does not have are None)."""
    select = row.get("select", None if row["policy"] == "idm" else "argmax")
    return tuple(select if k == "select" else row.get(k) for k in KEY_FIELDS)


def make_policy(spec: EpisodeSpec, env):
    """The policy of a spec: None for idm (the ego is handed to highway-env's IDM), else a PredictorPolicy
    stepping at the environment's policy frequency."""
    if spec.policy == "idm":
        return None
    u = env.unwrapped
    meta = dict(u.action_type.actions_indexes) if spec.action == "meta" else None
    predictor = load_predictor(spec.policy, spec.checkpoint, trajectory_set=spec.trajectory_set, decoder=spec.decoder,
                               mtp_modes=spec.mtp_modes, finetune=spec.finetune, lora=spec.lora)
    return PredictorPolicy(predictor, meta_actions=meta, select=spec.select,
                           replan_hz=spec.replan_hz, dt_s=1.0 / u.config["policy_frequency"], margin=spec.margin,
                           top_k=spec.top_k)


def run_highway_episode(spec: EpisodeSpec) -> dict[str, Any]:
    """Run one highway-env episode; returns a JSON-ready row (spec fields + EpisodeMetrics, or `error`).

    Rows of the `safe` strategy also hold `override_share`: the share of replanning steps where it did not take
    the arg-max mode. Deterministic for a spec: the same spec gives the same row, alone or stepped in a batch
    with others (`simeval.app.batched.run_batched`, which this is with one spec).
    """
    return run_batched([spec])[0]


def override_share_fields(select: str | None, policy) -> dict[str, Any]:
    """What a row of the `safe` strategy adds: `override_share` of its PredictorPolicy (rounded; None before any
    replan); nothing for the other strategies."""
    if select != "safe":
        return {}
    share = policy.override_share if policy is not None else None
    return {"override_share": None if share is None else round(share, 6)}


def finished_row(episode, video_name: str, fps: float) -> dict[str, Any]:
    """The results of a finished episode (HighwayEpisode, simeval.app.replay.ReplayEpisode: `spec`, `drive`,
    `policy`, `frames`) for its row: EpisodeMetrics fields, `override_share` for safe; its video, when frames were
    kept, written to <video_dir>/<label>_<video_name>.mp4 (`joint[safe]` -> `joint-safe`)."""
    spec = episode.spec
    fields = episode.drive.result().row()
    fields.update(override_share_fields(spec.row_select, episode.policy))
    if episode.frames:
        label = spec.label.replace("[", "-").replace("]", "")
        write_video(Path(spec.video_dir) / f"{label}_{video_name}.mp4", episode.frames, fps=fps)
    return fields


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
            if self.policy is None:
                ego_to_idm(self.env)
            self.frames: list[np.ndarray] | None = [] if spec.video_dir else None
            self.drive = HighwayDrive(self.env, self.policy, max_steps=spec.max_steps, frames=self.frames,
                                      expert_xy_m=highway_expert_path(spec.env, spec.seed, spec.max_steps),
                                      metrics=spec.metrics)
        except BaseException:
            self.env.close()
            raise

    def finish(self) -> dict[str, Any]:
        return finished_row(self, f"{self.spec.env}_{self.spec.seed}", fps=self.env.unwrapped.config["policy_frequency"])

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
            ego_to_idm(env)
            u = env.unwrapped
            pose = vehicle_pose(u.vehicle)
            path = [(pose.x_m, pose.y_m)]
            neutral = np.zeros(env.action_space.shape, dtype=np.float32)
            for _ in range(max_steps or 10**6):
                _, _, terminated, truncated, _ = env.step(neutral)
                pose = vehicle_pose(u.vehicle)
                path.append((pose.x_m, pose.y_m))
                if terminated or truncated:
                    break
        finally:
            env.close()
        _EXPERT_PATHS[key] = np.array(path)
    return _EXPERT_PATHS[key]


def drive_highway(env, policy, max_steps: int | None = None, frames: list | None = None,
                  expert_xy_m: np.ndarray | None = None) -> EpisodeMetrics:
    """Drive a reset highway-env environment until it terminates or truncates; returns the episode's metrics.

    policy: anything with reset() and act(scene) -> action (a PredictorPolicy), or None to send a neutral
    action (for an ego already handed to IDM with `scenarios.highway.ego_to_idm`). A policy with a
    `replans_next` property gets the full Scene only at the steps where it is True and an
    `simeval.app.policy.EgoState` between; the metrics read the light `SceneTracker.frame()` at every step.
    frames: a list to append the env's rgb_array frames to (the env must render rgb_array), or None.
    expert_xy_m: (M, 2) [m] world path of the expert for nuPlan's progress metrics (`highway_expert_path`), or
    None to leave them out.
    """
    drive = HighwayDrive(env, policy, max_steps=max_steps, frames=frames, expert_xy_m=expert_xy_m)
    while not drive.done:
        drive.step()
    return drive.result()


class HighwayDrive:
    """One highway-env episode stepped from outside: `drive_highway` steps one alone, simeval.app.batched
    several together (arguments as `drive_highway`'s; the policy is reset here).

    At each `step` the policy acts once (0.1 s at highway-env's 10 Hz); where `replans_next` it needs the ego's
    `scene()`, and a runner may hand `step` the predictor's Prediction for that Scene, made in a batch.
    `done` after the environment terminated or truncated, or `max_steps`; then `result()` gives the metrics.
    """

    def __init__(self, env, policy, max_steps: int | None = None, frames: list | None = None,
                 expert_xy_m: np.ndarray | None = None, metrics: Sequence[str] = ()) -> None:
        self.env, self.policy, self.frames, self.expert_xy_m = env, policy, frames, expert_xy_m
        self.max_steps = max_steps or 10**6
        u = env.unwrapped
        if policy is not None:
            policy.reset()
        self.neutral = np.zeros(env.action_space.shape, dtype=np.float32) if env.action_space.shape else 1
        self.tracker = SceneTracker(env)
        self.tracker.observe()
        self.metrics = MetricsAccumulator(dt_s=1.0 / u.config["policy_frequency"], speed_range_mps=_speed_range(policy),
                                          metrics=metrics)
        self.metrics.start(self.tracker.frame())
        self.speed_limits = [lane_speed_limit_mps(u.vehicle)]  # per frame, for nuPlan's speed_limit_compliance
        if frames is not None:
            frames.append(_frame(env))
        self.steps = 0
        self.done = False
        self._scene: Scene | None = None

    @property
    def replans_next(self) -> bool:
        """Whether the next step's action needs the ego's Scene (and so a prediction)."""
        return self.policy is not None and getattr(self.policy, "replans_next", True)

    def scene(self) -> Scene:
        """The ego's Scene now (the costly part of a step, built once per step and only when asked)."""
        if self._scene is None:
            self._scene = self.tracker.scene()
        return self._scene

    def step(self, prediction: Prediction | None = None) -> None:
        """One step; prediction: the predictor's for `scene()` where the policy replans (None: it predicts)."""
        u = self.env.unwrapped
        if self.policy is None:
            action = self.neutral
        elif self.replans_next:
            scene = self.scene()
            action = self.policy.act(scene) if prediction is None else self.policy.act(scene, prediction)
        else:
            ego = u.vehicle
            action = self.policy.act(EgoState(vehicle_pose(ego), float(ego.speed), yaw_rate_radps(ego), float(ego.LENGTH)))
        _, _, terminated, truncated, _ = self.env.step(action)
        self._scene = None
        self.steps += 1
        self.tracker.observe()
        self.metrics.update(self.tracker.frame(), collided=bool(u.vehicle.crashed))
        self.speed_limits.append(lane_speed_limit_mps(u.vehicle))
        if self.frames is not None:
            self.frames.append(_frame(self.env))
        self.done = bool(terminated or truncated) or self.steps >= self.max_steps

    def result(self) -> EpisodeMetrics:
        return self.metrics.result(expert_xy_m=self.expert_xy_m, speed_limit_mps=np.array(self.speed_limits))


def _speed_range(policy) -> tuple[float, float] | None:
    """The training speed range of the predictor a policy drives with (None: idm, or unknown)."""
    return getattr(getattr(policy, "predictor", None), "training_speed_range_mps", None)


def lane_speed_limit_mps(vehicle) -> float:
    """[m/s] the speed limit of a highway-env vehicle's lane (NaN: none)."""
    limit = getattr(getattr(vehicle, "lane", None), "speed_limit", None)
    return float(limit) if limit is not None else float("nan")


def _frame(env) -> np.ndarray:
    frame = env.render()
    env.unwrapped.enable_auto_render = False  # else every later simulation substep renders too
    return frame


def write_video(path: Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Write RGB frames (H, W, 3) uint8 as an mp4 (OpenCV, mp4v)."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError(f"write_video: no frames for {path}")
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    try:
        for f in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
