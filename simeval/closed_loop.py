"""Closed-loop evaluation: episode runner, per-episode metrics, summaries and the nuScenes-replay table.

Metrics follow nuPlan's names where they match:
- `collision` / `at_fault_collision` (nuPlan `no_ego_at_fault_collisions`): the ego is not at fault when it
  was stopped, or when the other vehicle hit it from behind; None when the other party cannot be found.
- `drivable_area_compliance`: every corner of the ego box stayed within 0.3 m of the drivable area
  (nuPlan's max_violation_threshold), at every step.
- `progress_m` (nuPlan `ego_progress_along_expert_route`, without an expert): distance driven along the
  current lane's direction [m].
- `mean_speed_mps`, `min_ttc_s` (nuPlan `time_to_collision_within_bound`, unbounded here: the smallest
  gap / closing speed to a vehicle ahead whose box overlaps the ego's lateral extent, constant velocities;
  None when nothing ahead was ever closing in), `time_to_first_collision_s`, `length_s`, `steps`.
- replay only: `distance_to_log_m`, the mean distance from the ego to where the logged ego was at the same
  time [m] (a distance to the path alone would not see an ego that lags behind or stands still).
Summary: the collision rate with its 95 % Wilson interval, the means of the rest.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon

from simeval.errors import UserError
from simeval.scene import Scene

OFFROAD_TOLERANCE_M = 0.3  # [m] nuPlan drivable_area_compliance max_violation_threshold
STOPPED_MPS = 0.1  # [m/s] below this the ego is stopped and cannot be at fault


# ---------------------------------------------------------------- geometry of boxes


def box_polygon(xy, yaw_rad: float, length_m: float, width_m: float) -> Polygon:
    """The oriented box of an agent: centre xy [m], heading yaw [rad] (length along the heading)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    half_l, half_w = length_m / 2.0, width_m / 2.0
    corners = np.array([[half_l, half_w], [-half_l, half_w], [-half_l, -half_w], [half_l, -half_w]])
    rot = np.array([[c, -s], [s, c]])
    return Polygon(corners @ rot.T + np.asarray(xy, dtype=np.float64))


def ego_box(scene: Scene) -> Polygon:
    """The target's box in its own agent frame (centre at the origin, heading +y)."""
    return box_polygon((0.0, 0.0), math.pi / 2, scene.target.length_m, scene.target.width_m)


def agent_boxes(scene: Scene) -> list[Polygon]:
    """Boxes of the scene's other agents, agent frame, in `scene.agents` order."""
    return [box_polygon(a.xy, a.yaw_rad, a.length_m, a.width_m) for a in scene.agents]


def colliding_agents(scene: Scene, margin_m: float = 0.0) -> list[int]:
    """Indices of the agents whose box overlaps the ego box (grown by `margin_m`)."""
    ego = ego_box(scene)
    if margin_m:
        ego = ego.buffer(margin_m, join_style="mitre")
    return [i for i, b in enumerate(agent_boxes(scene)) if ego.intersects(b)]


def drivable_geometry(scene: Scene):
    """The scene's drivable area as one shapely geometry (holes cut out), or None when the map has none."""
    if not scene.map.drivable_area:
        return None
    area = shapely.union_all([shapely.make_valid(Polygon(p)) for p in scene.map.drivable_area])
    if scene.map.drivable_holes:
        area = area.difference(shapely.union_all([shapely.make_valid(Polygon(h)) for h in scene.map.drivable_holes]))
    return area


def is_offroad(scene: Scene, tolerance_m: float = OFFROAD_TOLERANCE_M) -> bool:
    """True when a corner of the ego box lies more than `tolerance_m` outside the drivable area."""
    area = drivable_geometry(scene)
    if area is None or area.is_empty:
        return True
    corners = shapely.points(np.asarray(ego_box(scene).exterior.coords)[:4])
    return bool(np.any(shapely.distance(corners, area) > tolerance_m))


def time_to_collision_s(scene: Scene) -> float:
    """[s] smallest gap / closing speed to an agent ahead in the ego's lateral extent (inf when none)."""
    best = math.inf
    v_ego, half_w, half_l = scene.target.speed_mps, scene.target.width_m / 2, scene.target.length_m / 2
    for a in scene.agents:
        x, y = a.xy
        if y <= 0 or abs(x) > half_w + a.width_m / 2:
            continue
        gap = y - half_l - a.length_m / 2
        closing = v_ego - a.speed_mps * math.sin(a.yaw_rad)  # the other's speed along +y
        if gap <= 0:
            return 0.0
        if closing > 1e-6:
            best = min(best, gap / closing)
    return best


