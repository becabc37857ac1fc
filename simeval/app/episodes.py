"""Closed-loop episodes: drive a policy through one highway-env or nuScenes-replay episode and score it.

One episode is described by an `EpisodeSpec` (highway-env) or a replay token; the result is a JSON-ready row
of `simeval.closed_loop.EpisodeMetrics` fields (or an `error`). `write_video` keeps the frames as mp4.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from scenarios.highway import SceneTracker, ego_to_idm, make_env
from simeval.app.policy import PredictorPolicy
from simeval.app.zoo import load_predictor
from simeval.closed_loop import EpisodeMetrics, MetricsAccumulator, row_label, summarize
from simeval.gym.replay import NuScenesReplay, replay_starts


@dataclass(frozen=True)
class EpisodeSpec:
    """One highway-env episode to run.

    policy: "idm", or a predictor name ("cv", "joint", ...); env: highway-env id; seed: reset seed;
    action: "continuous" or "meta"; video_dir: where to write <label>_<env>_<seed>.mp4 (None: no video);
    checkpoint: trained checkpoint folder for the predictor (None: its default); max_steps: at most this many
    0.1 s steps (None: until the environment ends the episode); select: how the predictor's mode is chosen
    (simeval.app.policy.SELECT_STRATEGIES; ignored by idm); replan_hz: [Hz] the predictor's replanning rate;
    margin: the hysteresis margin; top_k: the modes `expected` averages and `safe` re-ranks.
    """

    policy: str
    env: str = "highway-fast-v0"
    seed: int = 0
    action: str = "continuous"
    video_dir: str | None = None
    checkpoint: str | None = None
    max_steps: int | None = None
    select: str = "argmax"
    replan_hz: float = 2.0
    margin: float = 0.1
    top_k: int = 5

    @property
    def row_select(self) -> str | None:
        """The `select` an episode row records: None for idm, which drives without the predictor."""
        return None if self.policy == "idm" else self.select

    @property
    def key(self) -> tuple:
        return (self.policy, self.env, self.action, self.seed, self.row_select)

    @property
    def label(self) -> str:
        """The policy's name in tables: the predictor, with the strategy when it is not argmax (`joint[safe]`)."""
        return row_label(self.policy, self.row_select)


def row_key(row: dict[str, Any]) -> tuple:
    """The key of an episode row, as EpisodeSpec.key (rows written before `select` existed are argmax rows)."""
    select = row.get("select", None if row["policy"] == "idm" else "argmax")
    return (row["policy"], row["env"], row["action"], row["seed"], select)


def make_policy(spec: EpisodeSpec, env):
    """The policy of a spec: None for idm (the ego is handed to highway-env's IDM), else a PredictorPolicy
    stepping at the environment's policy frequency."""
    if spec.policy == "idm":
        return None
    u = env.unwrapped
    meta = dict(u.action_type.actions_indexes) if spec.action == "meta" else None
    return PredictorPolicy(load_predictor(spec.policy, spec.checkpoint), meta_actions=meta, select=spec.select,
                           replan_hz=spec.replan_hz, dt_s=1.0 / u.config["policy_frequency"], margin=spec.margin,
                           top_k=spec.top_k)


def run_highway_episode(spec: EpisodeSpec) -> dict[str, Any]:
    """Run one highway-env episode; returns a JSON-ready row (spec fields + EpisodeMetrics, or `error`).

    Rows of the `safe` strategy also hold `override_share`: the share of replanning steps where it did not take
    the arg-max mode. Deterministic for a spec: the same spec gives the same row.
    """
    row: dict[str, Any] = {"policy": spec.policy, "env": spec.env, "action": spec.action, "seed": spec.seed,
                           "select": spec.row_select}
    try:
        metrics, policy = _highway_episode(spec)
        row.update(asdict(metrics))
        if spec.row_select == "safe":
            share = policy.override_share if policy is not None else None
            row["override_share"] = None if share is None else round(share, 6)
        row["error"] = None
    except Exception as exc:  # an episode that raises is recorded and the run goes on
        row["error"] = f"{type(exc).__name__}: {exc}"
    return row


