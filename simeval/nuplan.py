"""nuPlan's closed-loop score (CLS) of one episode, as plain functions of a world-frame `EpisodeTrace`.

The definitions and constants are nuPlan's as its code computes them (nuplan-devkit v1.2; see
docs/closed-loop.md for the deviations below and the direction each biases the score; constant comments use:
SM = `nuplan/planning/script/config/common/simulation_metric/`,
AG = `nuplan/planning/script/config/simulation/metric_aggregator/`,
EM = `nuplan/planning/metrics/evaluation_metrics/common/`).

Use: `trace = episode_trace(scenes, dt_s)` (one `simeval.scene.Scene` per frame, the reset scene first), or
`trace_from_frames(frames, dt_s)` from one `TraceFrame` per frame (what a simulator can give cheaply without
building Scenes; `episode_trace` is `scene_frame` on each Scene, then `trace_from_frames`), then
`score_episode(trace, expert_xy_m)` or the metric functions one by one, and `closed_loop_score(results)`:

    S = prod(multipliers) * (5 progress + 5 ttc + 4 speed + 2 comfort) / 16

multipliers: `no_ego_at_fault_collisions` {0, .5, 1}, `drivable_area_compliance` {0, 1},
`ego_is_making_progress` {0, 1}, `driving_direction_compliance` {0, .5, 1}; weighted:
`ego_progress_along_expert_route`, `time_to_collision_within_bound`, `speed_limit_compliance`,
`ego_is_comfortable`. A metric that is None is dropped from the product / from numerator and denominator.

Deviations simeval must make, each reducing to nuPlan's definition where simeval has the data:

1. No lane polygons (a Scene has lane centrelines only, no widths). A lane's polygon is its centreline buffered
   by LANE_HALF_WIDTH_M = 1.75 m (half nuScenes' typical 3.5 m lane) with flat ends, intersected with the
   drivable area when the scene has one (nuScenes lanes lie inside it). The lanes are the scene's current,
   outgoing and nearby lanes; pieces with the same token are one lane. For a 3.5 m lane this is the polygon.
2. Lane connectivity: a Scene only knows the current lane's successors, so "ego within one lane" (nuPlan's
   timestamps_in_common_or_connected_route_objs) is: all four box corners in one lane, or each corner in the
   current lane or in one same outgoing lane of it (nuPlan's corner-pair rule for a lane and its successor).
   A corner outside every lane means "not within one lane", as in nuPlan.
3. drivable_area_compliance: nuPlan's "corner in no lane / connector and not in DRIVABLE_AREA" is "corner not
   in the drivable area" (simeval's approximated lanes must not widen the road; nuScenes lanes lie inside the
   drivable area), and nuPlan's "< 0.3 m from the centre lane's polygon" exception is then implied by
   "< 0.3 m from the drivable area". A scene without a drivable area puts every corner at an undefined
   (inf) distance, which nuPlan counts as far.
4. No route roadblocks: the expert route is the expert's world-frame path polyline (its centre positions).
   Progress is the change of the arc-length projection onto it, the path extended straight by 50 m at both
   ends (nuPlan's roadblock baselines run on beyond the expert's first and last pose, so an ego that reverses
   from the start loses progress); each frame is projected onto the part of the path near the previous
   frame's projection (nuPlan searches forward along the route), so a path that passes near itself
   (roundabout, U-turn) does not make it jump. There is no "outside every roadblock, no
   progress" rule: a pose anywhere projects onto the path. The expert's own ratio is 1.
5. No INTERSECTION layer: the time-to-collision track selection's "ego in multiple lanes OR rear axle in an
   intersection" uses only "not within one lane".
6. nuScenes maps have no speed limits: speed_limit_compliance takes a per-frame limit from the caller; a
   missing (None / NaN) limit is no violation, as nuPlan treats a lane without a limit.
7. Reference point: simeval's ego state is the box centre (highway-env's bicycle pivots at half the length;
   there is no rear axle), so the speeds (stopped checks, TTC, speed limit), the heading, the ACTIVE_REAR /
   TTC angles (measured from the centre) and the comfort signals are the centre's. nuPlan's centre
   acceleration is x = a_rear,x + d w^2 + d alpha, y = a_rear,y with d = 1.461 m; its kinematic bicycle sets
   a_rear,y = 0, so nuPlan's simulated lateral acceleration is 0 (a quirk, not a definition). Here d = 0,
   x = the Scene's longitudinal acceleration and y = speed * yaw rate of the centre (the lateral acceleration
   the check is meant to bound); the jerk uses |(x, y)|.
8. Tracks: a Scene gives an agent's speed and heading, not a velocity vector: velocity = speed * heading.
   nuScenes categories map to nuPlan's groups: human.pedestrian.*, vehicle.bicycle, vehicle.motorcycle ->
   VRU (agents); other vehicle.* -> vehicle (agents); everything else (movable_object.*, static_object.*,
   animal, unknown) -> object, which nuPlan treats as static (speed 0, collisions STOPPED_TRACK). Putting
   motorcycles with the VRUs changes no score (both thresholds are 0). An agent without a token gets
   "_<index in scene.agents>" (sources should give tokens: first-collision-per-track needs them).
9. ego_is_comfortable is None (dropped) for an episode of fewer than 4 frames: nuPlan's Savitzky-Golay
   filters (polynomial order 3 for the yaw acceleration) cannot run on fewer samples.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np
import shapely
from scipy.signal import savgol_filter
from shapely.geometry import LineString, Point
from shapely.ops import substring

from simeval.geometry import agent_to_world, box_corners, drivable_geometry, yaw_agent_to_world
from simeval.scene import Lane, Scene

# ---------------------------------------------------------------- constants (nuPlan's configs)

LANE_HALF_WIDTH_M = 1.75  # [m] simeval's lane polygon: half nuScenes' typical 3.5 m lane (deviation 1)

# no_ego_at_fault_collisions: SM/high_level/no_ego_at_fault_collisions_statistics.yaml,
# EM/no_ego_at_fault_collisions.py, nuplan/planning/metrics/utils/collision_utils.py
STOPPED_SPEED_MPS = 0.05  # [m/s] collision_utils: ego / track "stopped" at or below this speed
ACTIVE_REAR_ANGLE_RAD = math.radians(150.0)  # collision_utils: track centre behind ego beyond this angle -> ACTIVE_REAR
COLLISION_GROUP_THRESHOLDS = {"vru": 0, "vehicle": 0, "object": 1}  # max_violation_threshold_{vru,vehicle,object}

# drivable_area_compliance: SM/high_level/drivable_area_compliance_statistics.yaml
DRIVABLE_AREA_MAX_VIOLATION_M = 0.3  # [m] max_violation_threshold

# driving_direction_compliance: SM/high_level/driving_direction_compliance_statistics.yaml
DIRECTION_COMPLIANCE_THRESHOLD_M = 2.0  # [m] driving_direction_compliance_threshold: below -> 1
DIRECTION_VIOLATION_THRESHOLD_M = 6.0  # [m] driving_direction_violation_threshold: below -> 0.5, else 0
DIRECTION_TIME_HORIZON_S = 1.0  # [s] time_horizon

# ego_progress_along_expert_route: SM/low_level/ego_progress_along_expert_route_statistics.yaml
PROGRESS_SCORE_THRESHOLD_M = 2.0  # [m] score_progress_threshold (the docs' 0.1 m is not the code's)
# ego_is_making_progress: SM/high_level/ego_is_making_progress_statistics.yaml
MIN_PROGRESS_RATIO = 0.2  # min_progress_threshold
PATH_EXTENSION_M = 50.0  # [m] simeval: the expert path runs on straight beyond its ends, as a lane does (deviation 4)
PROGRESS_WINDOW_M = 2.0  # [m] simeval: projection search margin beyond twice the per-frame step (deviation 4)

# time_to_collision_within_bound: SM/high_level/time_to_collision_within_bound_statistics.yaml,
# EM/time_to_collision_within_bound.py
TTC_STEP_S = 0.1  # [s] time_step_size
TTC_HORIZON_S = 3.0  # [s] time_horizon (checked at 0.1 .. 2.9 s: np.arange excludes it)
TTC_LEAST_MIN_S = 0.95  # [s] least_min_ttc: score 1 only if TTC > this at every frame
TTC_STOPPED_SPEED_MPS = 0.005  # [m/s] EM/time_to_collision_within_bound.py: stopped ego -> TTC inf
TTC_AHEAD_ANGLE_RAD = math.radians(30.0)  # EM/time_to_collision_within_bound.py: track "ahead" below this
TTC_BEHIND_ANGLE_RAD = math.radians(150.0)  # EM/time_to_collision_within_bound.py: track "behind" above this

# speed_limit_compliance: SM/high_level/speed_limit_compliance_statistics.yaml
MAX_OVERSPEED_MPS = 2.23  # [m/s] max_overspeed_value_threshold

# ego_is_comfortable: SM/high_level/ego_is_comfortable_statistics.yaml, SM/low_level/ego_*_statistics.yaml,
# nuplan/planning/metrics/utils/state_extractors.py
MIN_LON_ACCEL_MPS2 = -4.05  # [m/s^2] ego_lon_acceleration min_bound
MAX_LON_ACCEL_MPS2 = 2.40  # [m/s^2] ego_lon_acceleration max_bound
MAX_ABS_LAT_ACCEL_MPS2 = 4.89  # [m/s^2] ego_lat_acceleration max_bound
MAX_ABS_JERK_MPS3 = 8.37  # [m/s^3] ego_jerk max_bound
MAX_ABS_LON_JERK_MPS3 = 4.13  # [m/s^3] ego_lon_jerk max_bound
MAX_ABS_YAW_RATE_RADPS = 0.95  # [rad/s] ego_yaw_rate max_bound
MAX_ABS_YAW_ACCEL_RADPS2 = 1.93  # [rad/s^2] ego_yaw_acceleration max_bound
ACCEL_SG_WINDOW, ACCEL_SG_ORDER = 8, 2  # state_extractors.extract_ego_acceleration smoothing
JERK_SG_WINDOW, JERK_SG_ORDER = 15, 2  # state_extractors.extract_ego_jerk: approximate_derivatives, deriv 1
YAW_RATE_SG_WINDOW, YAW_RATE_SG_ORDER = 5, 2  # extract_ego_yaw_rate: approximate_derivatives default window 5
YAW_ACCEL_SG_WINDOW, YAW_ACCEL_SG_ORDER = 5, 3  # ego_yaw_acceleration: approximate_derivatives, deriv 2
SG_DECIMALS = 8  # state_extractors: extracted signals rounded to 8 decimals
MIN_COMFORT_FRAMES = YAW_ACCEL_SG_ORDER + 1  # fewer samples: the order-3 filter cannot run (deviation 9)

# the score: AG/closed_loop_{nonreactive,reactive}_agents_weighted_average.yaml
MULTIPLIER_METRICS = ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                      "driving_direction_compliance")  # multiple_metrics
METRIC_WEIGHTS = {"ego_progress_along_expert_route": 5.0, "time_to_collision_within_bound": 5.0,
                  "speed_limit_compliance": 4.0, "ego_is_comfortable": 2.0}  # metric_weights
DEFAULT_METRIC_WEIGHT = 1.0  # metric_weights.default

COLLISION_KINDS = ("STOPPED_EGO", "STOPPED_TRACK", "ACTIVE_REAR", "ACTIVE_FRONT", "ACTIVE_LATERAL")


# ---------------------------------------------------------------- input model


def _array(name: str, value, shape: tuple[int | None, ...], dtype=np.float64, finite: bool = True) -> np.ndarray:
    arr = np.array(value, dtype=dtype)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if finite and dtype is np.float64 and not np.all(np.isfinite(arr)):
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
        k = len(self.tokens)
        object.__setattr__(self, "tokens", tuple(str(t) for t in self.tokens))
        object.__setattr__(self, "categories", tuple(str(c) for c in self.categories))
        if len(self.categories) != k:
            raise ValueError(f"TrackBoxes.categories: expected {k} names, got {len(self.categories)}")
        if len(set(self.tokens)) != k:
            raise ValueError(f"TrackBoxes.tokens: tokens must be unique within a frame, got {self.tokens!r}")
        for name, shape in (("xy_m", (k, 2)), ("yaw_rad", (k,)), ("length_m", (k,)), ("width_m", (k,)),
                            ("velocity_mps", (k, 2))):
            object.__setattr__(self, name, _array(f"TrackBoxes.{name}", getattr(self, name), shape))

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
    ego_within_one_lane: (T,) bool, the ego box lies in one lane or in a lane and its successor (deviation 2).
    ego_lane_tokens:     (T,) token of the lane containing the ego centre, None when off every lane.
    ego_lane_xy_m:       (T,) (N, 2) [m] that lane's centreline in driving order, None when off every lane.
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
        if np.any(np.isnan(dist)) or np.any(dist < 0):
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


# ---------------------------------------------------------------- frames -> EpisodeTrace


@dataclass(frozen=True)
class TraceFrame:
    """One frame of an episode in the world frame: the ego's state and what nuPlan's metrics read around it.

    `scene_frame` builds it from a Scene; a simulator can build it straight from its own state, without a Scene
    (`scenarios.highway.SceneTracker.frame`). `trace_from_frames` stacks frames into an EpisodeTrace, whose
    docstring defines each quantity.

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
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"TraceFrame.{name}: expected a positive number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        for name in ("ego_yaw_rad", "ego_speed_mps", "ego_accel_mps2", "ego_yaw_rate_radps"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"TraceFrame.{name}: expected a finite number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "ego_xy_m", _array("TraceFrame.ego_xy_m", self.ego_xy_m, (2,)))
        dist = _array("TraceFrame.ego_corner_drivable_distance_m", self.ego_corner_drivable_distance_m, (4,),
                      finite=False)
        if np.any(np.isnan(dist)) or np.any(dist < 0):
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


