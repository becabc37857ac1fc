"""The input of every closed-loop metric: `EpisodeTrace`, one episode in the world frame, built from `TraceFrame`s.

A simulator gives one `TraceFrame` per step (`scenarios.highway.SceneTracker.frame`; or a `PendingFrame`, built
later with the episode's others), or `simeval.metric.frames` makes it from a Scene; `trace_from_frames` stacks
them, with the episode's context (the expert's path, the speed limits), into the `EpisodeTrace` a
`simeval.metric.Metric` computes on. `per_trace` lets metrics share a costly
computation (the collisions, the time to collision, the progress): it runs once per trace.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Sequence, TypeVar

import numpy as np

from simeval.scene import all_finite, check_shape

# drivable_area_compliance: SM/high_level/drivable_area_compliance_statistics.yaml (SM: see simeval/metric/__init__.py);
# shared: the drivable-area metric, the collisions' fault rule and the closed-loop off-road flag read it
DRIVABLE_AREA_MAX_VIOLATION_M = 0.3  # [m] max_violation_threshold


def _array(name: str, value, shape: tuple[int | None, ...], dtype=np.float64, finite: bool = True) -> np.ndarray:
    arr = np.array(value, dtype=dtype)
    check_shape(name, arr, shape)
    if finite and dtype is np.float64 and not all_finite(arr):
        raise ValueError(f"{name}: contains a non-finite value")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class TrackBoxes:
    """The tracked objects (every road user but the ego) at one frame, world frame.

    tokens:       (K,) id of each track, stable over the episode.
    categories:   (K,) nuScenes category names ("vehicle.car", "movable_object.trafficcone", ...).
    xy_m:         (K, 2) [m] box centres.
    yaw_rad:      (K,) [rad] headings, counter-clockwise from world +x.
    length_m, width_m: (K,) [m] box sizes (length along the heading).
    velocity_mps: (K, 2) [m/s] velocity vectors.
    """

    tokens: tuple[str, ...] = ()
    categories: tuple[str, ...] = ()
    xy_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    yaw_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    length_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    width_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        k = self._check_names()
        for name, shape in (("xy_m", (k, 2)), ("yaw_rad", (k,)), ("length_m", (k,)), ("width_m", (k,)),
                            ("velocity_mps", (k, 2))):
            object.__setattr__(self, name, _array(f"TrackBoxes.{name}", getattr(self, name), shape))

    @classmethod
    def of_checked_arrays(cls, tokens: Sequence, categories: Sequence, xy_m: np.ndarray, yaw_rad: np.ndarray,
                          length_m: np.ndarray, width_m: np.ndarray, velocity_mps: np.ndarray) -> TrackBoxes:
        """TrackBoxes of float64 arrays that the caller built in the fields' shapes from arrays it has checked
        finite (a simulator's road users at every 0.1 s step, its state checked as one stacked array): the names'
        checks as in the constructor, the arrays kept (made read-only) instead of copied and checked one by one."""
        boxes = object.__new__(cls)
        for name, value in (("tokens", tokens), ("categories", categories), ("xy_m", xy_m), ("yaw_rad", yaw_rad),
                            ("length_m", length_m), ("width_m", width_m), ("velocity_mps", velocity_mps)):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(boxes, name, value)
        k = boxes._check_names()
        if not (xy_m.shape == velocity_mps.shape == (k, 2)
                and yaw_rad.shape == length_m.shape == width_m.shape == (k,)):
            raise ValueError(f"TrackBoxes.of_checked_arrays: expected shapes ({k}, 2) and ({k},), got xy_m "
                             f"{xy_m.shape}, yaw_rad {yaw_rad.shape}, length_m {length_m.shape}, width_m "
                             f"{width_m.shape}, velocity_mps {velocity_mps.shape}")
        return boxes

    def _check_names(self) -> int:
        """The track count K, once tokens and categories are K strings each, the tokens unique."""
        k = len(self.tokens)
        object.__setattr__(self, "tokens", tuple(str(t) for t in self.tokens))
        object.__setattr__(self, "categories", tuple(str(c) for c in self.categories))
        if len(self.categories) != k:
            raise ValueError(f"TrackBoxes.categories: expected {k} names, got {len(self.categories)}")
        if len(set(self.tokens)) != k:
            raise ValueError(f"TrackBoxes.tokens: tokens must be unique within a frame, got {self.tokens!r}")
        return k

    def __len__(self) -> int:
        return len(self.tokens)


@dataclass(frozen=True)
class EpisodeTrace:
    """One closed-loop episode, T >= 1 frames at a fixed step, in the world frame.

    dt_s:                [s] time between frames.
    ego_length_m, ego_width_m: [m] the ego box.
    ego_xy_m:            (T, 2) [m] ego box centre.
    ego_yaw_rad:         (T,) [rad] ego heading, counter-clockwise from world +x.
    ego_speed_mps:       (T,) [m/s] signed speed of the centre along the heading.
    ego_accel_mps2:      (T,) [m/s^2] longitudinal acceleration of the centre.
    ego_yaw_rate_radps:  (T,) [rad/s] yaw rate, counter-clockwise positive.
    tracks:              (T,) the other road users at each frame.
    ego_corner_drivable_distance_m: (T, 4) [m] distance of each ego box corner (front-left, rear-left,
                         rear-right, front-right) to the drivable area: 0 inside, inf when the map has none.
    ego_within_one_lane: (T,) bool, the ego box lies in one lane or in a lane and its successor (deviation 2 of
                         simeval/metric/__init__.py).
    ego_lane_tokens:     (T,) token of the lane containing the ego centre, None when off every lane.
    ego_lane_xy_m:       (T,) (N, 2) [m] that lane's centreline in driving order, None when off every lane.
    expert_xy_m:         (M, 2) [m] the expert's centre positions in time order over the same time span (the
                         logged ego's, or highway-env's IDM from the same seed), None without an expert.
    speed_limit_mps:     (T,) [m/s] the speed limit at each frame, NaN where there is none; None: no limits.
    """

    dt_s: float
    ego_length_m: float
    ego_width_m: float
    ego_xy_m: np.ndarray
    ego_yaw_rad: np.ndarray
    ego_speed_mps: np.ndarray
    ego_accel_mps2: np.ndarray
    ego_yaw_rate_radps: np.ndarray
    tracks: tuple[TrackBoxes, ...]
    ego_corner_drivable_distance_m: np.ndarray
    ego_within_one_lane: np.ndarray
    ego_lane_tokens: tuple[str | None, ...]
    ego_lane_xy_m: tuple[np.ndarray | None, ...]
    expert_xy_m: np.ndarray | None = None
    speed_limit_mps: np.ndarray | None = None
    _memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)  # per_trace's results

    def __post_init__(self) -> None:
        for name in ("dt_s", "ego_length_m", "ego_width_m"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"EpisodeTrace.{name}: expected a positive number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        xy = _array("EpisodeTrace.ego_xy_m", self.ego_xy_m, (None, 2))
        t = len(xy)
        if t < 1:
            raise ValueError("EpisodeTrace: an episode needs at least one frame")
        object.__setattr__(self, "ego_xy_m", xy)
        for name in ("ego_yaw_rad", "ego_speed_mps", "ego_accel_mps2", "ego_yaw_rate_radps"):
            object.__setattr__(self, name, _array(f"EpisodeTrace.{name}", getattr(self, name), (t,)))
        dist = _array("EpisodeTrace.ego_corner_drivable_distance_m", self.ego_corner_drivable_distance_m, (t, 4),
                      finite=False)
        if not (dist >= 0).all():  # NaN fails it too
            raise ValueError("EpisodeTrace.ego_corner_drivable_distance_m: expected distances >= 0 (inf allowed)")
        object.__setattr__(self, "ego_corner_drivable_distance_m", dist)
        object.__setattr__(self, "ego_within_one_lane", _array("EpisodeTrace.ego_within_one_lane",
                                                               self.ego_within_one_lane, (t,), dtype=bool))
        tracks = tuple(self.tracks)
        if len(tracks) != t or not all(isinstance(f, TrackBoxes) for f in tracks):
            raise ValueError(f"EpisodeTrace.tracks: expected {t} TrackBoxes, got {len(tracks)}")
        object.__setattr__(self, "tracks", tracks)
        tokens = tuple(None if k is None else str(k) for k in self.ego_lane_tokens)
        lanes = tuple(None if p is None else _array("EpisodeTrace.ego_lane_xy_m[i]", p, (None, 2))
                      for p in self.ego_lane_xy_m)
        if len(tokens) != t or len(lanes) != t:
            raise ValueError(f"EpisodeTrace.ego_lane_tokens / ego_lane_xy_m: expected {t} entries each")
        if any((k is None) != (p is None) or (p is not None and len(p) < 2) for k, p in zip(tokens, lanes)):
            raise ValueError("EpisodeTrace.ego_lane_xy_m: a lane token needs a centreline of >= 2 points, None none")
        object.__setattr__(self, "ego_lane_tokens", tokens)
        object.__setattr__(self, "ego_lane_xy_m", lanes)
        if self.expert_xy_m is not None:
            object.__setattr__(self, "expert_xy_m", _array("EpisodeTrace.expert_xy_m", self.expert_xy_m, (None, 2)))
        if self.speed_limit_mps is not None:
            limit = np.array([np.nan if x is None else x for x in np.asarray(self.speed_limit_mps, dtype=object).reshape(-1)],
                             dtype=np.float64)
            if limit.shape != (t,):
                raise ValueError(f"EpisodeTrace.speed_limit_mps: expected {t} limits (one per frame), got {limit.shape}")
            object.__setattr__(self, "speed_limit_mps", _array("EpisodeTrace.speed_limit_mps", limit, (t,), finite=False))

    def __len__(self) -> int:
        return len(self.ego_xy_m)

    @property
    def ego_corner_in_drivable(self) -> np.ndarray:
        """(T, 4) bool: the corner lies in the drivable area."""
        return self.ego_corner_drivable_distance_m <= 0.0

    @property
    def ego_corner_far_from_drivable(self) -> np.ndarray:
        """(T, 4) bool: the corner is at least DRIVABLE_AREA_MAX_VIOLATION_M outside the drivable area."""
        return self.ego_corner_drivable_distance_m >= DRIVABLE_AREA_MAX_VIOLATION_M


@dataclass(frozen=True)
class WorldMap:
    """The map an episode's metrics measured against (lane membership, drivable-area distances), world frame: what
    a report draws under the boxes, from the same geometry (`simeval.metric.scene_world_map` of a Scene, a
    simulator's own lanes: `scenarios.highway.SceneTracker.world_map`).

    lanes:    ((token, (N >= 2, 2) [m] centreline in driving order), ...).
    drivable: the drivable area as one shapely (Multi)Polygon, holes cut out; None where the map has none.
    """

    lanes: tuple[tuple[str, np.ndarray], ...] = ()
    drivable: object | None = None

    def __post_init__(self) -> None:
        lanes = tuple((str(tok), _array(f"WorldMap.lanes[{tok!r}]", xy, (None, 2))) for tok, xy in self.lanes)
        if any(len(xy) < 2 for _, xy in lanes):
            raise ValueError("WorldMap.lanes: a centreline needs >= 2 points")
        object.__setattr__(self, "lanes", lanes)


# ---------------------------------------------------------------- frames -> EpisodeTrace


@dataclass(frozen=True)
class TraceFrame:
    """One frame of an episode in the world frame: the ego's state and what nuPlan's metrics read around it.

    `simeval.metric.frames.scene_frame` builds it from a Scene; a simulator can build it straight from its own state,
    without a Scene (`scenarios.highway.SceneTracker.frame`). `trace_from_frames` stacks frames into an
    EpisodeTrace, whose docstring defines each quantity.

    ego_length_m, ego_width_m: [m] the ego box.
    ego_xy_m:            (2,) [m] ego box centre.
    ego_yaw_rad:         [rad] ego heading, counter-clockwise from world +x.
    ego_speed_mps:       [m/s] signed speed of the centre along the heading.
    ego_accel_mps2:      [m/s^2] longitudinal acceleration of the centre.
    ego_yaw_rate_radps:  [rad/s] yaw rate, counter-clockwise positive.
    tracks:              the other road users.
    ego_corner_drivable_distance_m: (4,) [m] distance of each ego box corner (front-left, rear-left, rear-right,
                         front-right) to the drivable area: 0 inside, inf when the map has none.
    ego_within_one_lane: the ego box lies in one lane or in a lane and its successor (deviation 2).
    ego_lane_token:      the lane containing the ego centre, None when off every lane.
    ego_lane_xy_m:       (N, 2) [m] that lane's centreline in driving order, None when off every lane.
    current_lane_heading_rad: [rad] heading of the source's current lane (a Scene's `current_lane`) at its point
                         nearest the ego (`lane_heading_rad`), None without one: not a nuPlan input, the direction
                         simeval's own progress metric (simeval.closed_loop) is measured along.
    """

    ego_length_m: float
    ego_width_m: float
    ego_xy_m: np.ndarray
    ego_yaw_rad: float
    ego_speed_mps: float
    ego_accel_mps2: float
    ego_yaw_rate_radps: float
    tracks: TrackBoxes
    ego_corner_drivable_distance_m: np.ndarray
    ego_within_one_lane: bool
    ego_lane_token: str | None
    ego_lane_xy_m: np.ndarray | None
    current_lane_heading_rad: float | None

    def __post_init__(self) -> None:
        for name in ("ego_length_m", "ego_width_m"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"TraceFrame.{name}: expected a positive number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        for name in ("ego_yaw_rad", "ego_speed_mps", "ego_accel_mps2", "ego_yaw_rate_radps"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"TraceFrame.{name}: expected a finite number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "ego_xy_m", _array("TraceFrame.ego_xy_m", self.ego_xy_m, (2,)))
        dist = _array("TraceFrame.ego_corner_drivable_distance_m", self.ego_corner_drivable_distance_m, (4,),
                      finite=False)
        if not (dist >= 0).all():  # NaN fails it too
            raise ValueError(f"TraceFrame.ego_corner_drivable_distance_m: expected distances >= 0 (inf allowed), "
                             f"got {dist.tolist()!r}")
        object.__setattr__(self, "ego_corner_drivable_distance_m", dist)
        if not isinstance(self.tracks, TrackBoxes):
            raise ValueError(f"TraceFrame.tracks: expected TrackBoxes, got {type(self.tracks).__name__}")
        object.__setattr__(self, "ego_within_one_lane", bool(self.ego_within_one_lane))
        if (self.ego_lane_token is None) != (self.ego_lane_xy_m is None):
            raise ValueError(f"TraceFrame.ego_lane_xy_m: a lane token needs a centreline and None none, got token "
                             f"{self.ego_lane_token!r}")
        if self.ego_lane_token is not None:
            object.__setattr__(self, "ego_lane_token", str(self.ego_lane_token))
            object.__setattr__(self, "ego_lane_xy_m", _array("TraceFrame.ego_lane_xy_m", self.ego_lane_xy_m, (None, 2)))
        if self.current_lane_heading_rad is not None:
            object.__setattr__(self, "current_lane_heading_rad", float(self.current_lane_heading_rad))

    @classmethod
    def many(cls, *, ego_length_m, ego_width_m, ego_xy_m, ego_yaw_rad, ego_speed_mps, ego_accel_mps2,
             ego_yaw_rate_radps, tracks: Sequence[TrackBoxes], ego_corner_drivable_distance_m, ego_within_one_lane,
             ego_lane_token: Sequence[str | None], ego_lane_xy_m: Sequence[np.ndarray | None],
             current_lane_heading_rad: Sequence[float | None]) -> list[TraceFrame]:
        """T TraceFrames from their fields stacked (a simulator's frames of an episode built in one pass): the
        floats (T,), ego_xy_m (T, 2) [m], ego_corner_drivable_distance_m (T, 4) [m], T-long sequences of the rest.
        Checked as arrays at once by the constructor's rules; where one fails, the frames are made one by one, so
        the error is the constructor's. Each frame's arrays are read-only rows of stacked copies."""
        given = dict(ego_length_m=ego_length_m, ego_width_m=ego_width_m, ego_xy_m=ego_xy_m, ego_yaw_rad=ego_yaw_rad,
                     ego_speed_mps=ego_speed_mps, ego_accel_mps2=ego_accel_mps2,
                     ego_yaw_rate_radps=ego_yaw_rate_radps, tracks=tracks,
                     ego_corner_drivable_distance_m=ego_corner_drivable_distance_m,
                     ego_within_one_lane=ego_within_one_lane, ego_lane_token=ego_lane_token,
                     ego_lane_xy_m=ego_lane_xy_m, current_lane_heading_rad=current_lane_heading_rad)
        t = len(tracks)
        if any(len(v) != t for v in given.values()):
            raise ValueError(f"TraceFrame.many: expected {t} entries of each field, got "
                             f"{ {k: len(v) for k, v in given.items()} }")
        floats = np.array([ego_length_m, ego_width_m, ego_yaw_rad, ego_speed_mps, ego_accel_mps2, ego_yaw_rate_radps],
                          dtype=np.float64).reshape(6, t)
        xy = np.array(ego_xy_m, dtype=np.float64).reshape(t, -1)
        dist = np.array(ego_corner_drivable_distance_m, dtype=np.float64).reshape(t, -1)
        lanes = [None if p is None else np.asarray(p, dtype=np.float64) for p in ego_lane_xy_m]
        held = [p for p in lanes if p is not None]
        stacked = np.concatenate(held) if held and all(p.ndim == 2 for p in held) else None  # every lane, one copy
        ok = (xy.shape == (t, 2) and dist.shape == (t, 4) and all_finite(floats) and bool((floats[:2] > 0).all())
              and all_finite(xy) and bool((dist >= 0).all()) and all(isinstance(f, TrackBoxes) for f in tracks)
              and all((k is None) == (p is None) for k, p in zip(ego_lane_token, lanes))
              and all(p.ndim == 2 and p.shape[1] == 2 for p in held) and (not held or all_finite(stacked)))
        if not ok:
            return [cls(**{name: value[k] for name, value in given.items()}) for k in range(t)]
        for arr in (xy, dist):
            arr.setflags(write=False)
        if held:
            stacked.setflags(write=False)
            pieces = iter(np.split(stacked, np.cumsum([len(p) for p in held])[:-1]))
            lanes = [None if p is None else next(pieces) for p in lanes]
        names = [f.name for f in fields(cls)]
        columns = [*floats[:2].tolist(), xy, *floats[2:].tolist(), tracks, dist,
                   [bool(w) for w in ego_within_one_lane], [None if k is None else str(k) for k in ego_lane_token],
                   lanes, [None if h is None else float(h) for h in current_lane_heading_rad]]
        out = []
        for values in zip(*columns):
            frame = object.__new__(cls)
            for name, value in zip(names, values):
                object.__setattr__(frame, name, value)
            out.append(frame)
        return out


@dataclass(frozen=True)
class PendingFrame:
    """A step's TraceFrame, not built yet: the simulator's raw state of that step, built when first read together
    with the episode's other pending frames (`simeval.closed_loop.MetricsAccumulator`; a simulator:
    `scenarios.highway.SceneTracker.observe_frame`), in one pass over them all instead of ~70 small calls per step.

    state: what the simulator copied at that step (the same frame whenever it is built).
    build: [state, ...] -> their TraceFrames in order: the same frames as built one by one; pending frames that
           share it (==) are built by one call.
    """

    state: Any
    build: Callable[[Sequence[Any]], list[TraceFrame]]


def build_frames(frames: Sequence[TraceFrame | PendingFrame]) -> list[TraceFrame]:
    """The TraceFrames of TraceFrames and PendingFrames in order: each run of pending frames of one `build` built by
    one call to it."""
    out: list[TraceFrame] = []
    k = 0
    while k < len(frames):
        f = frames[k]
        if not isinstance(f, PendingFrame):
            out.append(f)
            k += 1
            continue
        stop = k + 1
        while stop < len(frames) and isinstance(frames[stop], PendingFrame) and frames[stop].build == f.build:
            stop += 1
        built = f.build([p.state for p in frames[k:stop]])
        if len(built) != stop - k:
            raise ValueError(f"PendingFrame.build: expected {stop - k} frames, got {len(built)}")
        out.extend(built)
        k = stop
    return out


def trace_from_frames(frames: Sequence[TraceFrame], dt_s: float, expert_xy_m=None, speed_limit_mps=None
                      ) -> EpisodeTrace:
    """The EpisodeTrace of one TraceFrame per frame, dt_s [s] apart (the reset frame first); every frame must have
    the same ego box. expert_xy_m: (M, 2) [m] the expert's path, speed_limit_mps: (T,) [m/s] per-frame limits (None
    / NaN entries: none), as EpisodeTrace's fields."""
    frames = list(frames)
    if not frames:
        raise ValueError("trace_from_frames: an episode needs at least one frame")
    box = (frames[0].ego_length_m, frames[0].ego_width_m)
    for i, f in enumerate(frames):
        if (f.ego_length_m, f.ego_width_m) != box:
            raise ValueError(f"trace_from_frames: frame {i} has an ego box of {f.ego_length_m} x {f.ego_width_m} m, "
                             f"frame 0 one of {box[0]} x {box[1]} m")
    return EpisodeTrace(
        dt_s=dt_s, ego_length_m=box[0], ego_width_m=box[1], ego_xy_m=[f.ego_xy_m for f in frames],
        ego_yaw_rad=[f.ego_yaw_rad for f in frames], ego_speed_mps=[f.ego_speed_mps for f in frames],
        ego_accel_mps2=[f.ego_accel_mps2 for f in frames], ego_yaw_rate_radps=[f.ego_yaw_rate_radps for f in frames],
        tracks=tuple(f.tracks for f in frames),
        ego_corner_drivable_distance_m=[f.ego_corner_drivable_distance_m for f in frames],
        ego_within_one_lane=[f.ego_within_one_lane for f in frames],
        ego_lane_tokens=tuple(f.ego_lane_token for f in frames), ego_lane_xy_m=tuple(f.ego_lane_xy_m for f in frames),
        expert_xy_m=expert_xy_m, speed_limit_mps=speed_limit_mps)


T = TypeVar("T")


V = TypeVar("V")


def per_trace(compute: Callable[[V], T]) -> Callable[[V], T]:
    """`compute(trace)` computed once per trace and kept on it: metrics that share a computation (the collisions,
    the time to collision, the progress) call it freely. Any frozen value with a `_memo` dict field works the
    same (simeval.scenario_types' EpisodeLog). The result must not be changed by its callers."""
    @functools.wraps(compute)
    def once(trace: V) -> T:
        memo = trace._memo
        if compute not in memo:
            memo[compute] = compute(trace)
        return memo[compute]

    return once
