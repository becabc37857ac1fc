"""Per-step traces of closed-loop episodes: one `.npz` file per episode row, its schema, `save_trace` and `load_trace`.

A run of `simeval highway` / `simeval replay` writes one trace per episode row under `--out/traces/`; the row's
`trace` field is its path relative to `--out`. Load one with `load_trace(path) -> Trace`: a frozen mapping of
numpy arrays, the fields of `TRACE_FIELDS` (names, shapes, units; docs/traces.md lists them too).

The trace is written from what the metrics computed on (`simeval.closed_loop.MetricsAccumulator`: its
`simeval.metric.EpisodeTrace`, nuPlan's collisions and per-frame time to collision, the comfort signals): one
place per fact, so the poses a report draws are the poses that were scored. Arrays have one of a few lengths:
T steps (the reset frame first, then one per 0.1 s step), R replans, C collisions, and for the drawing (optional
fields: older files lack them) B road users' boxes over all steps, the map's lane points and drivable-area
vertices: the metrics' own boxes and the map the accumulator saw (MetricsAccumulator.maps), kept within
DRAWING_RADIUS_M of the ego's path, as float32.

Format: numpy's `.npz` (a zip of `.npy` arrays, compressed): no dependency beyond numpy, arrays of different
lengths side by side in one file, and loading without pickle (`allow_pickle=False`: strings are numpy unicode
arrays). `save_trace` writes the zip itself with fixed entry times and order, so the same episode gives the same
bytes on every backend and worker count (`numpy.savez` stamps each entry with the clock).
"""
from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import shapely

from simeval.birdseye import MAX_MODES
from simeval.errors import UserError
from simeval.geometry import box_corners
from simeval.metric import Metric, Multiplier, role_of, trace_from_frames
from simeval.metric.comfort import MIN_COMFORT_FRAMES, comfort_signals
from simeval.metric.no_at_fault_collisions import ego_collisions
from simeval.metric.time_to_collision import time_to_collision_per_frame
from simeval.metric.trace import EpisodeTrace, TraceFrame, WorldMap
from simeval.metric.tracks import TrackRows
from simeval.storage import json_text, replacing
from simeval.tracking import prediction_times_s

TRACE_FORMAT_VERSION = 1  # the `format_version` of the files this module writes
TRACE_SUFFIX = ".npz"
MULTIPLIER_SAMPLE_STEPS = 5  # a multiplier without its own `running`: computed every 5 steps (0.5 s) and at the end
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # every zip entry's time: the same bytes whenever the file is written
TRACE_TOP_MODES = MAX_MODES  # the most probable modes whose paths a trace keeps per replan: what a bird's-eye view shows
DRAWING_RADIUS_M = 80.0  # [m] the map and the road users' boxes are kept this close to the ego's path (to its box at that step)
MAP_SIMPLIFY_M = 0.05  # [m] the map's lines and rings are simplified to this tolerance (straight stretches: 2 points)
DRAWING_DTYPE = np.float32  # the drawing's coordinates (cm over kilometres): half the bytes of float64