def at_fault(scene: Scene, other: int | None) -> bool | None:
    """nuPlan's at-fault rule on the collision step: not at fault when stopped or hit from behind."""
    if other is None:
        return None
    if abs(scene.target.speed_mps) < STOPPED_MPS:
        return False
    a = scene.agents[other]
    behind = a.xy[1] < -scene.target.length_m / 2 + 0.5 and abs(a.xy[0]) < (scene.target.width_m + a.width_m) / 2
    return not behind


def _lane_direction_world(scene: Scene) -> np.ndarray:
    """(2,) unit direction of the current lane at the ego, world frame (the ego heading without a lane)."""
    yaw = scene.pose.yaw_rad
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    lane = scene.current_lane
    if lane is None:
        return heading
    pts = lane.points
    i = int(np.argmin((pts**2).sum(1)))
    j = min(i + 1, len(pts) - 1)
    i = j - 1
    d = pts[j] - pts[i]
    n = float(np.hypot(*d))
    if n < 1e-9:
        return heading
    # agent frame -> world: rotate by yaw - pi/2
    ang = math.atan2(d[1], d[0]) + yaw - math.pi / 2
    return np.array([math.cos(ang), math.sin(ang)])


# ---------------------------------------------------------------- per-episode metrics


@dataclass(frozen=True)
class EpisodeMetrics:
    """Closed-loop metrics of one episode (see the module docstring for the definitions).

    collision:                 the ego collided.
    at_fault_collision:        the ego was at fault in its first collision (None: no collision or undecided).
    drivable_area_compliance:  the ego box stayed in the drivable area at every step.
    progress_m:                [m] driven along the current lane's direction.
    mean_speed_mps:            [m/s] over the episode's steps.
    min_ttc_s:                 [s] smallest time to collision (None: never closing in on anything).
    time_to_first_collision_s: [s] from the start to the first collision (None: no collision).
    length_s:                  [s] simulated duration; steps: policy steps.
    distance_to_log_m:         [m] mean distance to the logged ego at the same time (nuScenes replay; None elsewhere).
    """

    collision: bool
    at_fault_collision: bool | None
    drivable_area_compliance: bool
    progress_m: float
    mean_speed_mps: float
    min_ttc_s: float | None
    time_to_first_collision_s: float | None
    length_s: float
    steps: int
    distance_to_log_m: float | None = None


