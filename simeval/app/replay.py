"""Closed-loop nuScenes-replay episodes: drive a policy through simeval/NuScenesReplay-v0 and score it.

One episode is a `ReplaySpec` (a policy, a prediction token = ego agent and start time, how the others move);
`ReplaySpec.run()` gives the JSON-ready row that `simeval replay` writes to episodes.jsonl. `replay_table`
is the replay table `simeval nuscenes` prints after open loop, for predictors already loaded.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

from tqdm import tqdm

from predictors.encoders import LoraSettings
from simeval.app.batched import run_batched
from simeval.app.episodes import finished_row
from simeval.app.policy import PredictorPolicy
from simeval.app.zoo import load_predictor, open_source
from simeval.closed_loop import EpisodeMetrics, MetricsAccumulator, row_label, summarize
from simeval.gym.replay import EPISODE_S, NuScenesReplay, replay_starts
from simeval.predictor import Prediction
from simeval.scene import Scene

REPLAY_ENV = "nuscenes-replay"  # the `env` of replay rows


@dataclass(frozen=True)
class ReplaySpec:
    """One nuScenes-replay episode to run.

    policy: a predictor name ("log", "lane-idm", "joint", ...) or import path; token: the prediction token
    `instance_sample` (the ego agent and the start keyframe); agents: "log" or "idm" (simeval.gym.replay);
    dataroot / version / split: the dataset (None: the embedded one); checkpoint: the predictor's checkpoint
    folder (None: its default); trajectory_set: an official-format trajectory-set file the predictor is trained
    for (None: its default, or the checkpoint's own); decoder / mtp_modes: the trained predictor's decoder (None: its
    default, or the checkpoint's own); finetune / lora: how its encoder trained (simeval.app.zoo.finetune_settings); seed: the run's seed (it chose the episode set when
    capped); select / replan_hz / margin / top_k: as `simeval.app.episodes.EpisodeSpec`; horizon_s: [s]
    episode length; video_dir: where to write <label>_<token>.mp4 (None: no video); metrics: as EpisodeSpec's.
    """

    policy: str
    token: str
    agents: str = "log"
    dataroot: str | None = None
    version: str | None = None
    split: str = "val"
    checkpoint: str | None = None
    trajectory_set: str | None = None
    decoder: str | None = None
    mtp_modes: int | None = None
    finetune: str | None = None
    lora: LoraSettings | None = None
    seed: int = 0
    select: str = "argmax"
    replan_hz: float = 2.0
    margin: float = 0.1
    top_k: int = 5
    horizon_s: float = EPISODE_S
    video_dir: str | None = None
    metrics: tuple[str, ...] = ()

    @property
    def header(self) -> dict[str, Any]:
        """The fields of the episode's row that tell it apart from every other row."""
        return {"policy": self.policy, "env": REPLAY_ENV, "action": "continuous", "seed": self.seed,
                "select": self.select, "agents": self.agents, "token": self.token}

    @property
    def row_select(self) -> str:
        """The `select` an episode row records (every replay policy drives through the predictor's modes)."""
        return self.select

    @property
    def label(self) -> str:
        return row_label(self.policy, self.select)

    def run(self) -> dict[str, Any]:
        """Run the episode; a JSON-ready row (header, scene name, EpisodeMetrics fields, or `error`); the same
        row alone or stepped in a batch with others (`simeval.app.batched.run_batched`, which this is with one)."""
        return run_batched([self])[0]

    def start(self, row: dict[str, Any]) -> ReplayEpisode:
        """The episode set up and reset, ready to step (simeval.app.batched); `row` gains the scene's name."""
        source = open_source(self.dataroot, self.version, self.split)
        row["scene"] = source.nusc.get("scene", source.nusc.get("sample", self.token.split("_")[1])["scene_token"])["name"]
        return ReplayEpisode(self, source)


class ReplayEpisode:
    """A ReplaySpec's episode under way: its NuScenesReplay (reset), PredictorPolicy and `ReplayDrive` (`drive`);
    `finish()` gives the row's results once the drive is done (video written), `close()` frees the env."""

    def __init__(self, spec: ReplaySpec, source) -> None:
        self.spec = spec
        self.env = NuScenesReplay(source=source, token=spec.token, agents=spec.agents, horizon_s=spec.horizon_s,
                                  render_mode="rgb_array" if spec.video_dir else None)
        predictor = load_predictor(spec.policy, spec.checkpoint, dataroot=spec.dataroot, version=spec.version,
                                   trajectory_set=spec.trajectory_set, decoder=spec.decoder, mtp_modes=spec.mtp_modes,
                                   finetune=spec.finetune, lora=spec.lora)
        self.policy = PredictorPolicy(predictor, dt_s=self.env.policy_dt_s, select=spec.select,
                                      replan_hz=spec.replan_hz, margin=spec.margin, top_k=spec.top_k)
        self.frames: list | None = [] if spec.video_dir else None
        self.drive = ReplayDrive(self.env, self.policy, frames=self.frames, metrics=spec.metrics)

    def finish(self) -> dict[str, Any]:
        return finished_row(self, f"{self.spec.agents}_{self.spec.token}", fps=1 / self.env.policy_dt_s)

    def close(self) -> None:
        self.env.close()


def run_replay_episode(env, policy, frames: list | None = None) -> EpisodeMetrics:
    """Drive one NuScenesReplay episode with a PredictorPolicy-like policy (act(scene) -> action), one action per
    0.1 s step; the policy reads `env.scene`, so the observation (raster, prompt) is not built (`env.advance`).
    frames: a list to append `env.render()` to after each step (the env must render rgb_array), or None."""
    drive = ReplayDrive(env, policy, frames=frames)
    while not drive.done:
        drive.step()
    return drive.result()


class ReplayDrive:
    """One NuScenesReplay episode stepped from outside (as `simeval.app.episodes.HighwayDrive`): reset here,
    `scene()` is the env's Scene, `step(prediction=None)` one 0.1 s step, `done` at truncation, then `result()`."""

    def __init__(self, env, policy, frames: list | None = None, metrics: Sequence[str] = ()) -> None:
        self.env, self.policy, self.frames = env, policy, frames
        env.reset(seed=0)
        policy.reset()
        speed_range = getattr(getattr(policy, "predictor", None), "training_speed_range_mps", None)
        self.metrics = MetricsAccumulator(dt_s=env.policy_dt_s, speed_range_mps=speed_range, metrics=metrics)
        self.metrics.start(env.scene)
        if frames is not None:
            frames.append(env.render())
        self.done = False

    @property
    def replans_next(self) -> bool:
        return getattr(self.policy, "replans_next", True)

    def scene(self) -> Scene:
        return self.env.scene

    def step(self, prediction: Prediction | None = None) -> None:
        scene = self.env.scene
        action = self.policy.act(scene) if prediction is None else self.policy.act(scene, prediction)
        _, _, truncated, info = self.env.advance(action)
        self.metrics.update(self.env.scene, collided=bool(info["collision"]), log_distance_m=info["distance_to_logged_ego_m"])
        if self.frames is not None:
            self.frames.append(self.env.render())
        self.done = bool(truncated)

    def result(self) -> EpisodeMetrics:
        # the expert of nuPlan's progress metrics: the logged ego over the same time
        return self.metrics.result(expert_xy_m=self.env.logged_path_world)


def replay_table(predictor, source, limit: int | None = None, agents: str = "log", progress: bool = True
                 ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Closed-loop nuScenes replay of a loaded `predictor` over the first `limit` episodes of the default set
    (`simeval.gym.replay.replay_starts`) of `source`, arg-max mode replanned at 2 Hz and tracked at 10 Hz.

    Returns (rows, summary): one dict per episode (token, EpisodeMetrics fields with `distance_to_log_m`,
    `error`) and `summarize(rows)`.
    """
    rows = []
    for token in tqdm(replay_starts(source, limit), desc="replay", unit="ep", disable=not progress):
        row: dict[str, Any] = {"token": token, "agents": agents}
        try:
            env = NuScenesReplay(source=source, token=token, agents=agents)
            row.update(run_replay_episode(env, PredictorPolicy(predictor, dt_s=env.policy_dt_s)).row())
            row["error"] = None
        except Exception as exc:
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
    return rows, summarize(rows)
