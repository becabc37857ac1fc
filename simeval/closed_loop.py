"""Closed-loop metrics: per-episode metrics from the states an episode passes through, and their summaries.

An episode is scored from one `simeval.metric.TraceFrame` per step (the reset state first): a simulator gives
them directly (`scenarios.highway.SceneTracker.frame`), or as `simeval.metric.PendingFrame`s that the accumulator
builds when first read, all in one pass (`SceneTracker.observe_frame`), or `MetricsAccumulator` makes them from
Scenes (`simeval.metric.scene_frame`). Metrics follow nuPlan's names where they match:
- `score` and every metric of the registry (`simeval.metric`: nuPlan's `no_ego_at_fault_collisions`,
  `time_to_collision_within_bound`, ..., installed plugins, and the run's `--metric` import paths): each a field
  of the row under its name; `score` is the one they compose by their roles (`simeval.metric.score_episode`).
- `collision`: the simulator reported one (the time of the first: `time_to_first_collision_s`).
  `at_fault_collision`: one of the ego's collisions is at fault by nuPlan's classification
  (simeval/metric/no_at_fault_collisions.py: the first box overlap per track; at fault when ACTIVE_FRONT, STOPPED_TRACK,
  or ACTIVE_LATERAL while not within one lane; never when the ego is stopped or hit from behind, ACTIVE_REAR).
  None without a collision, and when the simulator reported one that no frame's boxes show (undecided).
- `drivable_area_compliance`: every corner of the ego box stayed within 0.3 m of the drivable area
  (nuPlan's max_violation_threshold), at every step: the row field of nuPlan's metric of that name is this
  episode flag (kept from before the registry; the score uses nuPlan's own rule).
- `progress_m` (nuPlan `ego_progress_along_expert_route`, without an expert): distance driven along the
  current lane's direction [m] (the ego's heading where it has no current lane).
- `min_ttc_s`: the smallest of nuPlan's per-frame time to collision (simeval/metric/time_to_collision.py:
  constant-velocity boxes, tracks ahead or, off a single lane, beside; 0 at an at-fault collision); None when no
  frame has one within its 2.9 s horizon.
- `mean_speed_mps`, `length_s`, `steps`, `distance_m`; `ood_speed_share`, the share of steps outside the
  predictor's training speeds.
- replay only: `distance_to_log_m`, the mean distance from the ego to where the logged ego was at the same
  time [m] (a distance to the path alone would not see an ego that lags behind or stands still).
Summary: the collision rate with its 95 % Wilson interval, the means of the rest (every metric's where it is not
None), and the share of episodes where each multiplier cut the score (`<name>_failed`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Iterable, Sequence

import numpy as np

from simeval.errors import UserError
from simeval.metric import (EpisodeTrace, Metric, Multiplier, PendingFrame, TraceFrame, WorldMap, build_frames,
                            metrics_for, role_of, scene_frame, scene_world_map, score_episode, trace_from_frames)
from simeval.metric.frames import scene_corner_drivable_distances_m
from simeval.metric.no_at_fault_collisions import ego_collisions
from simeval.metric.time_to_collision import time_to_collision_per_frame
from simeval.metric.trace import DRIVABLE_AREA_MAX_VIOLATION_M
from simeval.report import format_table
from simeval.scene import Scene

OFFROAD_TOLERANCE_M = DRIVABLE_AREA_MAX_VIOLATION_M  # [m] nuPlan drivable_area_compliance max_violation_threshold
# [m] how far the ego moves between two samples of a Scene's map for the trace (a Scene's map reaches 40 m around
# the ego: samples 20 m apart overlap, and cost a drivable-area union each, not one per 0.1 s step)
MAP_SAMPLE_M = 20.0


def is_offroad(scene: Scene, tolerance_m: float = OFFROAD_TOLERANCE_M) -> bool:
    """True when a corner of the ego box lies more than `tolerance_m` outside the drivable area (or there is none)."""
    return bool(np.any(scene_corner_drivable_distances_m(scene) > tolerance_m))


# ---------------------------------------------------------------- per-episode metrics


@dataclass(frozen=True)
class EpisodeMetrics:
    """Closed-loop metrics of one episode (see the module docstring for the definitions).

    collision:                 the simulator reported a collision of the ego.
    at_fault_collision:        one of the ego's collisions is at fault by nuPlan's rule (None: no collision, or one
                               that no frame's boxes show).
    drivable_area_compliance:  the ego box stayed in the drivable area at every step.
    progress_m:                [m] driven along the current lane's direction.
    mean_speed_mps:            [m/s] over the episode's steps.
    min_ttc_s:                 [s] smallest nuPlan time to collision over the frames (None: none within 2.9 s).
    time_to_first_collision_s: [s] from the start to the first collision (None: no collision).
    length_s:                  [s] simulated duration; steps: policy steps.
    distance_to_log_m:         [m] mean distance to the logged ego at the same time (nuScenes replay; None elsewhere).
    distance_m:                [m] path length driven by the ego (for rates per 1000 km).
    score:                     nuPlan's closed-loop score of the episode in [0, 1] (simeval.metric; None without steps).
    metrics:                   every metric's value by name (`simeval.metric`: nuPlan's multipliers and weighted
                               metrics, plugins', --metric's; None where undefined: progress without an expert, all
                               of them without a step); in the row each is a field of its own (`row`).
    ood_speed_share:           share of steps whose speed lies outside the predictor's training speeds (1st-99th
                               percentile, from its checkpoint; None when unknown).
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
    distance_m: float = 0.0
    score: float | None = None
    metrics: dict[str, float | None] = field(default_factory=dict)
    ood_speed_share: float | None = None

    def row(self) -> dict[str, Any]:
        """The JSON-ready fields of the episode's row: the episode's own, each metric's in the place of `metrics`
        (one whose name is a field of its own, drivable_area_compliance, is that field)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.name == "metrics":
                out.update((k, v) for k, v in self.metrics.items() if k not in EPISODE_FIELDS)
            else:
                out[f.name] = getattr(self, f.name)
        return out


EPISODE_FIELDS = frozenset(f.name for f in fields(EpisodeMetrics)) - {"metrics"}
# the names a metric of the registry keeps for itself: nuPlan's drivable_area_compliance is the episode's own field
SHARED_FIELDS = frozenset({"drivable_area_compliance"})
# what else a row or a summary holds (simeval.app's episode headers, `summarize`'s own statistics)
RESERVED_NAMES = EPISODE_FIELDS | {
    "policy", "env", "action", "seed", "select", "agents", "token", "scene", "error", "override_share",
    "episodes", "errors", "collision_rate", "collision_ci95", "at_fault_rate", "undecided_faults", "score_ci95",
    "distance_km", "collisions_per_1000km", "at_fault_collisions_per_1000km"}


def episode_metrics(paths: Sequence[str] = ()) -> tuple[Metric, ...]:
    """The metrics of an episode: the registry's and the import paths' (`--metric`; `simeval.metric.metrics_for`);
    UserError when one's name is a field the row or the summary already has."""
    metrics = metrics_for(paths)
    for m in metrics:
        if m.name in RESERVED_NAMES - SHARED_FIELDS or m.name.endswith("_failed"):
            raise UserError(f"metric {m.name!r}: the name is taken by a field of the closed-loop rows or summaries; "
                            "give the metric another name")
    return metrics