def trace_from_frames(frames: Sequence[TraceFrame], dt_s: float) -> EpisodeTrace:
    """The EpisodeTrace of one TraceFrame per frame, dt_s [s] apart (the reset frame first); every frame must have
    the same ego box."""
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
        ego_lane_tokens=tuple(f.ego_lane_token for f in frames), ego_lane_xy_m=tuple(f.ego_lane_xy_m for f in frames))


def lane_heading_rad(lane_xy: np.ndarray, xy) -> float | None:
    """[rad] direction of a lane polyline (N >= 2, 2) at the point xy (2,), both in one frame: that of the segment
    from the lane's point nearest xy to the next one (the last segment at the last point); None when that segment
    has no length."""
    pts = np.asarray(lane_xy, dtype=np.float64)
    j = min(int(np.argmin(((pts - np.asarray(xy, dtype=np.float64)) ** 2).sum(1))) + 1, len(pts) - 1)
    d = pts[j] - pts[j - 1]
    return float(np.arctan2(d[1], d[0])) if float(np.hypot(*d)) >= 1e-9 else None


def scene_corner_drivable_distances_m(scene: Scene) -> np.ndarray:
    """(4,) [m] distance of each corner of the Scene's target box (front-left, rear-left, rear-right, front-right)
    to its map's drivable area: 0 inside, inf when the map has none (deviation 3)."""
    area = drivable_geometry(scene.map)
    if area is None:
        return np.full(4, np.inf)
    corners = box_corners((0.0, 0.0), math.pi / 2, scene.target.length_m, scene.target.width_m)  # agent frame
    return shapely.distance(shapely.points(corners), area)


