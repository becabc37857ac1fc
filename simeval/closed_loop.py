"""Closed-loop metrics: per-episode metrics from the Scenes an episode passes through, and their summaries.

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

import math
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon

from simeval.geometry import agent_to_world, box_corners, box_polygon, drivable_geometry
from simeval.nuplan import DRIVABLE_AREA_MAX_VIOLATION_M, METRIC_WEIGHTS, MULTIPLIER_METRICS, episode_trace, score_episode
from simeval.report import format_table
from simeval.scene import Pose, Scene

# nuPlan's metrics as EpisodeMetrics fields (drivable_area_compliance is simeval's own field of the same rule)
NUPLAN_FIELDS = tuple(m for m in MULTIPLIER_METRICS + tuple(METRIC_WEIGHTS) if m != "drivable_area_compliance")
NUPLAN_MULTIPLIER_FIELDS = tuple(m for m in MULTIPLIER_METRICS if m != "drivable_area_compliance")
OFFROAD_TOLERANCE_M = DRIVABLE_AREA_MAX_VIOLATION_M  # [m] nuPlan drivable_area_compliance max_violation_threshold
STOPPED_MPS = 0.1  # [m/s] below this the ego is stopped and cannot be at fault


# ---------------------------------------------------------------- geometry of boxes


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


def is_offroad(scene: Scene, tolerance_m: float = OFFROAD_TOLERANCE_M) -> bool:
    """True when a corner of the ego box lies more than `tolerance_m` outside the drivable area."""
    area = drivable_geometry(scene.map)
    if area is None or area.is_empty:
        return True
    corners = shapely.points(box_corners((0.0, 0.0), math.pi / 2, scene.target.length_m, scene.target.width_m))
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
    j = min(int(np.argmin((pts**2).sum(1))) + 1, len(pts) - 1)
    d = pts[j] - pts[j - 1]  # agent frame
    n = float(np.hypot(*d))
    if n < 1e-9:
        return heading
    return agent_to_world(d / n, Pose(0.0, 0.0, yaw))  # a direction: rotate only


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
    distance_m:                [m] path length driven by the ego (for rates per 1000 km).
    score:                     nuPlan's closed-loop score of the episode in [0, 1] (simeval.nuplan; None without frames).
    no_ego_at_fault_collisions, driving_direction_compliance, ego_is_making_progress: nuPlan's multipliers;
    ego_progress_along_expert_route, time_to_collision_within_bound, speed_limit_compliance, ego_is_comfortable:
                               its weighted metrics (None where undefined: progress without an expert).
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
    no_ego_at_fault_collisions: float | None = None
    driving_direction_compliance: float | None = None
    ego_is_making_progress: float | None = None
    ego_progress_along_expert_route: float | None = None
    time_to_collision_within_bound: float | None = None
    speed_limit_compliance: float | None = None
    ego_is_comfortable: float | None = None
    ood_speed_share: float | None = None


class MetricsAccumulator:
    """Collects one episode's metrics from the Scene seen after each step."""

    def __init__(self, dt_s: float, speed_range_mps: tuple[float, float] | None = None) -> None:
        self.dt_s = dt_s
        self.speed_range_mps = speed_range_mps  # the predictor's training speeds (ood_speed_share), None: unknown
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
        self.distance_m = 0.0
        self.scenes: list[Scene] = []  # every frame, for nuPlan's metrics (simeval.nuplan)

    def start(self, scene: Scene) -> None:
        """The scene at reset (t = 0): the origin of progress."""
        self.scenes.append(scene)
        self._prev_xy = np.array([scene.pose.x_m, scene.pose.y_m])
        self.offroad |= is_offroad(scene)
        self.min_ttc = min(self.min_ttc, time_to_collision_s(scene))

    def update(self, scene: Scene, collided: bool, log_distance_m: float | None = None) -> None:
        """The scene after one policy step; `collided` is the simulator's verdict for that step,
        `log_distance_m` [m] the distance to the logged ego at that time (replay only)."""
        self.steps += 1
        self.scenes.append(scene)
        xy = np.array([scene.pose.x_m, scene.pose.y_m])
        if self._prev_xy is not None:
            self.progress_m += float((xy - self._prev_xy) @ _lane_direction_world(scene))
            self.distance_m += float(np.hypot(*(xy - self._prev_xy)))
        self._prev_xy = xy
        self.speeds.append(float(scene.target.speed_mps))
        self.offroad |= is_offroad(scene)
        self.min_ttc = min(self.min_ttc, time_to_collision_s(scene))
        if log_distance_m is not None:
            self.log_distances.append(float(log_distance_m))
        if collided and not self.collision:
            self.collision = True
            self.first_collision_s = round(self.steps * self.dt_s, 6)
            hits = colliding_agents(scene, margin_m=0.5)
            if not hits and scene.agents:
                # the simulator may already have pushed the boxes apart: take the nearest agent within 2 m
                d = [ego_box(scene).distance(b) for b in agent_boxes(scene)]
                hits = [int(np.argmin(d))] if min(d) < 2.0 else []
            self.at_fault = at_fault(scene, hits[0] if hits else None)

    def result(self, expert_xy_m=None, speed_limit_mps=None) -> EpisodeMetrics:
        """The episode's metrics; nuPlan's score from the Scenes seen (expert_xy_m: (M, 2) [m] world path of the
        expert for the progress metrics, None drops them; speed_limit_mps: (T,) per-frame limits or None)."""
        cls = score_episode(episode_trace(self.scenes, self.dt_s), expert_xy_m, speed_limit_mps) if len(self.scenes) >= 2 else None
        nuplan = {m.name: (None if m.score is None else round(float(m.score), 6)) for m in (cls.metrics if cls else ())
                  if m is not None and m.name in NUPLAN_FIELDS}
        ood = None
        if self.speed_range_mps is not None and self.speeds:
            lo, hi = self.speed_range_mps
            ood = round(float(np.mean([not (lo <= v <= hi) for v in self.speeds])), 6)
        return EpisodeMetrics(**nuplan, score=None if cls is None else round(float(cls.score), 6), ood_speed_share=ood,
                              distance_m=round(self.distance_m, 6),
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


SUMMARY_MEANS = ("ood_speed_share", "drivable_area_compliance", "progress_m", "mean_speed_mps", "min_ttc_s",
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
    scores = [float(r["score"]) for r in ok if r.get("score") is not None]
    out["score"] = float(np.mean(scores)) if scores else float("nan")
    out["score_ci95"] = list(bootstrap_interval(scores))
    km = sum(float(r.get("distance_m") or 0.0) for r in ok) / 1000.0
    at_fault = sum(bool(r["at_fault_collision"]) for r in ok if r["collision"])
    out["distance_km"] = km
    out["collisions_per_1000km"] = 1000.0 * hits / km if km > 0 else float("nan")
    out["at_fault_collisions_per_1000km"] = 1000.0 * at_fault / km if km > 0 else float("nan")
    for key in NUPLAN_MULTIPLIER_FIELDS:  # the share of episodes where a multiplier cut the score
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
                   "In drivable", "Progress [m]", "Speed [m/s]", "Min TTC [s]", "Length [s]"]


def summary_row(name: str, s: dict[str, Any], with_log: bool = False) -> list[Any]:
    """One row of the closed-loop table for `format_table` (rates in %)."""
    lo, hi = s["collision_ci95"]
    slo, shi = s.get("score_ci95", (float("nan"), float("nan")))
    score_ci = "N/A" if math.isnan(slo) else f"{slo:.2f}-{shi:.2f}"
    row = [name, f"{s['episodes']}" + (f" (+{s['errors']} err)" if s["errors"] else ""),
           s.get("score", float("nan")), score_ci,
           100 * s["collision_rate"], f"{100 * lo:.0f}-{100 * hi:.0f}%", 100 * s["at_fault_rate"],
           s.get("collisions_per_1000km", float("nan")), 100 * s["drivable_area_compliance"], s["progress_m"], s["mean_speed_mps"], s["min_ttc_s"], s["length_s"]]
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


def summarize_by_label(rows: Iterable[dict[str, Any]], labels: Sequence[str]) -> dict[str, dict[str, Any]]:
    """summarize() per table row label (`row_label`), in `labels` order, rows sorted by seed so the result does
    not depend on file order; `safe` rows add `override_share`, the mean share of replanning steps where it did
    not take the arg-max mode."""
    rows = list(rows)
    out = {}
    for label in labels:
        mine = sorted((r for r in rows if row_label(r["policy"], r.get("select")) == label), key=lambda r: r["seed"])
        out[label] = summarize(mine)
        shares = [r["override_share"] for r in mine if not r.get("error") and r.get("override_share") is not None]
        if any("override_share" in r for r in mine):
            out[label]["override_share"] = sum(shares) / len(shares) if shares else float("nan")
    return out