def _highway_episode(spec: EpisodeSpec):
    env = make_env(spec.env, action=spec.action, render_mode="rgb_array" if spec.video_dir else None)
    try:
        env.reset(seed=spec.seed)
        policy = make_policy(spec, env)
        if policy is None:
            ego_to_idm(env)
        frames: list[np.ndarray] | None = [] if spec.video_dir else None
        metrics = drive_highway(env, policy, max_steps=spec.max_steps, frames=frames)
        if frames:
            name = spec.label.replace("[", "-").replace("]", "")
            write_video(Path(spec.video_dir) / f"{name}_{spec.env}_{spec.seed}.mp4", frames,
                        fps=env.unwrapped.config["policy_frequency"])
        return metrics, policy
    finally:
        env.close()


def drive_highway(env, policy, max_steps: int | None = None, frames: list | None = None) -> EpisodeMetrics:
    """Drive a reset highway-env environment until it terminates or truncates; returns the episode's metrics.

    policy: anything with reset() and act(scene) -> action (a PredictorPolicy), or None to send a neutral
    action (for an ego already handed to IDM with `scenarios.highway.ego_to_idm`).
    frames: a list to append the env's rgb_array frames to (the env must render rgb_array), or None.
    """
    u = env.unwrapped
    if policy is not None:
        policy.reset()
    neutral = np.zeros(env.action_space.shape, dtype=np.float32) if env.action_space.shape else 1
    tracker = SceneTracker(env)
    tracker.observe()
    scene = tracker.scene()
    metrics = MetricsAccumulator(dt_s=1.0 / u.config["policy_frequency"], speed_range_mps=_speed_range(policy))
    metrics.start(scene)
    speed_limits = [lane_speed_limit_mps(u.vehicle)]  # per frame, for nuPlan's speed_limit_compliance
    if frames is not None:
        frames.append(_frame(env))
    for _ in range(max_steps or 10**6):
        action = neutral if policy is None else policy.act(scene)
        _, _, terminated, truncated, _ = env.step(action)
        tracker.observe()
        scene = tracker.scene()
        metrics.update(scene, collided=bool(u.vehicle.crashed))
        speed_limits.append(lane_speed_limit_mps(u.vehicle))
        if frames is not None:
            frames.append(_frame(env))
        if terminated or truncated:
            break
    return metrics.result(speed_limit_mps=np.array(speed_limits))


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


# ---------------------------------------------------------------- nuScenes replay


def replay_table(predictor, source, limit: int | None = None, progress: bool = True) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Closed-loop nuScenes replay of `predictor` over the scenes of `source` (a scenarios.nuscenes.NuScenesSource).

    One episode per nuScenes scene of the source's split (the first prediction token of each scene gives
    the ego agent and start time; at most `limit` episodes): the ego follows the predictor through
    PredictorPolicy (arg-max mode, replanned at 2 Hz, tracked at 10 Hz) in simeval/NuScenesReplay-v0, every other agent replays its log. Returns
    (rows, summary): one dict per episode (scene token, instance token, EpisodeMetrics fields with
    `distance_to_log_m`, `error`) and `summarize(rows)`. `summary_table({name: summary}, with_log=True)`
    prints it.
    """
    starts = replay_starts(source)
    if limit is not None:
        starts = starts[:limit]
    rows = []
    for token in tqdm(starts, desc="replay", unit="ep", disable=not progress):
        row: dict[str, Any] = {"token": token}
        try:
            env = NuScenesReplay(source=source, token=token)
            policy = PredictorPolicy(predictor, dt_s=env.policy_dt_s)
            row.update(asdict(run_replay_episode(env, policy)))
            row["error"] = None
        except Exception as exc:
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
    return rows, summarize(rows)


def run_replay_episode(env, policy) -> EpisodeMetrics:
    """Drive one NuScenesReplay episode with a PredictorPolicy-like policy (act(scene) -> action), one action per
    0.1 s step; the policy reads `env.scene`, so the observation (raster, prompt) is not built (`env.advance`)."""
    env.reset(seed=0)
    policy.reset()
    metrics = MetricsAccumulator(dt_s=env.policy_dt_s, speed_range_mps=_speed_range(policy))
    metrics.start(env.scene)
    step = getattr(env, "advance", None)
    while True:
        if step is not None:
            _, terminated, truncated, info = step(policy.act(env.scene))
        else:
            _, _, terminated, truncated, info = env.step(policy.act(env.scene))
        metrics.update(env.scene, collided=bool(info["collision"]), log_distance_m=info["distance_to_logged_ego_m"])
        if terminated or truncated:
            break
    # the expert of nuPlan's progress metrics: the logged ego over the episode (which lasts its remaining log)
    return metrics.result(expert_xy_m=env.logged_path_world)