def _lane_candidates(scene: Scene) -> list[tuple[str, Lane]]:
    """(token, lane) of the current, outgoing and nearby lanes, in that order."""
    lanes = ([scene.current_lane] if scene.current_lane is not None else []) + list(scene.outgoing_lanes) \
        + list(scene.nearby_lanes)
    return [(lane.token, lane) for lane in lanes]


def _frame_lanes(scene: Scene, corners: np.ndarray, corner_in_drivable: np.ndarray, has_drivable: bool
                 ) -> tuple[bool, Lane | None]:
    """(ego within one lane, the lane containing the ego centre or None) at one frame, agent frame."""
    reach = math.hypot(scene.target.length_m / 2, scene.target.width_m / 2) + LANE_HALF_WIDTH_M + 1e-6
    origin = Point(0.0, 0.0)
    corner_pts = shapely.points(corners)
    in_token: dict[str, np.ndarray] = {}
    containing: list[tuple[int, float, int, Lane]] = []  # (not the current lane, centreline distance, order, lane)
    current_tok = scene.current_lane.token if scene.current_lane is not None else None
    for k, (tok, lane) in enumerate(_lane_candidates(scene)):
        line = LineString(lane.points)
        d = line.distance(origin)
        if d > reach:
            continue
        poly = line.buffer(LANE_HALF_WIDTH_M, cap_style="flat")
        inside = shapely.intersects(poly, corner_pts)
        if has_drivable:
            inside = inside & corner_in_drivable
        in_token[tok] = in_token.get(tok, np.zeros(4, dtype=bool)) | inside
        if poly.intersects(origin):  # the current lane first, else the closest centreline
            containing.append((int(not (k == 0 and tok == current_tok)), float(d), k, lane))
    centre_lane = min(containing, key=lambda c: c[:3])[3] if containing else None
    within = any(bool(m.all()) for m in in_token.values())
    if not within and current_tok is not None and current_tok in in_token:
        for nxt in scene.outgoing_lanes:
            if nxt.token in in_token and bool((in_token[current_tok] | in_token[nxt.token]).all()):
                within = True
                break
    return within, centre_lane