# name -> (shape, dtype kind, unit and meaning); shapes: T steps, R replans, K modes, N plan knots, C collisions,
# M multipliers, E expert points, J top modes, B boxes, U tracks, Q lane pieces, W lane points, G rings, V ring
# vertices; () a scalar. Optional fields are marked so.
TRACE_FIELDS: dict[str, tuple[str, str, str]] = {
    "format_version": ("()", "int", "the file format's version (TRACE_FORMAT_VERSION)"),
    "header_json": ("()", "str", "the episode row's identity (policy, env, action, seed, select, agents, token) as JSON"),
    "dt_s": ("()", "float", "[s] time between steps"),
    "ego_length_m": ("()", "float", "[m] ego box length"),
    "ego_width_m": ("()", "float", "[m] ego box width"),
    # ---- per step (T: the reset frame, then one frame after each step)
    "time_s": ("(T,)", "float", "[s] time since the reset"),
    "ego_xy_m": ("(T, 2)", "float", "[m] ego box centre, world frame (the poses the metrics scored)"),
    "ego_yaw_rad": ("(T,)", "float", "[rad] ego heading, counter-clockwise from world +x"),
    "ego_speed_mps": ("(T,)", "float", "[m/s] signed speed of the centre along the heading"),
    "ego_accel_mps2": ("(T,)", "float", "[m/s^2] longitudinal acceleration of the centre"),
    "ego_yaw_rate_radps": ("(T,)", "float", "[rad/s] yaw rate, counter-clockwise positive"),
    "ego_jerk_mps3": ("(T,)", "float", "[m/s^3] jerk as ego_is_comfortable checks it (nuPlan's ego_jerk, smoothed); "
                      "NaN for episodes under 4 frames"),
    "ego_lon_jerk_mps3": ("(T,)", "float", "[m/s^3] longitudinal jerk as ego_is_comfortable checks it (ego_lon_jerk)"),
    "ego_lane_token": ("(T,)", "str", "token of the lane containing the ego centre, '' when off every lane"),
    "ego_within_one_lane": ("(T,)", "bool", "the ego box lies in one lane (or a lane and its successor)"),
    "ego_corner_drivable_distance_m": ("(T, 4)", "float", "[m] distance of each ego corner (FL, RL, RR, FR) to the "
                                       "drivable area: 0 inside, inf without one"),
    "speed_limit_mps": ("(T,)", "float", "[m/s] speed limit, NaN where there is none"),
    "collided": ("(T,)", "bool", "the simulator reported an ego collision in the step into this frame"),
    "nearest_token": ("(T,)", "str", "the other road user nearest the ego box, '' when there is none"),
    "nearest_category": ("(T,)", "str", "its nuScenes category, '' when there is none"),
    "nearest_distance_m": ("(T,)", "float", "[m] gap between its box and the ego box (0: touching), inf: none"),
    "ttc_s": ("(T,)", "float", "[s] nuPlan's time to collision (time_to_collision_within_bound), inf: none in 2.9 s"),
    "lateral_error_m": ("(T,)", "float", "[m] ego's lateral error to the plan at that step, left positive; NaN "
                        "without a plan (idm, log-exact, the last frame)"),
    "heading_error_rad": ("(T,)", "float", "[rad] ego's heading error to the plan at that step; NaN as above"),
    "distance_to_log_m": ("(T,)", "float", "[m] distance to the logged ego at the same time, NaN at reset; "
                          "optional: replay only"),
    # ---- the expert of the progress metrics
    "expert_xy_m": ("(E, 2)", "float", "[m] the expert's path (the logged ego; highway-env's IDM from the same "
                    "seed); optional"),
    # ---- per replan (R)
    "replan_step": ("(R,)", "int", "the step index (into the T arrays) at which the plan was made"),
    "replan_time_s": ("(R,)", "float", "[s] its time"),
    "plan_xy_m": ("(R, N, 2)", "float", "[m] the plan's knots, world frame: the ego's position, then the chosen "
                  "trajectory's 12 points at 0.5 .. 6 s (NaN: a point the plan's join skips, "
                  "simeval.tracking.join_knot)"),
    "plan_t_s": ("(N,)", "float", "[s] the knots' times since the replan"),
    "replan_mode": ("(R,)", "int", "the chosen mode (index into mode_probabilities), -1 for `expected` (a mean)"),
    "replan_argmax_mode": ("(R,)", "int", "the most probable mode"),
    "mode_probabilities": ("(R, K)", "float", "the predictor's probability of each mode (NaN-padded)"),
    "top_mode_index": ("(R, J)", "int", "the J <= 5 most probable modes at each replan, most probable first (index "
                       "into mode_probabilities), -1 padding; optional: policies that follow a predictor's plans"),
    "top_mode_xy_m": ("(R, J, 12, 2)", "float", "[m] their trajectories at 0.5 .. 6 s, world frame (float32), NaN "
                      "padding; optional as above"),
    # ---- every road user's box at every step (B boxes, U tracks): the metrics' own table (TrackRows)
    "track_step": ("(B,)", "int", "the step index of each box (ascending)"),
    "track_id": ("(B,)", "int", "its track (index into track_tokens)"),
    "track_xy_m": ("(B, 2)", "float", "[m] box centre, world frame (float32)"),
    "track_yaw_rad": ("(B,)", "float", "[rad] box heading (float32)"),
    "track_size_m": ("(B, 2)", "float", "[m] box length (along the heading) and width (float32)"),
    "track_tokens": ("(U,)", "str", "each track's token"),
    "track_categories": ("(U,)", "str", "each track's nuScenes category"),
    # ---- the map the metrics measured against (lanes, drivable area), near the ego's path
    "map_lane_tokens": ("(Q,)", "str", "the lane of each piece of centreline (one lane can have several pieces)"),
    "map_lane_starts": ("(Q,)", "int", "index of each piece's first point in map_lane_xy_m"),
    "map_lane_xy_m": ("(W, 2)", "float", "[m] the pieces' points in driving order, one after the other, world "
                      "frame (float32)"),
    "map_drivable_ring_starts": ("(G,)", "int", "index of each ring's first vertex in map_drivable_xy_m"),
    "map_drivable_xy_m": ("(V, 2)", "float", "[m] the drivable area's rings (outlines and holes: fill them with the "
                          "even-odd rule), world frame (float32)"),
    # ---- per collision (C): nuPlan's first contact with each track
    "collision_step": ("(C,)", "int", "the step index of the first contact"),
    "collision_token": ("(C,)", "str", "the track's token"),
    "collision_category": ("(C,)", "str", "its nuScenes category"),
    "collision_group": ("(C,)", "str", "vru, vehicle or object"),
    "collision_kind": ("(C,)", "str", "STOPPED_EGO, STOPPED_TRACK, ACTIVE_REAR, ACTIVE_FRONT or ACTIVE_LATERAL"),
    "collision_at_fault": ("(C,)", "bool", "nuPlan's fault rule"),
    # ---- the multipliers' running state (M multipliers)
    "multiplier_names": ("(M,)", "str", "the score's multipliers (metrics of role Multiplier), in score order"),
    "multiplier_values": ("(T, M)", "float", "each multiplier on the episode up to that step (against the whole "
                          "expert path), NaN where undefined; the last step's is the row's value"),
}
# fields of later writers: files without them stay loadable (the drawing's fields came after format 1's first files)
DRAWING_FIELDS = ("top_mode_index", "top_mode_xy_m", "track_step", "track_id", "track_xy_m", "track_yaw_rad",
                  "track_size_m", "track_tokens", "track_categories", "map_lane_tokens", "map_lane_starts",
                  "map_lane_xy_m", "map_drivable_ring_starts", "map_drivable_xy_m")