class MetricsAccumulator:
    """Collects one episode's metrics from the state after each step: a `simeval.metric.TraceFrame`, a
    `simeval.metric.PendingFrame` (a simulator's raw state, built into its frame when first read: `frames`,
    `progress_m`, `distance_m`, `offroad`, `speeds` or `result` build every pending frame so far, in one pass), or a
    Scene (turned into its frame by `simeval.metric.scene_frame`: frames are the one input of the metrics).
    metrics: import paths `pkg.mod:factory` of metrics beyond the registry's (`--metric`)."""

    def __init__(self, dt_s: float, speed_range_mps: tuple[float, float] | None = None,
                 metrics: Sequence[str] = ()) -> None:
        self.dt_s = dt_s
        self.speed_range_mps = speed_range_mps  # the predictor's training speeds (ood_speed_share), None: unknown
        self.metric_paths = tuple(metrics)  # --metric import paths, resolved here (in the worker) by episode_metrics
        self.steps = 0
        self.collision = False
        self.first_collision_s: float | None = None
        self._offroad = False
        self._progress_m = 0.0
        self._speeds: list[float] = []
        self._distance_m = 0.0
        self._frames: list[TraceFrame] = []  # every frame built, for the metrics (simeval.metric)
        self._pending: list[tuple[PendingFrame, bool]] = []  # the frames after them, not built yet; a step's (speed)?
        # per frame, for the episode's trace file (simeval.traces): the simulator's collision verdict of the step
        # into the frame, the distance to the logged ego there (NaN: not measured, e.g. at reset or in highway-env)
        self.collided_per_frame: list[bool] = [False]
        self.log_distance_per_frame_m: list[float] = [math.nan]
        self.trace: EpisodeTrace | None = None  # the last `result`'s trace, what its metrics were computed on
        self.scored: tuple[Metric, ...] = ()  # and its metrics
        # the map the frames were measured against, world frame, for the trace's drawing: a Scene's every
        # MAP_SAMPLE_M and the last, or what a simulator that gives frames hands over (`add_map`)
        self.maps: list[WorldMap] = []
        self._map_at: np.ndarray | None = None  # where the last Scene's map was sampled
        self._last_scene: Scene | None = None  # the last Scene seen, while its map is not sampled

    def add_map(self, world_map: WorldMap) -> None:
        """The map (world frame) that frames given as TraceFrames are measured against, for the trace."""
        self.maps.append(world_map)

    def _sample_map(self, scene: Scene, frame: TraceFrame) -> None:
        if self._map_at is None or float(np.hypot(*(frame.ego_xy_m - self._map_at))) >= MAP_SAMPLE_M:
            self.maps.append(scene_world_map(scene))
            self._map_at, self._last_scene = frame.ego_xy_m, None
        else:
            self._last_scene = scene

    @property
    def frames(self) -> list[TraceFrame]:
        """Every frame so far, the reset's first (pending ones built now); not to be changed by the caller."""
        self._settle()
        return self._frames

    @property
    def progress_m(self) -> float:
        """[m] driven along the current lane's direction so far."""
        self._settle()
        return self._progress_m

    @property
    def distance_m(self) -> float:
        """[m] path length driven so far."""
        self._settle()
        return self._distance_m

    @property
    def offroad(self) -> bool:
        """A corner of the ego box left the drivable area by more than OFFROAD_TOLERANCE_M at a frame so far."""
        self._settle()
        return self._offroad

    @property
    def speeds(self) -> list[float]:
        """[m/s] the ego's speed after each step so far."""
        self._settle()
        return self._speeds

    def _add(self, state: Scene | TraceFrame | PendingFrame, after_step: bool) -> None:
        if isinstance(state, PendingFrame):
            self._pending.append((state, after_step))
            return
        self._settle()  # the frames in order: progress sums them one by one
        frame = state if isinstance(state, TraceFrame) else scene_frame(state)
        if not isinstance(state, TraceFrame):
            self._sample_map(state, frame)
        self._count(frame, after_step)

    def _count(self, frame: TraceFrame, after_step: bool) -> None:
        if self._frames:
            step = frame.ego_xy_m - self._frames[-1].ego_xy_m
            heading = frame.ego_yaw_rad if frame.current_lane_heading_rad is None else frame.current_lane_heading_rad
            self._progress_m += float(step @ (math.cos(heading), math.sin(heading)))
            self._distance_m += float(np.hypot(*step))
        self._offroad |= bool(np.any(frame.ego_corner_drivable_distance_m > OFFROAD_TOLERANCE_M))
        self._frames.append(frame)
        if after_step:
            self._speeds.append(frame.ego_speed_mps)

    def _settle(self) -> None:
        """Build the pending frames (one `build` call per run of them) and count them, in order."""
        if self._pending:
            pending, self._pending = self._pending, []
            for frame, (_, after_step) in zip(build_frames([p for p, _ in pending]), pending):
                self._count(frame, after_step)

    def start(self, state: Scene | TraceFrame | PendingFrame) -> None:
        """The state at reset (t = 0): the origin of progress."""
        self._add(state, after_step=False)

    def update(self, state: Scene | TraceFrame | PendingFrame, collided: bool, log_distance_m: float | None = None
               ) -> None:
        """The state after one policy step; `collided` is the simulator's verdict for that step,
        `log_distance_m` [m] the distance to the logged ego at that time (replay only)."""
        self.steps += 1
        self._add(state, after_step=True)
        self.collided_per_frame.append(bool(collided))
        self.log_distance_per_frame_m.append(math.nan if log_distance_m is None else float(log_distance_m))
        if collided and not self.collision:
            self.collision = True
            self.first_collision_s = round(self.steps * self.dt_s, 6)

    def result(self, expert_xy_m=None, speed_limit_mps=None) -> EpisodeMetrics:
        """The episode's metrics; every metric and the score from the frames seen (expert_xy_m: (M, 2) [m] world
        path of the expert for the progress metrics, None drops them; speed_limit_mps: (T,) per-frame limits or None)."""
        metrics = episode_metrics(self.metric_paths)
        values: dict[str, float | None] = {m.name: None for m in metrics}
        score, collisions, min_ttc = None, (), math.inf
        self.scored = metrics
        if self._last_scene is not None:  # the last frame's map too
            self.maps.append(scene_world_map(self._last_scene))
            self._last_scene = None
        self.trace = trace_from_frames(self.frames, self.dt_s, expert_xy_m, speed_limit_mps) if self.frames else None
        if len(self.frames) >= 2:
            trace = self.trace
            cls = score_episode(trace, metrics)
            values, score = cls.values, round(float(cls.score), 6)
            collisions, min_ttc = ego_collisions(trace), float(time_to_collision_per_frame(trace).min())
        measured = [d for d in self.log_distance_per_frame_m if not math.isnan(d)]  # the replay's steps
        ood = None
        if self.speed_range_mps is not None and self.speeds:
            lo, hi = self.speed_range_mps
            ood = round(float(np.mean([not (lo <= v <= hi) for v in self.speeds])), 6)
        return EpisodeMetrics(
            metrics={k: None if v is None else round(float(v), 6) for k, v in values.items()}, score=score,
            ood_speed_share=ood, distance_m=round(self.distance_m, 6),
            collision=self.collision,
            at_fault_collision=any(c.at_fault for c in collisions) if self.collision and collisions else None,
            drivable_area_compliance=not self.offroad, progress_m=round(self.progress_m, 6),
            mean_speed_mps=round(float(np.mean(self.speeds)), 6) if self.speeds else 0.0,
            min_ttc_s=None if math.isinf(min_ttc) else round(float(min_ttc), 6),
            time_to_first_collision_s=self.first_collision_s, length_s=round(self.steps * self.dt_s, 6),
            steps=self.steps,
            distance_to_log_m=round(float(np.mean(measured)), 6) if measured else None,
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


SUMMARY_MEANS = ("ood_speed_share", "drivable_area_compliance", "progress_m", "mean_speed_mps", "min_ttc_s",
                 "time_to_first_collision_s", "length_s", "distance_to_log_m")  # the episode fields averaged


def summarize(rows: Iterable[dict], metrics: Sequence[str] = ()) -> dict[str, Any]:
    """Summary of episode rows (dicts with EpisodeMetrics fields; rows with an `error` are counted apart).

    collision_rate with collision_ci95 (Wilson); at_fault_rate = episodes with an at-fault collision /
    episodes (undecided_faults counts the collisions whose fault could not be decided); the mean of each
    other field and of every metric (the registry's and the `metrics` import paths', `episode_metrics`) over the
    episodes where it is defined; `<name>_failed`, the share of episodes where a multiplier was below 1.
    """
    metric_list = episode_metrics(metrics)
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
    for key in SUMMARY_MEANS + tuple(m.name for m in metric_list if m.name not in SHARED_FIELDS):
        vals = [float(r[key]) for r in ok if r.get(key) is not None]
        out[key] = float(np.mean(vals)) if vals else float("nan")
    scores = [float(r["score"]) for r in ok if r.get("score") is not None]
    out["score"] = float(np.mean(scores)) if scores else float("nan")
    out["score_ci95"] = list(bootstrap_interval(scores))
    km = sum(float(r.get("distance_m") or 0.0) for r in ok) / 1000.0
    at_fault = sum(bool(r["at_fault_collision"]) for r in ok if r["collision"])
    out["distance_km"] = km
    out["collisions_per_1000km"] = 1000.0 * hits / km if km > 0 else float("nan")
    out["at_fault_collisions_per_1000km"] = 1000.0 * at_fault / km if km > 0 else float("nan")
    for key in (m.name for m in metric_list if isinstance(role_of(m), Multiplier) and m.name not in SHARED_FIELDS):
        vals = [float(r[key]) for r in ok if r.get(key) is not None]
        out[f"{key}_failed"] = float(np.mean([v < 1.0 for v in vals])) if vals else float("nan")
    return out


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0  # a fixed seed: the same rows always give the same interval


def bootstrap_interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean (seeded); (nan, nan) without values."""
    if not values:
        return float("nan"), float("nan")
    x = np.asarray(values, dtype=np.float64)
    idx = np.random.default_rng(BOOTSTRAP_SEED).integers(0, len(x), size=(BOOTSTRAP_RESAMPLES, len(x)))
    means = x[idx].mean(axis=1)
    lo, hi = np.percentile(means, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


SUMMARY_HEADERS = ["Policy", "Episodes", "Score", "95% CI", "Collision", "95% CI", "At fault", "Coll/1000km",
                   "In drivable", "Progress", "TTC ok", "Comfort", "Speed [m/s]", "Length [s]"]


def summary_row(name: str, s: dict[str, Any], with_log: bool = False) -> list[Any]:
    """One row of the closed-loop table for `format_table` (rates in %; Progress: nuPlan's progress ratio to the
    expert; TTC ok / Comfort: the share of episodes nuPlan's TTC-within-bound / comfort metric passed)."""
    lo, hi = s["collision_ci95"]
    slo, shi = s.get("score_ci95", (float("nan"), float("nan")))
    score_ci = "N/A" if math.isnan(slo) else f"{slo:.2f}-{shi:.2f}"
    row = [name, f"{s['episodes']}" + (f" (+{s['errors']} err)" if s["errors"] else ""),
           s.get("score", float("nan")), score_ci,
           100 * s["collision_rate"], f"{100 * lo:.0f}-{100 * hi:.0f}%", 100 * s["at_fault_rate"],
           s.get("collisions_per_1000km", float("nan")), 100 * s["drivable_area_compliance"],
           s.get("ego_progress_along_expert_route", float("nan")), 100 * s.get("time_to_collision_within_bound", float("nan")),
           100 * s.get("ego_is_comfortable", float("nan")), s["mean_speed_mps"], s["length_s"]]
    if with_log:
        row.append(s["distance_to_log_m"])
    return row


def summary_table(summaries: dict[str, dict[str, Any]], title: str | None = None, with_log: bool = False) -> str:
    """The closed-loop table: one row per policy."""
    headers = SUMMARY_HEADERS + (["To log [m]"] if with_log else [])
    return format_table(headers, [summary_row(k, v, with_log) for k, v in summaries.items()], title=title)


def row_label(policy: str, select: str | None) -> str:
    """A row's name in tables: `policy` for idm and argmax rows, `policy[select]` otherwise (`joint[safe]`)."""
    return policy if select in (None, "argmax") else f"{policy}[{select}]"


def rows_by_key(rows: Iterable[dict[str, Any]], key: str) -> dict[str, list[dict[str, Any]]]:
    """Rows grouped by the value of `key`, groups sorted: a string puts a row in that group, a list of strings in
    each of them (a replay row's `scenario_types`), an empty list in none; rows without the key are left out."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        value = row.get(key)
        for group in ([value] if isinstance(value, str) else value or []):
            groups.setdefault(group, []).append(row)
    return {g: groups[g] for g in sorted(groups)}


def summarize_by_group(rows: Iterable[dict[str, Any]], labels: Sequence[str], key: str, metrics: Sequence[str] = ()
                       ) -> dict[str, dict[str, dict[str, Any]]]:
    """summarize_by_label of each group of `rows_by_key(rows, key)`: {group: {label: summary}}; {} when no row
    has the key."""
    return {g: summarize_by_label(mine, labels, metrics) for g, mine in rows_by_key(rows, key).items()}


GROUP_HEADERS = ["Policy", "Episodes", "Score", "95% CI"]


def group_table(by_group: dict[str, dict[str, dict[str, Any]]], what: str, title: str | None = None) -> str:
    """The table of `summarize_by_group`: one row per group and policy (episodes, mean score, its interval)."""
    rows = []
    for group, summaries in by_group.items():
        for label, s in summaries.items():
            if s["episodes"] or s["errors"]:
                lo, hi = s.get("score_ci95", (float("nan"), float("nan")))
                rows.append([group, label, s["episodes"], s["score"],
                             "N/A" if math.isnan(lo) else f"{lo:.2f}-{hi:.2f}"])
    return format_table([what] + GROUP_HEADERS, rows, title=title, left_columns=2)


def summarize_by_label(rows: Iterable[dict[str, Any]], labels: Sequence[str], metrics: Sequence[str] = ()
                       ) -> dict[str, dict[str, Any]]:
    """summarize() per table row label (`row_label`), in `labels` order, rows sorted by seed (and replay token) so
    the result does not depend on file order; `safe` rows add `override_share`, the mean share of replanning steps where it did
    not take the arg-max mode."""
    rows = list(rows)
    out = {}
    for label in labels:
        mine = sorted((r for r in rows if row_label(r["policy"], r.get("select")) == label),
                      key=lambda r: (r["seed"], r.get("token") or ""))
        out[label] = summarize(mine, metrics)
        shares = [r["override_share"] for r in mine if not r.get("error") and r.get("override_share") is not None]
        if any("override_share" in r for r in mine):
            out[label]["override_share"] = sum(shares) / len(shares) if shares else float("nan")
    return out