def _track_tokens(scene: Scene) -> tuple[str, ...]:
    return tuple(a.token if a.token else f"_{k}" for k, a in enumerate(scene.agents))


def scene_frame(scene: Scene) -> TraceFrame:
    """The TraceFrame of a Scene (the ego = its target): its agents in the world frame (velocity = speed x
    heading, deviation 8), lanes and "within one lane" by deviations 1-2, drivable-area distances by deviation 3."""
    pose, tgt, agents = scene.pose, scene.target, scene.agents
    if agents:
        a_xy = agent_to_world(np.array([a.xy for a in agents]), pose)
        a_yaw = np.atleast_1d(yaw_agent_to_world(np.array([a.yaw_rad for a in agents]), pose))
        a_speed = np.array([a.speed_mps for a in agents])
        tracks = TrackBoxes(
            tokens=_track_tokens(scene), categories=tuple(a.category for a in agents), xy_m=a_xy, yaw_rad=a_yaw,
            length_m=[a.length_m for a in agents], width_m=[a.width_m for a in agents],
            velocity_mps=a_speed[:, None] * np.stack([np.cos(a_yaw), np.sin(a_yaw)], axis=1))
    else:
        tracks = TrackBoxes()
    dist = scene_corner_drivable_distances_m(scene)
    corners = box_corners((0.0, 0.0), math.pi / 2, tgt.length_m, tgt.width_m)  # agent frame
    within, lane = _frame_lanes(scene, corners, dist <= 0.0, has_drivable=bool(np.isfinite(dist).all()))
    current = scene.current_lane
    heading = None if current is None else lane_heading_rad(current.points, (0.0, 0.0))
    return TraceFrame(
        ego_length_m=tgt.length_m, ego_width_m=tgt.width_m, ego_xy_m=(pose.x_m, pose.y_m), ego_yaw_rad=pose.yaw_rad,
        ego_speed_mps=tgt.speed_mps, ego_accel_mps2=tgt.accel_mps2, ego_yaw_rate_radps=tgt.yaw_rate_radps,
        tracks=tracks, ego_corner_drivable_distance_m=dist, ego_within_one_lane=within,
        ego_lane_token=None if lane is None else lane.token,
        ego_lane_xy_m=None if lane is None else agent_to_world(lane.points, pose),
        current_lane_heading_rad=None if heading is None else float(yaw_agent_to_world(heading, pose)))


def episode_trace(scenes: Sequence[Scene], dt_s: float) -> EpisodeTrace:
    """The world-frame trace of an episode from one Scene per frame (the ego = each Scene's target), dt_s [s] apart:
    `trace_from_frames` of each Scene's `scene_frame`."""
    scenes = list(scenes)
    if not scenes:
        raise ValueError("episode_trace: an episode needs at least one Scene")
    return trace_from_frames([scene_frame(s) for s in scenes], dt_s)


# ---------------------------------------------------------------- results


@dataclass(frozen=True)
class MetricResult:
    """One metric of one episode (cf. waymax's MetricResult).

    name:  nuPlan's metric name.
    value: the measured statistic, in the unit the metric's docstring names.
    score: in [0, 1]; discrete ({0, 0.5, 1} or {0, 1}) for the multipliers.
    """

    name: str
    value: float
    score: float


@dataclass(frozen=True)
class Collision:
    """The first frame of the ego's contact with one track.

    frame: index into the trace; token, category: the track's; group: "vru" | "vehicle" | "object";
    kind: one of COLLISION_KINDS; at_fault: nuPlan's fault rule.
    """

    frame: int
    token: str
    category: str
    group: str
    kind: str
    at_fault: bool


@dataclass(frozen=True)
class CollisionsResult(MetricResult):
    """no_ego_at_fault_collisions; value: the number of at-fault collisions; collisions: every first contact."""

    collisions: tuple[Collision, ...] = ()


@dataclass(frozen=True)
class ProgressResult(MetricResult):
    """value = score = the progress ratio; ego_progress_m, expert_progress_m [m] along the expert path."""

    ego_progress_m: float = 0.0
    expert_progress_m: float = 0.0


@dataclass(frozen=True)
class ComfortResult(MetricResult):
    """ego_is_comfortable; value: the number of failed checks; failed_checks: their nuPlan names."""

    failed_checks: tuple[str, ...] = ()


@dataclass(frozen=True)
class ClosedLoopScore:
    """score: nuPlan's per-scenario CLS in [0, 1]; metrics: the results it was computed from (None = dropped)."""

    score: float
    metrics: tuple[MetricResult | None, ...]

    def metric(self, name: str) -> MetricResult | None:
        """The result named `name` (None when absent or dropped)."""
        return next((m for m in self.metrics if m is not None and m.name == name), None)


# ---------------------------------------------------------------- helpers


def collision_group(category: str) -> str:
    """nuPlan's collision group of a nuScenes category: "vru", "vehicle" or "object" (deviation 8)."""
    if category.startswith("human.pedestrian") or category in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "vru"
    if category.startswith("vehicle."):
        return "vehicle"
    return "object"


def _headings(yaw: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)


def _angles_to(ego_xy: np.ndarray, ego_yaw, xy: np.ndarray) -> np.ndarray:
    """(K,) [rad] angle between the ego heading and the vector ego centre -> each point xy (K, 2) (0 at the
    centre); ego_xy (2,) or (K, 2), ego_yaw () or (K,)."""
    rel = xy - ego_xy
    dist = np.linalg.norm(rel, axis=-1)
    cos = np.where(dist > 0, (rel * _headings(np.asarray(ego_yaw, dtype=np.float64))).sum(-1) / np.maximum(dist, 1e-12),
                   1.0)
    return np.arccos(np.clip(cos, -1.0, 1.0))