OPTIONAL_FIELDS = frozenset({"distance_to_log_m", "expert_xy_m", *DRAWING_FIELDS})
_KINDS = {"int": "iu", "float": "f", "str": "U", "bool": "b"}


@dataclass(frozen=True)
class Replan:
    """One replanning step of a plan-following policy (simeval.app.policy.PredictorPolicy).

    step: the step index (the act's, = the frame's); plan_xy_m: (N, 2) [m] the plan's world-frame knots at 0, 0.5 ..
    6 s (the ego position first; NaN where the plan's join skips a point); mode: the chosen mode (-1: a mean of
    modes); argmax_mode: the most probable; probabilities: (K,) of each mode; top_modes: (J,) the J <= TRACE_TOP_MODES most probable modes, most probable first, and
    top_modes_xy_m: (J, 12, 2) [m] their trajectories, world frame.
    """

    step: int
    plan_xy_m: np.ndarray
    mode: int
    argmax_mode: int
    probabilities: np.ndarray
    top_modes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    top_modes_xy_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 12, 2)))


class Trace(Mapping[str, np.ndarray]):
    """A loaded trace: read-only numpy arrays by the names of `TRACE_FIELDS` (`trace["ego_xy_m"]` or
    `trace.ego_xy_m`); scalars are 0-d arrays (`float(trace.dt_s)`), `header` the row identity as a dict.
    Two traces are equal when every array is (NaN equal to NaN)."""

    def __init__(self, arrays: Mapping[str, Any]) -> None:
        data = {}
        for name, value in arrays.items():
            arr = np.array(value)
            arr.setflags(write=False)
            data[name] = arr
        object.__setattr__(self, "_arrays", data)

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._arrays)

    def __len__(self) -> int:
        return len(self._arrays)

    def __getattr__(self, name: str) -> np.ndarray:
        arrays = self.__dict__.get("_arrays", {})  # absent while unpickling
        if name not in arrays:
            raise AttributeError(name)
        return arrays[name]

    def __reduce__(self):
        return Trace, (dict(self._arrays),)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("a Trace is read-only")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Trace) or set(self) != set(other):
            return False
        return all(a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
                   for a, b in ((self[k], other[k]) for k in self))

    __hash__ = None  # type: ignore[assignment]

    @property
    def steps(self) -> int:
        """T: the number of frames (steps + 1, the reset first)."""
        return len(self.time_s)

    @property
    def header(self) -> dict[str, Any]:
        return json.loads(str(self.header_json))