class MetricsAccumulator:
    """Collects one episode's metrics from the Scene seen after each step."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self._prev_xy: np.ndarray | None = None
        self.steps = 0
        self.collision = False
        self.at_fault: bool | None = None
        self.first_collision_s: float | None = None
        self.offroad = False
        self.progress_m = 0.0
        self.speeds: list[float] = []
        self.min_ttc = math.inf
        self.log_distances: list[float] = []

    def start(self, scene: Scene) -> None:
        """The scene at reset (t = 0): the origin of progress."""
        self._prev_xy = np.array([scene.pose.x_m, scene.pose.y_m])
        self.offroad |= is_offroad(scene)
        self.min_ttc = min(self.min_ttc, time_to_collision_s(scene))

    def update(self, scene: Scene, collided: bool, log_distance_m: float | None = None) -> None:
        """The scene after one policy step; `collided` is the simulator's verdict for that step,
        `log_distance_m` [m] the distance to the logged ego at that time (replay only)."""
        self.steps += 1
        xy = np.array([scene.pose.x_m, scene.pose.y_m])
        if self._prev_xy is not None:
            self.progress_m += float((xy - self._prev_xy) @ _lane_direction_world(scene))
        self._prev_xy = xy
        self.speeds.append(float(scene.target.speed_mps))
        self.offroad |= is_offroad(scene)
        self.min_ttc = min(self.min_ttc, time_to_collision_s(scene))
        if log_distance_m is not None:
            self.log_distances.append(float(log_distance_m))
        if collided and not self.collision:
            self.collision = True
            self.first_collision_s = self.steps * self.dt_s
            hits = colliding_agents(scene, margin_m=0.5)
            if not hits and scene.agents:
                # the simulator may already have pushed the boxes apart: take the nearest agent within 2 m
                d = [ego_box(scene).distance(b) for b in agent_boxes(scene)]
                hits = [int(np.argmin(d))] if min(d) < 2.0 else []
            self.at_fault = at_fault(scene, hits[0] if hits else None)

    def result(self) -> EpisodeMetrics:
        return EpisodeMetrics(
            collision=self.collision, at_fault_collision=self.at_fault if self.collision else None,
            drivable_area_compliance=not self.offroad, progress_m=round(self.progress_m, 6),
            mean_speed_mps=round(float(np.mean(self.speeds)), 6) if self.speeds else 0.0,
            min_ttc_s=None if math.isinf(self.min_ttc) else round(self.min_ttc, 6),
            time_to_first_collision_s=self.first_collision_s, length_s=round(self.steps * self.dt_s, 6),
            steps=self.steps,
            distance_to_log_m=round(float(np.mean(self.log_distances)), 6) if self.log_distances else None,
        )


# ---------------------------------------------------------------- summary


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (0, 0 .. 1 for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


SUMMARY_MEANS = ("drivable_area_compliance", "progress_m", "mean_speed_mps", "min_ttc_s",
                 "time_to_first_collision_s", "length_s", "distance_to_log_m")


def summarize(rows: Iterable[dict]) -> dict[str, Any]:
    """Summary of episode rows (dicts with EpisodeMetrics fields; rows with an `error` are counted apart).

    collision_rate with collision_ci95 (Wilson); at_fault_rate = episodes with an at-fault collision /
    episodes (undecided_faults counts the collisions whose fault could not be decided); the mean of each
    other metric over the episodes where it is defined.
    """
    rows = list(rows)
    ok = [r for r in rows if not r.get("error")]
    n = len(ok)
    hits = sum(bool(r["collision"]) for r in ok)
    decided = [r["at_fault_collision"] for r in ok if r["collision"] and r["at_fault_collision"] is not None]
    out: dict[str, Any] = {
        "episodes": n, "errors": len(rows) - n,
        "collision_rate": hits / n if n else float("nan"),
        "collision_ci95": list(wilson_interval(hits, n)),
        "at_fault_rate": sum(decided) / n if n else float("nan"),
        "undecided_faults": hits - len(decided),
    }
    for key in SUMMARY_MEANS:
        vals = [float(r[key]) for r in ok if r.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else float("nan")
    return out


SUMMARY_HEADERS = ["Policy", "Episodes", "Collision", "95% CI", "At fault", "In drivable", "Progress [m]",
                   "Speed [m/s]", "Min TTC [s]", "Length [s]"]


def summary_row(name: str, s: dict[str, Any], with_log: bool = False) -> list[Any]:
    """One row of the closed-loop table for `format_table` (rates in %)."""
    lo, hi = s["collision_ci95"]
    row = [name, f"{s['episodes']}" + (f" (+{s['errors']} err)" if s["errors"] else ""),
           100 * s["collision_rate"], f"{100 * lo:.0f}-{100 * hi:.0f}%", 100 * s["at_fault_rate"],
           100 * s["drivable_area_compliance"], s["progress_m"], s["mean_speed_mps"], s["min_ttc_s"], s["length_s"]]
    if with_log:
        row.append(s["distance_to_log_m"])
    return row


def summary_table(summaries: dict[str, dict[str, Any]], title: str | None = None, with_log: bool = False) -> str:
    """The closed-loop table: one row per policy."""
    from simeval.report import format_table

    headers = SUMMARY_HEADERS + (["To log [m]"] if with_log else [])
    return format_table(headers, [summary_row(k, v, with_log) for k, v in summaries.items()], title=title)


# ---------------------------------------------------------------- highway episodes


@dataclass(frozen=True)
class EpisodeSpec:
    """One highway-env episode to run.

    policy: "idm", or a predictor name ("cv", "joint", ...); env: highway-env id; seed: reset seed;
    action: "continuous" or "meta"; video_dir: where to write <policy>_<seed>.mp4 (None: no video);
    checkpoint: trained checkpoint folder for the predictor (None: its default).
    """

    policy: str
    env: str = "highway-fast-v0"
    seed: int = 0
    action: str = "continuous"
    video_dir: str | None = None
    checkpoint: str | None = None
    max_steps: int | None = None

    @property
    def key(self) -> tuple:
        return (self.policy, self.env, self.action, self.seed)


_PREDICTORS: dict[tuple, Any] = {}


def load_predictor(name: str, checkpoint: str | None = None):
    """A predictor by registry name, built once per process.

    Trained models ("image", "text", "text-discrete", "joint") load `checkpoint`, else their cached default
    checkpoint (trained on the embedded data first when missing, as `simeval nuscenes` does).
    """
    key = (name, checkpoint)
    if key not in _PREDICTORS:
        import predictors
        from predictors.train import TRAINABLE

        if checkpoint is not None:
            if not Path(checkpoint).is_dir():
                raise UserError(f"--checkpoint {checkpoint}: no such checkpoint folder")
            _PREDICTORS[key] = predictors.load(checkpoint, model=name)
        elif name in TRAINABLE:
            from predictors.train import ensure_trained

            _PREDICTORS[key] = predictors.load(ensure_trained(name), model=name)
        else:
            _PREDICTORS[key] = predictors.load(name)
    return _PREDICTORS[key]


def make_policy(spec: EpisodeSpec, env):
    """The policy of a spec: None for idm (the ego is handed to highway-env's IDM), else a PredictorPolicy."""
    if spec.policy == "idm":
        return None
    from predictors.policy import PredictorPolicy

    meta = dict(env.unwrapped.action_type.actions_indexes) if spec.action == "meta" else None
    return PredictorPolicy(load_predictor(spec.policy, spec.checkpoint), meta_actions=meta)


def run_highway_episode(spec: EpisodeSpec) -> dict[str, Any]:
    """Run one highway-env episode; returns a JSON-ready row (spec fields + EpisodeMetrics, or `error`).

    Deterministic for a spec: the same spec gives the same row.
    """
    row: dict[str, Any] = {"policy": spec.policy, "env": spec.env, "action": spec.action, "seed": spec.seed}
    try:
        row.update(asdict(_highway_episode(spec)))
        row["error"] = None
    except Exception as exc:  # an episode that raises is recorded and the run goes on
        row["error"] = f"{type(exc).__name__}: {exc}"
    return row


def _highway_episode(spec: EpisodeSpec) -> EpisodeMetrics:
    from scenarios.highway import ego_to_idm, make_env

    env = make_env(spec.env, action=spec.action, render_mode="rgb_array" if spec.video_dir else None)
    try:
        env.reset(seed=spec.seed)
        policy = make_policy(spec, env)
        if policy is None:
            ego_to_idm(env)
        frames: list[np.ndarray] | None = [] if spec.video_dir else None
        metrics = drive_highway(env, policy, max_steps=spec.max_steps, frames=frames)
        if frames:
            write_video(Path(spec.video_dir) / f"{spec.policy}_{spec.env}_{spec.seed}.mp4", frames, fps=env.unwrapped.config["policy_frequency"])
        return metrics
    finally:
        env.close()


def drive_highway(env, policy, max_steps: int | None = None, frames: list | None = None) -> EpisodeMetrics:
    """Drive a reset highway-env environment until it terminates or truncates; returns the episode's metrics.

    policy: anything with reset() and act(scene) -> action (a PredictorPolicy), or None to send a neutral
    action (for an ego already handed to IDM with `scenarios.highway.ego_to_idm`).
    frames: a list to append the env's rgb_array frames to (the env must render rgb_array), or None.
    """
    from scenarios.highway import SceneTracker

    u = env.unwrapped
    if policy is not None:
        policy.reset()
    neutral = np.zeros(env.action_space.shape, dtype=np.float32) if env.action_space.shape else 1
    tracker = SceneTracker(env)
    tracker.observe()
    scene = tracker.scene()
    metrics = MetricsAccumulator(dt_s=1.0 / u.config["policy_frequency"])
    metrics.start(scene)
    if frames is not None:
        frames.append(_frame(env))
    for _ in range(max_steps or 10**6):
        action = neutral if policy is None else policy.act(scene)
        _, _, terminated, truncated, _ = env.step(action)
        tracker.observe()
        scene = tracker.scene()
        metrics.update(scene, collided=bool(u.vehicle.crashed))
        if frames is not None:
            frames.append(_frame(env))
        if terminated or truncated:
            break
    return metrics.result()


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


# ---------------------------------------------------------------- runs: episodes.jsonl, resume, workers


def read_episodes(path: Path) -> list[dict[str, Any]]:
    """Rows of an episodes.jsonl; a torn last line (interrupted write) is ignored."""
    rows = []
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def run_episodes(specs: Sequence[EpisodeSpec], out_path: Path, workers: int = 1, resume: bool = False,
                 progress: bool = True) -> list[dict[str, Any]]:
    """Run specs, appending each finished row to `out_path` (JSON lines) at once, in spec order.

    resume=True skips specs whose row is already in the file (torn last line dropped first).
    workers > 1 runs episodes in worker processes (forkserver); rows are written in spec order, so the file is the
    same as a serial run's. Returns every row of the file that matches a spec.
    """
    from tqdm import tqdm

    out_path.parent.mkdir(parents=True, exist_ok=True)
    done_rows = read_episodes(out_path) if resume else []
    if not resume and out_path.exists():
        out_path.unlink()
    # rewrite cleanly so a torn last line cannot corrupt what follows
    with open(out_path, "w") as fh:
        for r in done_rows:
            fh.write(json.dumps(r) + "\n")
    done = {(r["policy"], r["env"], r["action"], r["seed"]) for r in done_rows}
    todo = [s for s in specs if s.key not in done]
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="episodes", unit="ep", disable=not progress)

    def write(row: dict[str, Any]) -> None:
        with open(out_path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        bar.update(1)
        bar.set_postfix_str(f"{row['policy']} seed {row['seed']}" + (" ERROR" if row.get("error") else ""))

    try:
        if workers <= 1 or len(todo) <= 1:
            for spec in todo:
                write(run_highway_episode(spec))
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # forkserver: the workers fork from one clean process that imported the harness once (a plain fork
            # of a parent whose torch thread pool is running can deadlock; spawn re-imports everything per worker)
            ctx = mp.get_context("forkserver")
            ctx.set_forkserver_preload(["simeval.closed_loop", "scenarios.highway", "highway_env", "torch"])
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
                for row in pool.map(run_highway_episode, todo):
                    write(row)
    finally:
        bar.close()
    wanted = {s.key for s in specs}
    return [r for r in read_episodes(out_path) if (r["policy"], r["env"], r["action"], r["seed"]) in wanted]


def summarize_by_policy(rows: Iterable[dict[str, Any]], order: Sequence[str]) -> dict[str, dict[str, Any]]:
    """summarize() per policy, in `order`, rows sorted by seed so the result does not depend on file order."""
    rows = sorted(rows, key=lambda r: (r["policy"], r["seed"]))
    return {p: summarize(r for r in rows if r["policy"] == p) for p in order}


# ---------------------------------------------------------------- nuScenes replay


def replay_table(predictor, source, limit: int | None = None, progress: bool = True) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Closed-loop nuScenes replay of `predictor` over the scenes of `source` (a scenarios.nuscenes.NuScenesSource).

    One episode per nuScenes scene of the source's split (the first prediction token of each scene gives
    the ego agent and start time; at most `limit` episodes): the ego follows the predictor through
    PredictorPolicy in simeval/NuScenesReplay-v0, every other agent replays its log. Returns
    (rows, summary): one dict per episode (scene token, instance token, EpisodeMetrics fields with
    `distance_to_log_m`, `error`) and `summarize(rows)`. `summary_table({name: summary}, with_log=True)`
    prints it.
    """
    from tqdm import tqdm

    from predictors.policy import PredictorPolicy
    from simeval.gym.replay import NuScenesReplay, replay_starts

    starts = replay_starts(source)
    if limit is not None:
        starts = starts[:limit]
    rows = []
    for token in tqdm(starts, desc="replay", unit="ep", disable=not progress):
        row: dict[str, Any] = {"token": token}
        try:
            env = NuScenesReplay(source=source, token=token)
            policy = PredictorPolicy(predictor)
            row.update(asdict(run_replay_episode(env, policy)))
            row["error"] = None
        except Exception as exc:
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
    return rows, summarize(rows)


def run_replay_episode(env, policy) -> EpisodeMetrics:
    """Drive one NuScenesReplay episode with a PredictorPolicy-like policy (act(scene) -> action)."""
    env.reset(seed=0)
    policy.reset()
    metrics = MetricsAccumulator(dt_s=env.policy_dt_s)
    metrics.start(env.scene)
    while True:
        _, _, terminated, truncated, info = env.step(policy.act(env.scene))
        metrics.update(env.scene, collided=bool(info["collision"]), log_distance_m=info["distance_to_logged_ego_m"])
        if terminated or truncated:
            break
    return metrics.result()