@dataclass(frozen=True)
class _TrackRows:
    """Every frame's tracks of a trace as one table, frame by frame (N rows: the tracks summed over the frames).

    frame: (N,) index of the row's frame; tokens, categories, groups: (N,) each; xy_m (N, 2), yaw_rad (N,) world
    frame; velocity_mps: (N, 2), static objects (group "object") at 0 as nuPlan treats them; corners_m: (N, 4, 2);
    polygons: (N,) the boxes.
    """

    frame: np.ndarray
    tokens: tuple[str, ...]
    categories: tuple[str, ...]
    groups: tuple[str, ...]
    xy_m: np.ndarray
    yaw_rad: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    velocity_mps: np.ndarray
    corners_m: np.ndarray
    polygons: np.ndarray

    @classmethod
    def of(cls, trace: EpisodeTrace) -> _TrackRows:
        frames = trace.tracks

        def cat(name: str) -> np.ndarray:
            return np.concatenate([getattr(f, name) for f in frames])

        tokens = tuple(t for f in frames for t in f.tokens)
        categories = tuple(c for f in frames for c in f.categories)
        groups = tuple(collision_group(c) for c in categories)
        xy, yaw, length, width = cat("xy_m"), cat("yaw_rad"), cat("length_m"), cat("width_m")
        static = np.array([g == "object" for g in groups], dtype=bool).reshape(-1, 1)
        corners = box_corners(xy, yaw, length, width)
        return cls(np.repeat(np.arange(len(frames)), [len(f) for f in frames]), tokens, categories, groups, xy, yaw,
                   length, width, np.where(static, 0.0, cat("velocity_mps")), corners,
                   shapely.polygons(corners) if len(tokens) else np.empty(0, dtype=object))


def _distinct_points(path_xy) -> np.ndarray:
    """(N, 2) the polyline's points without consecutive repeats (zero-length segments break projections)."""
    pts = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(pts):
        pts = pts[np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])]
    return pts


def _polyline(path_xy) -> LineString | None:
    """The polyline as a LineString without repeated points (None: fewer than two distinct points)."""
    pts = _distinct_points(path_xy)
    return LineString(pts) if len(pts) >= 2 else None


def _path_line(path_xy) -> LineString | None:
    """The path as a LineString extended straight by PATH_EXTENSION_M at both ends (None: a single point)."""
    pts = _distinct_points(path_xy)
    if len(pts) < 2:
        return None
    head, tail = pts[0] - pts[1], pts[-1] - pts[-2]
    head, tail = head / np.linalg.norm(head), tail / np.linalg.norm(tail)
    return LineString(np.concatenate([[pts[0] + PATH_EXTENSION_M * head], pts, [pts[-1] + PATH_EXTENSION_M * tail]]))


def _stations(line: LineString, xy: np.ndarray) -> np.ndarray:
    """(T,) [m] arc-length projection of each point onto `line` (from `_path_line`), searched only near the
    previous one: the first point within PROGRESS_WINDOW_M + its distance from the path's start, each next one
    within PROGRESS_WINDOW_M + 2 x its step of the previous projection (nuPlan follows the route forward)."""
    out = np.empty(len(xy))
    start = np.asarray(line.coords[1])
    s_prev, reach = PATH_EXTENSION_M, PROGRESS_WINDOW_M + float(np.linalg.norm(xy[0] - start))
    for i, p in enumerate(xy):
        if i:
            reach = PROGRESS_WINDOW_M + 2.0 * float(np.linalg.norm(p - xy[i - 1]))
        lo, hi = max(0.0, s_prev - reach), min(line.length, s_prev + reach)
        part = substring(line, lo, hi)
        s_prev = lo + part.project(Point(p)) if part.length > 0 else lo
        out[i] = s_prev
    return out


# ---------------------------------------------------------------- multipliers


def ego_collisions(trace: EpisodeTrace) -> tuple[Collision, ...]:
    """Every track's first frame of overlap with the ego box, classified as nuPlan's collision_utils does.

    STOPPED_EGO (ego |speed| <= 0.05 m/s), STOPPED_TRACK (static object or |velocity| <= 0.05), ACTIVE_REAR
    (track centre > 150 deg from the ego heading), ACTIVE_FRONT (the ego's front edge FL->FR meets the track
    box), ACTIVE_LATERAL; first match wins. At fault: ACTIVE_FRONT and STOPPED_TRACK, and ACTIVE_LATERAL when
    the ego is not within one lane or a corner is off the drivable area (>= 0.3 m out).
    """
    rows = _TrackRows.of(trace)
    if not len(rows.tokens):
        return ()
    ego_corners = box_corners(trace.ego_xy_m, trace.ego_yaw_rad, trace.ego_length_m, trace.ego_width_m)  # (T, 4, 2)
    overlap = shapely.intersects(shapely.polygons(ego_corners)[rows.frame], rows.polygons)  # (N,)
    far = trace.ego_corner_far_from_drivable.any(axis=1)
    seen: set[str] = set()
    out: list[Collision] = []
    for r in np.flatnonzero(overlap):  # frame by frame: the first overlap of each token
        tok, cat, group, i = rows.tokens[r], rows.categories[r], rows.groups[r], int(rows.frame[r])
        if tok in seen:
            continue
        seen.add(tok)
        if abs(trace.ego_speed_mps[i]) <= STOPPED_SPEED_MPS:
            kind = "STOPPED_EGO"
        elif group == "object" or float(np.linalg.norm(rows.velocity_mps[r])) <= STOPPED_SPEED_MPS:
            kind = "STOPPED_TRACK"
        elif _angles_to(trace.ego_xy_m[i], trace.ego_yaw_rad[i], rows.xy_m[r:r + 1])[0] > ACTIVE_REAR_ANGLE_RAD:
            kind = "ACTIVE_REAR"
        elif LineString([ego_corners[i, 0], ego_corners[i, 3]]).intersects(rows.polygons[r]):  # the front edge
            kind = "ACTIVE_FRONT"
        else:
            kind = "ACTIVE_LATERAL"
        fault = kind in ("ACTIVE_FRONT", "STOPPED_TRACK") or (
            kind == "ACTIVE_LATERAL" and (not trace.ego_within_one_lane[i] or bool(far[i])))
        out.append(Collision(i, tok, cat, group, kind, bool(fault)))
    return tuple(out)