# ---------------------------------------------------------------- building

def _nearest(trace: EpisodeTrace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: (token, category, box gap [m]) of the track nearest the ego box ('', '', inf without tracks)."""
    t = len(trace)
    tokens, categories, gaps = np.full(t, "", dtype=object), np.full(t, "", dtype=object), np.full(t, np.inf)
    rows = TrackRows.of(trace)  # the metrics' own table of the tracks (computed once per trace)
    if len(rows.tokens):
        ego = shapely.polygons(box_corners(trace.ego_xy_m, trace.ego_yaw_rad, trace.ego_length_m, trace.ego_width_m))
        dist = shapely.distance(ego[rows.frame], rows.polygons)  # (N,)
        order = np.lexsort((dist, rows.frame))  # by frame, nearest first
        first = order[np.r_[True, rows.frame[order][1:] != rows.frame[order][:-1]]]
        frames = rows.frame[first]
        gaps[frames] = dist[first]
        tokens[frames] = [rows.tokens[r] for r in first]
        categories[frames] = [rows.categories[r] for r in first]
    return tokens.astype(str), categories.astype(str), gaps


def running_multipliers(frames: Sequence[TraceFrame], trace: EpisodeTrace, metrics: Sequence[Metric],
                        every: int = MULTIPLIER_SAMPLE_STEPS) -> tuple[list[str], np.ndarray]:
    """The multipliers' running state: (names (M,), values (T, M)), each multiplier of `metrics` (role Multiplier)
    on the episode's first k + 1 frames at each frame k, against the whole expert path, NaN where undefined; the
    last frame's is the metric on the whole episode (`trace`, stacked from `frames`). A metric's own `running`
    (simeval.metric.base.ScoredMetric: nuPlan's multipliers) gives every frame; any other multiplier is computed
    on the first k + 1 frames at every `every`-th frame and the last (NaN between: each costs a whole metric)."""
    multipliers = [m for m in metrics if isinstance(role_of(m), Multiplier)]
    t = len(trace)
    values = np.full((t, len(multipliers)), np.nan)
    samples = sorted({*range(every, t, every), t - 1} - {0}) if t >= 2 else []
    for j, m in enumerate(multipliers):
        running = getattr(m, "running", None)
        if running is not None:
            values[:, j] = np.asarray(running(trace), dtype=np.float64)
            continue
        for k in samples:
            prefix = trace_from_frames(frames[:k + 1], trace.dt_s, trace.expert_xy_m,
                                       None if trace.speed_limit_mps is None else trace.speed_limit_mps[:k + 1])
            v = m.compute(prefix)
            values[k, j] = np.nan if v is None else float(v)
    return [m.name for m in multipliers], values


def build_trace(header: Mapping[str, Any], accumulator, replans: Sequence[Replan] = (),
                errors_to_plan: Sequence[tuple[float, float]] = ()) -> Trace:
    """The Trace of a finished episode from its `simeval.closed_loop.MetricsAccumulator` after `result()` (its
    trace, frames, per-frame collisions and log distances, its metrics) and, for a plan-following policy, its
    Replans and per-step (lateral, heading) errors to the plan; header: the row's identity."""
    trace: EpisodeTrace = accumulator.trace
    if trace is None:
        raise ValueError("build_trace: the accumulator has no result yet")
    t = len(trace)
    fields: dict[str, Any] = {
        "format_version": TRACE_FORMAT_VERSION, "header_json": json_text(dict(header)), "dt_s": trace.dt_s,
        "ego_length_m": trace.ego_length_m, "ego_width_m": trace.ego_width_m,
        "time_s": np.arange(t) * trace.dt_s, "ego_xy_m": trace.ego_xy_m, "ego_yaw_rad": trace.ego_yaw_rad,
        "ego_speed_mps": trace.ego_speed_mps, "ego_accel_mps2": trace.ego_accel_mps2,
        "ego_yaw_rate_radps": trace.ego_yaw_rate_radps,
    }
    comfort = comfort_signals(trace) if t >= MIN_COMFORT_FRAMES else {}
    fields["ego_jerk_mps3"] = comfort.get("ego_jerk", np.full(t, np.nan))
    fields["ego_lon_jerk_mps3"] = comfort.get("ego_lon_jerk", np.full(t, np.nan))
    fields["ego_lane_token"] = np.array(["" if k is None else k for k in trace.ego_lane_tokens], dtype=str)
    fields["ego_within_one_lane"] = trace.ego_within_one_lane
    fields["ego_corner_drivable_distance_m"] = trace.ego_corner_drivable_distance_m
    fields["speed_limit_mps"] = np.full(t, np.nan) if trace.speed_limit_mps is None else trace.speed_limit_mps
    fields["collided"] = np.array(accumulator.collided_per_frame, dtype=bool)
    fields["nearest_token"], fields["nearest_category"], fields["nearest_distance_m"] = _nearest(trace)
    fields["ttc_s"] = time_to_collision_per_frame(trace)
    errors = np.full((t, 2), np.nan)
    if len(errors_to_plan):
        errors[:len(errors_to_plan)] = np.asarray(errors_to_plan, dtype=np.float64)[:t]
    fields["lateral_error_m"], fields["heading_error_rad"] = errors[:, 0], errors[:, 1]
    log = np.array(accumulator.log_distance_per_frame_m, dtype=np.float64)
    if np.isfinite(log).any():
        fields["distance_to_log_m"] = log
    if trace.expert_xy_m is not None:
        fields["expert_xy_m"] = trace.expert_xy_m
    fields.update(_replan_fields(replans, trace.dt_s))
    fields.update(_track_fields(trace))
    fields.update(_map_fields(getattr(accumulator, "maps", ()), trace))
    collisions = ego_collisions(trace)
    fields["collision_step"] = np.array([c.frame for c in collisions], dtype=np.int64)
    for name in ("token", "category", "group", "kind"):
        fields[f"collision_{name}"] = np.array([getattr(c, name) for c in collisions], dtype=str)
    fields["collision_at_fault"] = np.array([c.at_fault for c in collisions], dtype=bool)
    names, values = running_multipliers(accumulator.frames, trace, accumulator.scored)
    fields["multiplier_names"] = np.array(names, dtype=str)
    fields["multiplier_values"] = values
    for name in ("collision_token", "collision_category", "collision_group", "collision_kind", "multiplier_names"):
        fields[name] = fields[name].astype(str) if len(fields[name]) else np.zeros(0, dtype="<U1")
    return Trace(fields)


def _replan_fields(replans: Sequence[Replan], dt_s: float) -> dict[str, np.ndarray]:
    r = len(replans)
    n = max((len(p.plan_xy_m) for p in replans), default=0)
    k = max((len(p.probabilities) for p in replans), default=0)
    plans, probs = np.full((r, n, 2), np.nan), np.full((r, k), np.nan)
    for i, p in enumerate(replans):
        plans[i, :len(p.plan_xy_m)] = p.plan_xy_m
        probs[i, :len(p.probabilities)] = p.probabilities
    return {"replan_step": np.array([p.step for p in replans], dtype=np.int64),
            "replan_time_s": np.array([p.step * dt_s for p in replans], dtype=np.float64),
            "plan_xy_m": plans, "plan_t_s": np.concatenate([[0.0], prediction_times_s(max(0, n - 1))]) if n else np.zeros(0),
            "replan_mode": np.array([p.mode for p in replans], dtype=np.int64),
            "replan_argmax_mode": np.array([p.argmax_mode for p in replans], dtype=np.int64),
            "mode_probabilities": probs, **_top_mode_fields(replans)}


def _top_mode_fields(replans: Sequence[Replan]) -> dict[str, np.ndarray]:
    """top_mode_index (R, J) and top_mode_xy_m (R, J, 12, 2) float32; {} where no replan has modes (idm, old callers)."""
    j = max((len(p.top_modes) for p in replans), default=0)
    if not j:
        return {}
    points = max(np.shape(p.top_modes_xy_m)[1] for p in replans if len(p.top_modes))
    index, xy = np.full((len(replans), j), -1, dtype=np.int64), np.full((len(replans), j, points, 2), np.nan)
    for i, p in enumerate(replans):
        index[i, :len(p.top_modes)] = p.top_modes
        xy[i, :len(p.top_modes)] = p.top_modes_xy_m
    return {"top_mode_index": index, "top_mode_xy_m": xy.astype(DRAWING_DTYPE)}


def _ego_polygons(trace: EpisodeTrace) -> np.ndarray:
    """(T,) the ego's box at each frame as shapely polygons."""
    return shapely.polygons(box_corners(trace.ego_xy_m, trace.ego_yaw_rad, trace.ego_length_m, trace.ego_width_m))


def _track_fields(trace: EpisodeTrace) -> dict[str, np.ndarray]:
    """Every road user's box at every frame within DRAWING_RADIUS_M of the ego's box: the rows of the metrics' own
    table of the tracks (TrackRows: the boxes drawn are the boxes scored), coordinates as float32."""
    rows = TrackRows.of(trace)
    keep = np.zeros(len(rows.tokens), dtype=bool)
    if len(rows.tokens):
        keep = shapely.distance(_ego_polygons(trace)[rows.frame], rows.polygons) <= DRAWING_RADIUS_M
    kept = np.flatnonzero(keep)
    tokens = [rows.tokens[r] for r in kept]
    ids = {tok: k for k, tok in enumerate(dict.fromkeys(tokens))}
    categories = {}
    for r in kept:
        categories.setdefault(rows.tokens[r], rows.categories[r])
    return {"track_step": rows.frame[kept].astype(np.int64), "track_id": np.array([ids[t] for t in tokens], dtype=np.int64),
            "track_xy_m": rows.xy_m[kept].astype(DRAWING_DTYPE).reshape(-1, 2),
            "track_yaw_rad": rows.yaw_rad[kept].astype(DRAWING_DTYPE),
            "track_size_m": np.stack([rows.length_m[kept], rows.width_m[kept]], axis=-1).astype(DRAWING_DTYPE).reshape(-1, 2),
            "track_tokens": _strings(list(ids)), "track_categories": _strings(list(categories.values()))}


def _strings(values: Sequence[str]) -> np.ndarray:
    return np.array(values, dtype=str) if len(values) else np.zeros(0, dtype="<U1")


def _flat(pieces: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(start index of each piece (P,), the pieces' points one after the other (N, 2) float32)."""
    starts = np.cumsum([0] + [len(p) for p in pieces])[:-1].astype(np.int64)
    xy = np.concatenate(pieces).astype(DRAWING_DTYPE) if pieces else np.zeros((0, 2), dtype=DRAWING_DTYPE)
    return starts, xy


def drawing_region(trace: EpisodeTrace):
    """The part of the world a trace draws: within DRAWING_RADIUS_M of the ego's path (a shapely polygon)."""
    path = shapely.simplify(shapely.LineString(trace.ego_xy_m) if len(trace) >= 2 else shapely.Point(trace.ego_xy_m[0]),
                            MAP_SIMPLIFY_M)
    return shapely.buffer(path, DRAWING_RADIUS_M + max(trace.ego_length_m, trace.ego_width_m), quad_segs=4)


def _map_fields(maps: Sequence[WorldMap], trace: EpisodeTrace) -> dict[str, np.ndarray]:
    """The maps the episode's frames were measured against (the accumulator's samples, merged: a lane by its token
    once, the drivable areas' union), clipped to the drawing region and simplified; {} without a map."""
    if not maps:
        return {}
    region = drawing_region(trace)
    lanes: dict[str, np.ndarray] = {}
    for m in maps:
        for tok, xy in m.lanes:
            lanes.setdefault(tok, xy)
    tokens, pieces = [], []
    for tok, xy in lanes.items():
        clipped = shapely.intersection(shapely.simplify(shapely.LineString(xy), MAP_SIMPLIFY_M), region)
        for part in shapely.get_parts(clipped):
            if isinstance(part, shapely.LineString) and len(part.coords) >= 2:
                tokens.append(tok)
                pieces.append(shapely.get_coordinates(part))
    areas = [m.drivable for m in maps if m.drivable is not None]
    rings = []
    if areas:
        area = shapely.intersection(shapely.simplify(shapely.union_all(areas), MAP_SIMPLIFY_M), region)
        for poly in shapely.get_parts(area):
            if isinstance(poly, shapely.Polygon) and not poly.is_empty:
                rings += [shapely.get_coordinates(r)[:-1] for r in (poly.exterior, *poly.interiors)]
    lane_starts, lane_xy = _flat(pieces)
    ring_starts, ring_xy = _flat(rings)
    return {"map_lane_tokens": _strings(tokens), "map_lane_starts": lane_starts, "map_lane_xy_m": lane_xy,
            "map_drivable_ring_starts": ring_starts, "map_drivable_xy_m": ring_xy}


# ---------------------------------------------------------------- the file

def trace_bytes(trace: Trace) -> bytes:
    """The trace as `.npz` bytes: one compressed `.npy` entry per field in TRACE_FIELDS order, fixed entry times."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in [n for n in TRACE_FIELDS if n in trace] + sorted(set(trace) - set(TRACE_FIELDS)):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            array = io.BytesIO()
            np.lib.format.write_array(array, trace[name], allow_pickle=False)
            zf.writestr(info, array.getvalue())
    return buffer.getvalue()


def save_trace(path: str | Path, trace: Trace) -> Path:
    """Write `trace` to `path` (.npz) atomically (simeval.storage.replacing); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = trace_bytes(trace)
    with replacing(path) as tmp:
        tmp.write_bytes(data)
    return path


def load_trace(path: str | Path) -> Trace:
    """The episode trace in the `.npz` file at `path` (a row's `trace` field, relative to the run's --out).

    UserError, one line naming the file, when it is missing, not a trace, damaged, or lacks a field.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except FileNotFoundError:
        raise UserError(f"{path}: no such trace file") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise UserError(f"{path}: not a readable simeval trace (damaged? {type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    problem = _check(arrays)
    if problem:
        raise UserError(f"{path}: not a simeval trace of format {TRACE_FORMAT_VERSION} ({problem})")
    return Trace(arrays)


def _check(arrays: Mapping[str, np.ndarray]) -> str | None:
    """Why `arrays` are not a trace (None: they are one)."""
    version = arrays.get("format_version")
    if version is None or version.shape != () or version.dtype.kind not in "iu":
        return "no format_version"
    if int(version) != TRACE_FORMAT_VERSION:
        return f"format_version {int(version)}"
    t = None
    for name, (shape, kind, _) in TRACE_FIELDS.items():
        if name not in arrays:
            if name in OPTIONAL_FIELDS:
                continue
            return f"no field {name}"
        arr = arrays[name]
        dims = [d.strip() for d in shape.strip("()").split(",") if d.strip()]
        if arr.ndim != len(dims) or arr.dtype.kind not in _KINDS[kind] and arr.size:
            return f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected {shape} of {kind}"
        if dims and dims[0] == "T":
            t = len(arr) if t is None else t
            if len(arr) != t:
                return f"{name} has {len(arr)} steps, time_s {t}"
    return None