def no_ego_at_fault_collisions(trace: EpisodeTrace, collisions: Sequence[Collision] | None = None) -> CollisionsResult:
    """nuPlan's no_ego_at_fault_collisions: prod_g max(0, 1 - n_g / (threshold_g + 1)) over the at-fault
    collisions n_g per group (thresholds VRU 0, vehicle 0, object 1): any VRU or vehicle -> 0, one object -> 0.5.

    value: the number of at-fault collisions. `collisions`: `ego_collisions(trace)` when already computed.
    """
    collisions = ego_collisions(trace) if collisions is None else tuple(collisions)
    faults = [c for c in collisions if c.at_fault]
    score = 1.0
    for group, thr in COLLISION_GROUP_THRESHOLDS.items():
        n = sum(c.group == group for c in faults)
        score *= max(0.0, 1.0 - n / (thr + 1))
    return CollisionsResult("no_ego_at_fault_collisions", float(len(faults)), score, collisions)


def drivable_area_compliance(trace: EpisodeTrace) -> MetricResult:
    """nuPlan's drivable_area_compliance: 0 if an ego corner is ever >= 0.3 m outside the drivable area, else 1.

    value: [m] the largest corner distance to the drivable area over the episode (inf: no drivable area).
    """
    worst = float(trace.ego_corner_drivable_distance_m.max())
    return MetricResult("drivable_area_compliance", worst, 0.0 if trace.ego_corner_far_from_drivable.any() else 1.0)


def lane_progress_increments(trace: EpisodeTrace) -> np.ndarray:
    """(T,) [m] per-frame progress of the ego centre along the lane containing it (nuPlan's
    driving_direction_compliance): the change of its arc-length projection onto that lane's centreline; 0 at
    the first frame, on the first frame in a new lane, off every lane, and when the projection is exactly 0.
    Both positions are projected onto the current frame's centreline (a source may crop lanes per frame)."""
    inc = np.zeros(len(trace))
    tokens = trace.ego_lane_tokens
    lines = {i: _polyline(trace.ego_lane_xy_m[i]) for i in range(1, len(trace))
             if tokens[i] is not None and tokens[i] == tokens[i - 1]}
    frames = np.array([i for i, line in lines.items() if line is not None], dtype=int)
    if not len(frames):
        return inc
    geoms = np.array([lines[i] for i in frames], dtype=object)
    s = shapely.line_locate_point(geoms, shapely.points(trace.ego_xy_m[frames]))
    s_prev = shapely.line_locate_point(geoms, shapely.points(trace.ego_xy_m[frames - 1]))
    inc[frames] = np.where(s == 0.0, 0.0, s - s_prev)
    return inc


def driving_direction_compliance(trace: EpisodeTrace) -> MetricResult:
    """nuPlan's driving_direction_compliance: m = |min_i sum(increments[i - n .. i])|, n = int(1 s / dt)
    (n + 1 increments per window); score 1 if m < 2 m, 0.5 if m < 6 m, else 0. value: m [m], the largest
    backward progress along the lane within about one second."""
    inc = lane_progress_increments(trace)
    n = int(DIRECTION_TIME_HORIZON_S / trace.dt_s + 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(inc)])
    windows = np.array([cum[i + 1] - cum[max(0, i - n)] for i in range(len(inc))])
    m = abs(float(windows.min()))
    score = 1.0 if m < DIRECTION_COMPLIANCE_THRESHOLD_M else 0.5 if m < DIRECTION_VIOLATION_THRESHOLD_M else 0.0
    return MetricResult("driving_direction_compliance", m, score)


def _expert_xy(expert) -> np.ndarray:
    return expert.ego_xy_m if isinstance(expert, EpisodeTrace) else np.asarray(expert, dtype=np.float64)


def ego_progress_along_expert_route(trace: EpisodeTrace, expert_xy_m) -> ProgressResult:
    """nuPlan's ego_progress_along_expert_route, along the expert's world-frame path (deviation 4).

    expert_xy_m: (M, 2) [m] the expert's centre positions (world frame, in time order) over the same time span
    as the episode (e.g. the logged ego's), or its EpisodeTrace.
    Ratio: 0 if the ego's progress < -2 m, else min(1, max(ego, 2) / max(expert, 2)); 1 when the path is a
    single point (nuPlan: empty expert route). value = score = the ratio.
    """
    exp_xy = _expert_xy(expert_xy_m)
    line = _path_line(exp_xy)
    if line is None:
        return ProgressResult("ego_progress_along_expert_route", 1.0, 1.0, 0.0, 0.0)
    s_ego = _stations(line, trace.ego_xy_m)
    s_exp = _stations(line, exp_xy)
    ego, expert = float(s_ego[-1] - s_ego[0]), float(s_exp[-1] - s_exp[0])
    thr = PROGRESS_SCORE_THRESHOLD_M
    ratio = 0.0 if ego < -thr else min(1.0, max(ego, thr) / max(expert, thr))
    return ProgressResult("ego_progress_along_expert_route", ratio, ratio, ego, expert)


def ego_is_making_progress(trace: EpisodeTrace, expert_xy_m) -> MetricResult:
    """nuPlan's ego_is_making_progress: 1 if the progress ratio >= 0.2, else 0. value: the ratio."""
    ratio = ego_progress_along_expert_route(trace, expert_xy_m).value
    return MetricResult("ego_is_making_progress", ratio, 1.0 if ratio >= MIN_PROGRESS_RATIO else 0.0)


# ---------------------------------------------------------------- weighted metrics


def _elongated(xy: np.ndarray, yaw, length, width, speed) -> np.ndarray:
    """(...,) Polygons: boxes xy (..., 2) stretched by the distance they travel in TTC_HORIZON_S at `speed`, centred
    at half that displacement (yaw, length, width, speed broadcast to (...))."""
    travel = np.asarray(speed, dtype=np.float64) * TTC_HORIZON_S
    centre = xy + 0.5 * travel[..., None] * _headings(np.asarray(yaw, dtype=np.float64))
    return shapely.polygons(box_corners(centre, yaw, length + np.abs(travel), width))


def time_to_collision_per_frame(trace: EpisodeTrace, collisions: Sequence[Collision] | None = None) -> np.ndarray:
    """(T,) [s] nuPlan's time to collision at each frame (inf: none within 2.9 s).

    0 at a frame with an at-fault collision; inf when the ego is stopped (|v| <= 0.005 m/s) or no track
    qualifies. Tracks: not collided at or before the frame, and ahead (< 30 deg from the ego heading) or, when
    the ego is not within one lane, not behind (<= 150 deg). Prefilter: the boxes elongated by 3 s of travel
    intersect. Ego and tracks move at constant velocity; checked at t = 0.1, 0.2, ..., 2.9 s.
    """
    collisions = ego_collisions(trace) if collisions is None else tuple(collisions)
    first_hit = {c.token: c.frame for c in collisions}
    fault_frames = np.zeros(len(trace), dtype=bool)
    fault_frames[[c.frame for c in collisions if c.at_fault]] = True
    out = np.where(fault_frames, 0.0, np.inf)
    rows = _TrackRows.of(trace)
    i = rows.frame  # (N,) each track row's frame, and the ego's state there
    v, xy, yaw = trace.ego_speed_mps[i], trace.ego_xy_m[i], trace.ego_yaw_rad[i]
    angles = _angles_to(xy, yaw, rows.xy_m)
    live = np.array([first_hit.get(t, len(trace)) > f for t, f in zip(rows.tokens, i)], dtype=bool)
    relevant = live & ~fault_frames[i] & (np.abs(v) > TTC_STOPPED_SPEED_MPS) & (
        (angles < TTC_AHEAD_ANGLE_RAD) | (~trace.ego_within_one_lane[i] & (angles <= TTC_BEHIND_ANGLE_RAD)))
    cand = np.flatnonzero(relevant)
    L, W = trace.ego_length_m, trace.ego_width_m
    speeds = (rows.velocity_mps[cand] * _headings(rows.yaw_rad[cand])).sum(axis=1)  # along each track's heading
    near = shapely.intersects(_elongated(xy[cand], yaw[cand], L, W, v[cand]), _elongated(
        rows.xy_m[cand], rows.yaw_rad[cand], rows.length_m[cand], rows.width_m[cand], speeds))
    keep = cand[near]  # (M,)
    if not len(keep):
        return out
    times = np.arange(1, int(round(TTC_HORIZON_S / TTC_STEP_S))) * TTC_STEP_S  # (S,) 0.1 .. 2.9
    ego_xy_t = xy[keep][None] + (v[keep][None] * times[:, None])[..., None] * _headings(yaw[keep])[None]  # (S, M, 2)
    ego_t = shapely.polygons(box_corners(ego_xy_t, yaw[keep][None], L, W))  # (S, M)
    moved = shapely.polygons(rows.corners_m[keep][None]
                             + (rows.velocity_mps[keep][None] * times[:, None, None])[:, :, None, :])  # (S, M)
    hit = shapely.intersects(ego_t, moved)  # (S, M)
    first = np.where(hit.any(axis=0), times[hit.argmax(axis=0)], np.inf)  # (M,) each track's first contact
    np.minimum.at(out, i[keep], first)
    return out


def time_to_collision_within_bound(trace: EpisodeTrace, collisions: Sequence[Collision] | None = None) -> MetricResult:
    """nuPlan's time_to_collision_within_bound: 1 if the time to collision is > 0.95 s at every frame, else 0.

    value: [s] the smallest time to collision over the episode (inf: never within the 3 s horizon).
    """
    ttc = time_to_collision_per_frame(trace, collisions)
    return MetricResult("time_to_collision_within_bound", float(ttc.min()),
                        1.0 if bool(np.all(ttc > TTC_LEAST_MIN_S)) else 0.0)


def speed_limit_compliance(trace: EpisodeTrace, speed_limit_mps=None) -> MetricResult:
    """nuPlan's speed_limit_compliance: max(0, 1 - sum_i over_i dt / (2.23 m/s * T)), over_i = max(0, |v_i| - limit_i),
    T = (frames - 1) dt; 1 without a violation or when T = 0.

    speed_limit_mps: (T,) [m/s] per-frame limit, None / NaN = no limit at that frame (deviation 6); None = none.
    value: [m/s] the time-averaged overspeed sum_i over_i dt / T (score = 1 - value / 2.23).
    """
    n = len(trace)
    limit = np.full(n, np.nan) if speed_limit_mps is None else np.array(
        [np.nan if x is None else x for x in np.asarray(speed_limit_mps, dtype=object).reshape(-1)], dtype=np.float64)
    if limit.shape != (n,):
        raise ValueError(f"speed_limit_compliance: expected {n} limits (one per frame), got {limit.shape}")
    over = np.where(np.isnan(limit), 0.0, np.maximum(0.0, np.abs(trace.ego_speed_mps) - np.nan_to_num(limit)))
    duration = (n - 1) * trace.dt_s
    if duration <= 0 or not np.any(over > 0):
        return MetricResult("speed_limit_compliance", 0.0, 1.0)
    mean_over = float(over.sum() * trace.dt_s / duration)
    return MetricResult("speed_limit_compliance", mean_over, max(0.0, 1.0 - mean_over / MAX_OVERSPEED_MPS))


def _savgol(y: np.ndarray, window: int, order: int, deriv: int, dt_s: float) -> np.ndarray:
    """nuPlan's state_extractors filter: window = min(window, N), rounded to 8 decimals."""
    w = min(window, len(y))
    return np.round(savgol_filter(y, window_length=w, polyorder=order, deriv=deriv, delta=dt_s), SG_DECIMALS)


def comfort_signals(trace: EpisodeTrace) -> dict[str, np.ndarray]:
    """(T,) each: the six signals of nuPlan's ego_is_comfortable, by nuPlan metric name (deviation 7).

    ego_lon_acceleration, ego_lat_acceleration [m/s^2]: SG-smoothed (w 8, p 2) centre accelerations, lateral
    = speed * yaw rate; ego_jerk, ego_lon_jerk [m/s^3]: SG derivative (w 15, p 2) of the smoothed |acceleration|
    and longitudinal acceleration; ego_yaw_rate [rad/s], ego_yaw_acceleration [rad/s^2]: SG first (w 5, p 2)
    and second (w 5, p 3) derivatives of the unwrapped heading. Needs >= 4 frames.
    """
    dt = trace.dt_s
    lon_raw = trace.ego_accel_mps2
    lat_raw = trace.ego_speed_mps * trace.ego_yaw_rate_radps
    lon = _savgol(lon_raw, ACCEL_SG_WINDOW, ACCEL_SG_ORDER, 0, dt)
    lat = _savgol(lat_raw, ACCEL_SG_WINDOW, ACCEL_SG_ORDER, 0, dt)
    mag = _savgol(np.hypot(lon_raw, lat_raw), ACCEL_SG_WINDOW, ACCEL_SG_ORDER, 0, dt)
    heading = np.unwrap(trace.ego_yaw_rad)
    return {
        "ego_lon_acceleration": lon,
        "ego_lat_acceleration": lat,
        "ego_jerk": _savgol(mag, JERK_SG_WINDOW, JERK_SG_ORDER, 1, dt),
        "ego_lon_jerk": _savgol(lon, JERK_SG_WINDOW, JERK_SG_ORDER, 1, dt),
        "ego_yaw_rate": _savgol(heading, YAW_RATE_SG_WINDOW, YAW_RATE_SG_ORDER, 1, dt),
        "ego_yaw_acceleration": _savgol(heading, YAW_ACCEL_SG_WINDOW, YAW_ACCEL_SG_ORDER, 2, dt),
    }


def ego_is_comfortable(trace: EpisodeTrace) -> ComfortResult | None:
    """nuPlan's ego_is_comfortable: 1 if all six checks hold (strictly) at every frame, else 0.

    -4.05 < lon accel < 2.40 m/s^2, |lat accel| < 4.89 m/s^2, |jerk| < 8.37 m/s^3, |lon jerk| < 4.13 m/s^3,
    |yaw rate| < 0.95 rad/s, |yaw accel| < 1.93 rad/s^2 (signals: `comfort_signals`). None for fewer than 4
    frames (deviation 9). value: the number of failed checks.
    """
    if len(trace) < MIN_COMFORT_FRAMES:
        return None
    s = comfort_signals(trace)
    ok = {
        "ego_lon_acceleration": np.all((s["ego_lon_acceleration"] > MIN_LON_ACCEL_MPS2)
                                       & (s["ego_lon_acceleration"] < MAX_LON_ACCEL_MPS2)),
        "ego_lat_acceleration": np.all(np.abs(s["ego_lat_acceleration"]) < MAX_ABS_LAT_ACCEL_MPS2),
        "ego_jerk": np.all(np.abs(s["ego_jerk"]) < MAX_ABS_JERK_MPS3),
        "ego_lon_jerk": np.all(np.abs(s["ego_lon_jerk"]) < MAX_ABS_LON_JERK_MPS3),
        "ego_yaw_rate": np.all(np.abs(s["ego_yaw_rate"]) < MAX_ABS_YAW_RATE_RADPS),
        "ego_yaw_acceleration": np.all(np.abs(s["ego_yaw_acceleration"]) < MAX_ABS_YAW_ACCEL_RADPS2),
    }
    failed = tuple(k for k, v in ok.items() if not bool(v))
    return ComfortResult("ego_is_comfortable", float(len(failed)), 0.0 if failed else 1.0, failed)


# ---------------------------------------------------------------- the score


def closed_loop_score(results: Iterable[MetricResult | None]) -> float:
    """nuPlan's per-scenario score: prod(multiplier scores) * weighted mean of the other scores.

    Multipliers are the MULTIPLIER_METRICS by name; every other result is weighted by METRIC_WEIGHTS (1 for an
    unknown name, nuPlan's default). None results are skipped (dropped from numerator and denominator); with
    no weighted result the weighted part is 0. In [0, 1].
    """
    product, num, den = 1.0, 0.0, 0.0
    names: set[str] = set()
    for r in results:
        if r is None:
            continue
        if r.name in names:
            raise ValueError(f"closed_loop_score: metric {r.name!r} given twice")
        names.add(r.name)
        if r.name in MULTIPLIER_METRICS:
            product *= r.score
        else:
            w = METRIC_WEIGHTS.get(r.name, DEFAULT_METRIC_WEIGHT)
            num, den = num + w * r.score, den + w
    return float(product * (num / den if den > 0 else 0.0))


def score_episode(trace: EpisodeTrace, expert_xy_m=None, speed_limit_mps=None) -> ClosedLoopScore:
    """Every CLS metric of `trace` and the score.

    expert_xy_m: (M, 2) [m] the expert's world-frame path (or its EpisodeTrace); None drops both progress
    metrics. speed_limit_mps: (T,) [m/s] per-frame limits (None / NaN: none).
    """
    collisions = ego_collisions(trace)
    progress = None if expert_xy_m is None else ego_progress_along_expert_route(trace, expert_xy_m)
    making = None if progress is None else MetricResult(
        "ego_is_making_progress", progress.value, 1.0 if progress.value >= MIN_PROGRESS_RATIO else 0.0)
    metrics = (
        no_ego_at_fault_collisions(trace, collisions),
        drivable_area_compliance(trace),
        making,
        driving_direction_compliance(trace),
        progress,
        time_to_collision_within_bound(trace, collisions),
        speed_limit_compliance(trace, speed_limit_mps),
        ego_is_comfortable(trace),
    )
    return ClosedLoopScore(closed_loop_score(metrics), metrics)
