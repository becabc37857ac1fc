"""highway-env state -> Scene: any vehicle of any highway-env environment, in simeval's agent frame.

highway-env draws its world with the y axis pointing *down* the screen, so its
lateral axis points to the right of travel and its headings turn clockwise on
screen. simeval's world is right-handed (counter-clockwise headings, left of
travel = +90 deg), so every highway-env position (x, y) becomes (x, -y) and
every heading h becomes -h before `simeval.geometry.world_to_agent` puts it in
the agent frame. A lane on the vehicle's left therefore lands on the left of
the raster and at negative x in the prompt.

Lanes (StraightLane, SineLane, CircularLane, PolyLane, ...) are sampled every
1 m through their own `position(s, 0)`; the drivable area is the union of the
lanes' footprints (centre +- width_at(s) / 2), built once per road network (`_RoadGeometry`, the frames' own)
and cut to each Scene's window. The past positions come from a
`History` recorded at each observation and resampled to 2 Hz.

`SceneTracker.frame()` gives the ego's `simeval.metric.TraceFrame` (what the closed-loop metrics read at every
0.1 s step) straight from the highway-env state, without building a Scene: the same numbers as
`simeval.metric.scene_frame(tracker.scene())`, from world-frame lane geometry built once per road network.
`SceneTracker.observe_frame()` copies that state at each step (a `FrameState`) and defers the frame: an episode's
frames are built when first read, in one pass over all its steps (`vehicle_frames`), bit for bit the frames
built one by one.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from scenarios.highway.envs import sim_time_s
from simeval import dynamics
from simeval.geometry import (LANE_RESOLUTION_M, agent_to_world, box_corners, polyline_lengths, world_to_agent,
                              wrap_angle, yaw_world_to_agent)
from simeval.metric.frames import lane_half_width_m, lane_headings_rad
from simeval.metric.trace import PendingFrame, TraceFrame, TrackBoxes, WorldMap
from simeval.representations import DEFAULT_CONFIG
from simeval.scene import (HISTORY_HZ, HISTORY_S, Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent,
                           all_finite)

# Scene window [m] in the agent frame: the raster's extent plus a margin, so boxes and lanes at its edge are kept
WINDOW_MARGIN_M = 5.0
WINDOW_HALF_WIDTH_M = max(DEFAULT_CONFIG.meters_left, DEFAULT_CONFIG.meters_right) + WINDOW_MARGIN_M  # 30 m
WINDOW_AHEAD_M = DEFAULT_CONFIG.meters_ahead + WINDOW_MARGIN_M  # 45 m
WINDOW_BEHIND_M = DEFAULT_CONFIG.meters_behind + WINDOW_MARGIN_M  # 15 m
AGENT_MARGIN_M = 10.0  # [m] other road users are kept this far beyond the window (their boxes reach into it)
OUTGOING_LOOKAHEAD_M = 40.0  # [m] how far ahead a lane end must be for its successors to count as outgoing
LONG_LANE_M = 500.0  # [m] lanes longer than this are sampled only around the vehicle
FOOTPRINT_SIMPLIFY_M = 0.02  # [m] straight stretches of a lane footprint collapse to a few vertices: a cheap union


# ---------------------------------------------------------------- frames


def hw_to_world_xy(xy) -> np.ndarray:
    """(..., 2) highway-env positions [m] (y down the screen) -> (..., 2) right-handed world positions [m]."""
    out = np.array(xy, dtype=np.float64)
    out[..., 1] *= -1.0
    return out


def hw_to_world_yaw(heading_rad):
    """highway-env heading [rad] (clockwise on screen) -> right-handed world heading [rad]."""
    return wrap_angle(-np.asarray(heading_rad, dtype=np.float64))


def vehicle_pose(vehicle) -> Pose:
    """Pose of a highway-env vehicle in simeval's right-handed world."""
    x, y = np.asarray(vehicle.position, dtype=np.float64).tolist()
    return Pose(x, -y, float(hw_to_world_yaw(vehicle.heading)))  # -y: hw_to_world_xy's y * -1.0, bit for bit


def yaw_rate_radps(vehicle) -> float:
    """[rad/s] counter-clockwise yaw rate of a highway-env kinematic vehicle from its current steering
    (the bicycle of `simeval.dynamics`, which is highway-env's)."""
    action = getattr(vehicle, "action", None) or {}
    steering_clockwise = float(action.get("steering", 0.0))  # highway-env's own screen convention
    return dynamics.yaw_rate_radps(float(vehicle.speed), -steering_clockwise, float(vehicle.LENGTH))


def accel_mps2(vehicle) -> float:
    """[m/s^2] longitudinal acceleration a highway-env vehicle applies now (its current action)."""
    return float((getattr(vehicle, "action", None) or {}).get("acceleration", 0.0))


# ---------------------------------------------------------------- history


class History:
    """Timestamped world states of every tracked object, resampled to 2 Hz on demand.

    Records arrive at each observation (any rate); `past(key, now)` interpolates the
    positions at now - 0.5 s, now - 1 s, ... now - 2 s that lie inside the record. `record_all` keeps a whole
    observation and records it when the history is next read or written (a replan's Scene reads it, not
    every 0.1 s step): the same records in the same order, in one loop.
    """

    MAX_PENDING = 50  # observations kept unrecorded at most (a history nobody reads stays bounded)

    def __init__(self, seconds: float = HISTORY_S, hz: float = HISTORY_HZ) -> None:
        self.seconds, self.hz = seconds, hz
        self._tracks: dict[int, list[tuple[float, float, float, float]]] = {}
        self._times: tuple[float | None, np.ndarray] = (None, np.zeros(0))  # (now [s], the sample times [s] then)
        self._pending: list[tuple[float, Sequence, Sequence, Sequence]] = []  # record_all's, not recorded yet

    def clear(self) -> None:
        self._pending.clear()
        self._tracks.clear()

    def record_all(self, t_s: float, keys: Sequence[int], xy: Sequence, yaw_rad: Sequence[float]) -> None:
        """`record(t_s, key, xy, yaw)` of each key, xy (2,) [m] and yaw [rad] of one observation, done when the
        history is next read or written."""
        self._pending.append((t_s, keys, xy, yaw_rad))
        if len(self._pending) > self.MAX_PENDING:
            self._settle()

    def _settle(self) -> None:
        if self._pending:
            pending, self._pending = self._pending, []
            for t_s, keys, xys, yaws in pending:
                for key, xy, yaw in zip(keys, xys, yaws):
                    self._record(t_s, key, xy, yaw)

    def record(self, t_s: float, key: int, xy, yaw_rad: float) -> None:
        self._settle()
        self._record(t_s, key, xy, yaw_rad)

    def _record(self, t_s: float, key: int, xy, yaw_rad: float) -> None:
        track = self._tracks.setdefault(key, [])
        if track and t_s <= track[-1][0] + 1e-9:
            track[-1] = (t_s, float(xy[0]), float(xy[1]), float(yaw_rad))
        else:
            track.append((t_s, float(xy[0]), float(xy[1]), float(yaw_rad)))
        horizon = t_s - self.seconds - 1.0  # keep one extra second for interpolation
        while len(track) > 2 and track[1][0] < horizon:
            track.pop(0)

    def past(self, key: int, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """World positions (T, 2) [m] and headings (T,) [rad] at 2 Hz before now, oldest first."""
        self._settle()
        track = self._tracks.get(key)
        if not track:
            return np.zeros((0, 2)), np.zeros(0)
        arr = np.array(track)  # (N, 4): t, x, y, yaw
        if self._times[0] != now_s:  # the same for every object of a Scene
            self._times = now_s, now_s - np.arange(int(round(self.seconds * self.hz)), 0, -1) / self.hz  # oldest first
        times = self._times[1]
        times = times[times >= arr[0, 0] - 1e-6]
        if len(times) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        xy = np.empty((len(times), 2))
        xy[:, 0], xy[:, 1] = np.interp(times, arr[:, 0], arr[:, 1]), np.interp(times, arr[:, 0], arr[:, 2])
        yaw_w = arr[:, 3]
        # np.unwrap changes nothing (but -0.0 into 0.0, which wrap_angle maps alike) without a jump of pi or more
        yaw_unwrapped = np.unwrap(yaw_w) if len(yaw_w) > 1 and np.abs(np.diff(yaw_w)).max() >= np.pi else yaw_w
        yaw = wrap_angle(np.interp(times, arr[:, 0], yaw_unwrapped))
        return xy, np.atleast_1d(yaw)


# ---------------------------------------------------------------- lanes


@dataclass(frozen=True)
class LaneSample:
    """One highway-env lane sampled every 1 m, world frame (right-handed).

    index:   highway-env lane index (from_node, to_node, lane_id).
    s_m:     (N,) [m] longitudinal coordinates of the samples.
    centre:  (N, 2) [m] centreline.
    left, right: (N, 2) [m] lane borders (centre -+ width / 2 towards the left / right of travel).
    """

    index: tuple
    s_m: np.ndarray
    centre: np.ndarray
    left: np.ndarray
    right: np.ndarray

    @functools.cached_property
    def width_m(self) -> float:
        """[m] the lane's mean width (highway-env's lanes: 4 m); computed once per sample."""
        return float(np.linalg.norm(self.left - self.right, axis=1).mean())

    @property
    def token(self) -> str:
        return lane_token(self.index)

    @functools.cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """[m] (min x, min y, max x, max y) of the centreline; computed once per sample."""
        lo, hi = self.centre.min(axis=0), self.centre.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def lane_token(index: tuple) -> str:
    """simeval's token of a highway-env lane index (from_node, to_node, lane_id)."""
    return f"{index[0]}->{index[1]}:{index[2]}"


def _positions(lane, s: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """(N, 2) highway-env positions of (s, lateral) pairs on a lane."""
    from highway_env.road.lane import CircularLane, StraightLane

    if isinstance(lane, StraightLane):
        # StraightLane / SineLane.position is numpy arithmetic on (s, lateral): one call for all samples
        return np.asarray(lane.position(s[:, None], lateral[:, None]), dtype=np.float64)
    if type(lane) is CircularLane:
        # CircularLane.position's arithmetic, per element in its order (np.cos / np.sin of a contiguous array
        # round as of each scalar): centre + (radius - lateral * direction) * (cos phi, sin phi)
        phi = lane.direction * s / lane.radius + lane.start_phase  # (N,) [rad]
        return np.asarray(lane.center + (lane.radius - lateral * lane.direction)[:, None]
                          * np.stack([np.cos(phi), np.sin(phi)], axis=1), dtype=np.float64)
    return np.array([lane.position(si, li) for si, li in zip(s, lateral)], dtype=np.float64)


def _stations(lane, s_from: float | None, s_to: float | None, step_m: float) -> np.ndarray:
    """(N >= 2,) highway-env longitudinal coordinates every `step_m` of arc length between s_from and s_to
    (default: the whole lane), as `sample_lane` places its samples."""
    from highway_env.road.lane import CircularLane, StraightLane

    lo = 0.0 if s_from is None else max(0.0, s_from)
    hi = float(lane.length) if s_to is None else min(float(lane.length), s_to)
    if hi <= lo:
        hi = min(float(lane.length), lo + step_m)
        lo = max(0.0, hi - step_m)
    if type(lane) in (StraightLane, CircularLane):
        return np.append(np.arange(lo, hi, step_m), hi)
    dense_s = np.append(np.arange(lo, hi, step_m / 8), hi)
    arc = polyline_lengths(_positions(lane, dense_s, np.zeros_like(dense_s)))
    stations = np.append(np.arange(0.0, arc[-1], step_m), arc[-1])
    return np.interp(stations, arc, dense_s)


def lane_centre(lane, s_from: float | None = None, s_to: float | None = None,
                step_m: float = LANE_RESOLUTION_M) -> np.ndarray:
    """(N, 2) [m] world frame: the centreline of `sample_lane(lane, ..., s_from, s_to, step_m)`, without its borders."""
    s = _stations(lane, s_from, s_to, step_m)
    return hw_to_world_xy(_positions(lane, s, np.zeros_like(s)))


def sample_lane(lane, index: tuple, s_from: float | None = None, s_to: float | None = None,
                step_m: float = LANE_RESOLUTION_M) -> LaneSample:
    """Sample a highway-env lane every `step_m` of arc length between s_from and s_to (default: whole lane).

    StraightLane and CircularLane are parametrized by arc length already; for the others (SineLane,
    PolyLane, ...) the longitudinal coordinate is not arc length, so the centreline is traced densely
    first and the samples are placed every `step_m` along it.
    """
    return sample_lanes([(lane, index, s_from, s_to)], step_m)[0]


def sample_lanes(stretches: Sequence[tuple[object, tuple, float | None, float | None]],
                 step_m: float = LANE_RESOLUTION_M) -> list[LaneSample]:
    """`sample_lane(lane, index, s_from, s_to, step_m)` of each (lane, index, s_from, s_to): the straight lanes of a
    constant width (highway-env's `position` is numpy arithmetic on them) in one array pass, each element's
    arithmetic as in `lane.position`: start + s * direction + lateral * direction_lateral."""
    from highway_env.road.lane import StraightLane

    out: list[LaneSample | None] = [None] * len(stretches)
    batched = sum(type(lane) is StraightLane for lane, *_ in stretches) > 1  # one lane alone: its own `position`
    straight: list[tuple[int, np.ndarray]] = []  # (k, stations) of the straight lanes
    s_parts, lateral_parts, terms = [], [], []
    for k, (lane, index, s_from, s_to) in enumerate(stretches):
        s = _stations(lane, s_from, s_to, step_m)
        if type(lane).width_at is StraightLane.width_at:  # a constant width: the same values without a call per sample
            half = np.full(len(s), float(lane.width_at(0.0))) / 2.0
        else:
            half = np.array([lane.width_at(si) for si in s]) / 2.0
        # highway-env's lateral axis points right of travel: -half is the left border; the centre and both borders
        # in one `_positions` call (its arithmetic is per point: the same values as three calls)
        s3, lateral = np.concatenate([s, s, s]), np.concatenate([np.zeros_like(s), -half, half])
        if batched and type(lane) is StraightLane:
            straight.append((k, s))
            s_parts.append(s3)
            lateral_parts.append(lateral)
            terms.append((lane.start, lane.direction, lane.direction_lateral))
        else:
            out[k] = LaneSample(index, s, *_thirds(hw_to_world_xy(_positions(lane, s3, lateral))))
    if straight:
        n = [len(p) for p in s_parts]
        xy = _straight_positions(terms, s_parts, lateral_parts)  # (N, 2)
        offsets = np.concatenate([[0], np.cumsum(n)])
        thirds = [_thirds(xy[a:b]) for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist())]
        # their widths and centreline bounds (LaneSample's cached properties) in one pass too: the same
        # reductions of each lane's rows
        widths = np.linalg.norm(np.concatenate([left for _, left, _ in thirds])
                                - np.concatenate([right for _, _, right in thirds]), axis=1)  # (sum N,)
        centres = np.concatenate([centre for centre, _, _ in thirds])
        cuts = np.concatenate([[0], np.cumsum([len(c) for c, _, _ in thirds])])
        lo, hi = np.minimum.reduceat(centres, cuts[:-1]).tolist(), np.maximum.reduceat(centres, cuts[:-1]).tolist()
        for j, ((k, s), parts) in enumerate(zip(straight, thirds)):
            out[k] = sample = LaneSample(stretches[k][1], s, *parts)
            sample.__dict__.update(width_m=float(widths[cuts[j]:cuts[j + 1]].mean()),  # the cached properties' slots
                                   bounds=(lo[j][0], lo[j][1], hi[j][0], hi[j][1]))
    return out


def _straight_positions(terms: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], s: Sequence[np.ndarray],
                        lateral: Sequence[np.ndarray]) -> np.ndarray:
    """(sum N, 2) [m] world positions of straight lanes' stations s[k] (N_k,) at lateral offsets lateral[k] (N_k,),
    terms[k] = the lane's (start, direction, direction_lateral): highway-env's StraightLane.position per element,
    start + s * direction + lateral * direction_lateral, for every lane in one array pass, then y flipped."""
    n = [len(p) for p in s]
    start, direction, lateral_dir = (np.repeat(np.array([t[i] for t in terms], dtype=np.float64), n, axis=0)
                                     for i in range(3))  # (sum N, 2) each
    return hw_to_world_xy(start + np.concatenate(s)[:, None] * direction
                          + np.concatenate(lateral)[:, None] * lateral_dir)


def _thirds(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The centre, left and right (N, 2) stacked in `sample_lanes`' (3N, 2) rows, as views."""
    n = len(xy) // 3
    return xy[:n], xy[n:2 * n], xy[2 * n:]


class _LaneCache:
    """Samples of a road network's short lanes, computed once per network."""

    def __init__(self) -> None:
        self._network = None
        self._samples: dict[tuple, LaneSample] = {}

    def lanes(self, network, position_hw: np.ndarray, extra: Sequence[tuple[object, tuple, float, float]] = ()
              ) -> list[LaneSample]:
        """Every lane's `sample`, then those of the `extra` stretches (lane, index, s_from, s_to), the long lanes' and
        the extra ones sampled in one pass (`sample_lanes`)."""
        indexed = [((_from, _to, _id), lane) for _from, to_dict in network.graph.items()
                   for _to, lanes in to_dict.items() for _id, lane in enumerate(lanes)]
        long_lanes = [k for k, (_, lane) in enumerate(indexed) if lane.length > LONG_LANE_M]
        out = [None if lane.length > LONG_LANE_M else self.sample(network, index, lane, position_hw)
               for index, lane in indexed]
        fresh = sample_lanes([self._stretch(*indexed[k][::-1], position_hw) for k in long_lanes] + list(extra))
        for k, smp in zip(long_lanes, fresh):
            out[k] = smp
        return out + fresh[len(long_lanes):]

    def sample(self, network, index: tuple, lane, position_hw: np.ndarray) -> LaneSample:
        """The lane's sample: the whole lane (cached), or for a long lane the stretch around position_hw."""
        if network is not self._network:
            self._network, self._samples = network, {}
        if lane.length > LONG_LANE_M:
            return sample_lane(*self._stretch(lane, index, position_hw))
        if index not in self._samples:
            self._samples[index] = sample_lane(lane, index)
        return self._samples[index]

    @staticmethod
    def _stretch(lane, index: tuple, position_hw: np.ndarray) -> tuple[object, tuple, float, float]:
        """(lane, index, s_from, s_to) of a long lane's stretch sampled around position_hw."""
        s0 = lane.local_coordinates(position_hw)[0]
        reach = WINDOW_AHEAD_M + WINDOW_HALF_WIDTH_M + 10.0
        return lane, index, s0 - reach, s0 + reach


def _inside_window(xy: np.ndarray) -> np.ndarray:
    return (np.abs(xy[:, 0]) <= WINDOW_HALF_WIDTH_M) & (xy[:, 1] <= WINDOW_AHEAD_M) & (xy[:, 1] >= -WINDOW_BEHIND_M)


def _agent_near_window(xy: np.ndarray, margin_m: float = AGENT_MARGIN_M) -> np.ndarray:
    """(...,) bool: agent-frame positions (..., 2) within margin_m of the Scene window."""
    return ((np.abs(xy[..., 0]) <= WINDOW_HALF_WIDTH_M + margin_m)
            & (-WINDOW_BEHIND_M - margin_m <= xy[..., 1]) & (xy[..., 1] <= WINDOW_AHEAD_M + margin_m))


def _runs(mask: np.ndarray) -> list[slice]:
    """Contiguous True runs of a boolean mask, as slices."""
    edges = np.flatnonzero(np.diff(np.concatenate([[False], mask, [False]]).astype(np.int8)))  # starts, stops
    return [slice(a, b) for a, b in zip(edges[0::2].tolist(), edges[1::2].tolist())]


# [m] the Scene window's farthest point from the agent, plus 1 m: a lane farther than this has no point inside it
_WINDOW_REACH_M = float(np.hypot(WINDOW_HALF_WIDTH_M, max(WINDOW_AHEAD_M, WINDOW_BEHIND_M))) + 1.0


def _window_lanes(sample: LaneSample, pose: Pose) -> list[Lane]:
    x0, y0, x1, y1 = sample.bounds
    dx, dy = max(x0 - pose.x_m, 0.0, pose.x_m - x1), max(y0 - pose.y_m, 0.0, pose.y_m - y1)
    if dx * dx + dy * dy > _WINDOW_REACH_M ** 2:  # its bounding box is out of reach: no point in the window
        return []
    pts = world_to_agent(sample.centre, pose)
    runs = [r for r in _runs(_inside_window(pts)) if r.stop - r.start >= 2]
    return [Lane(sample.token if len(runs) == 1 else f"{sample.token}#{k}", pts[r], width_m=sample.width_m)
            for k, r in enumerate(runs)]


def _footprint(left: np.ndarray, right: np.ndarray):
    """A lane's footprint from its borders (N, 2) (any one frame) as a valid shapely geometry; None below 2 samples."""
    ring = np.concatenate([left, right[::-1]])
    if len(ring) < 4:
        return None
    poly = Polygon(ring)
    return poly if poly.is_valid else shapely.make_valid(poly)


_WINDOW = box(-WINDOW_HALF_WIDTH_M, -WINDOW_BEHIND_M, WINDOW_HALF_WIDTH_M, WINDOW_AHEAD_M)  # agent frame


def _drivable(area, pose: Pose) -> MapLayers:
    """The Scene's map: the road's drivable area (`_RoadGeometry.drivable`, world frame, built once per network)
    in the agent frame at `pose`, cut to the Scene window: per Scene only the window's selection, not the lane
    footprints' simplify and union (which, redone on every Scene's rotated footprints, could also lose lanes:
    GEOS's union of an intersection-v0 Scene's 20 footprints once gave 2730 m^2 of the road's 3530 m^2)."""
    if area is None:
        return MapLayers()
    area = shapely.transform(area, lambda xy: world_to_agent(xy, pose)).intersection(_WINDOW)
    exteriors, holes = [], []
    for geom in getattr(area, "geoms", [area]):
        if not isinstance(geom, Polygon) or geom.is_empty or geom.area < 1e-6:
            continue
        # a shapely ring repeats its first vertex last; a Scene's map rings do not
        exteriors.append(shapely.get_coordinates(geom.exterior)[:-1])
        # the holes by index: shapely's `interiors` sequence costs ~3x this count on a road without holes
        holes.extend(shapely.get_coordinates(shapely.get_interior_ring(geom, k))[:-1]
                     for k in range(shapely.get_num_interior_rings(geom)))
    return MapLayers(drivable_area=tuple(e for e in exteriors if len(e) >= 3),
                     drivable_holes=tuple(h for h in holes if len(h) >= 3))


# ---------------------------------------------------------------- scenes


def category_of(obj) -> str:
    """nuScenes category of a highway-env road object."""
    if isinstance(obj, _vehicle_class()):
        return "vehicle.truck" if obj.LENGTH > 6.0 else "vehicle.car"
    return "movable_object.barrier"


@functools.cache
def _vehicle_class() -> type:
    """highway-env's Vehicle, imported once (`category_of` runs for every road user at every step)."""
    from highway_env.vehicle.kinematics import Vehicle

    return Vehicle


class SceneTracker:
    """Follows one highway-env environment: records every object's state, builds Scenes for any vehicle.

    Call `observe()` once after each reset and step (it is cheap when called twice at the same time),
    then `scene(vehicle)` for the ego (default) or any other vehicle of the road, or `frame(vehicle)` for its
    light TraceFrame (what the closed-loop metrics need, without a Scene); or `observe_frame()` instead of
    `observe()` for the ego's frame of that step, built later with the episode's others.
    """

    def __init__(self, env, backfill: bool = True) -> None:
        self.env = env
        self.backfill = backfill
        self.history = History()
        self._lanes = _LaneCache()
        self._geometry: _RoadGeometry | None = None  # world-frame lanes of the current network, for `frame`
        self._tokens: dict[object, int] = {}
        self._last_t: float | None = None
        self._observed: tuple[list, np.ndarray, list] | None = None  # the last observe's objects, states, tokens

    def token_of(self, obj) -> int:
        """A stable integer id per object, in order of first appearance (deterministic for a seed)."""
        if obj not in self._tokens:
            self._tokens[obj] = len(self._tokens)
        return self._tokens[obj]

    def observe(self) -> None:
        u = self.env.unwrapped
        t = sim_time_s(u)
        reset = self._last_t is not None and t < self._last_t - 1e-9 or u.steps == 0
        if reset:
            self.history.clear()
            self._tokens.clear()
        self._last_t = t
        objs = list(u.road.vehicles) + list(u.road.objects)
        state = road_users_state(objs)  # (N, 6), which `observe_frame`'s frame shares
        keys = [self.token_of(obj) for obj in objs]
        self._observed = objs, state, keys
        if not objs:
            return
        # every object's world pose in one array operation (the conversions are per element: the same values)
        world_xy = hw_to_world_xy(state[:, :2])  # (N, 2)
        world_yaw = hw_to_world_yaw(state[:, 2])  # (N,)
        if not (reset and self.backfill):
            self.history.record_all(t, keys, world_xy.tolist(), world_yaw.tolist())
            return
        for key, xy, yaw, speed in zip(keys, world_xy.tolist(), world_yaw.tolist(), state[:, 3].tolist()):
            # highway-env spawns vehicles already moving but without a past: assume they drove the last
            # HISTORY_S at their current speed and heading (constant velocity), so the first policy steps
            # see a full 2 s history instead of a vehicle that seems to have just appeared
            back = HISTORY_S + 0.5
            back_xy = np.array(xy) - back * speed * np.array([np.cos(yaw), np.sin(yaw)])
            self.history.record(t - back, key, back_xy, yaw)
            self.history.record(t, key, xy, yaw)

    def scene(self, vehicle=None) -> Scene:
        u = self.env.unwrapped
        vehicle = self._vehicle(vehicle, "scene")
        self._geometry = _RoadGeometry.of(u.road.network, self._geometry)
        return vehicle_scene(u.road, vehicle, self.history, sim_time_s(u), self.token_of, self._lanes, self._geometry)

    def frame(self, vehicle=None) -> TraceFrame:
        """The TraceFrame of the ego (default) or any vehicle now: `simeval.metric.scene_frame(self.scene(vehicle))`
        without building the Scene (no history, raster window or map polygons), for the metrics at every step."""
        vehicle = self._vehicle(vehicle, "frame")
        return self.build_frames([frame_state(self.env.unwrapped.road, vehicle, self.token_of)])[0]

    def observe_frame(self) -> PendingFrame:
        """`observe()`, and the ego's TraceFrame of this instant as a `simeval.metric.PendingFrame`: its state copied
        now (sharing observe's read of every road user), the frame built when first read, with the episode's other
        pending frames in one pass (`build_frames`); the same frame as `frame()` now."""
        self.observe()
        vehicle = self._vehicle(None, "observe_frame")
        return PendingFrame(frame_state(self.env.unwrapped.road, vehicle, observed=self._observed), self.build_frames)

    def build_frames(self, states: Sequence[FrameState]) -> list[TraceFrame]:
        """The TraceFrames of FrameStates (`vehicle_frames`, one pass per run of states on one road network), with
        the lanes kept for the current network."""
        frames: list[TraceFrame] = []
        start = 0
        for stop in range(1, len(states) + 1):
            if stop == len(states) or states[stop].network is not states[start].network:
                self._geometry = _RoadGeometry.of(states[start].network, self._geometry)
                frames.extend(vehicle_frames(states[start:stop], self._geometry, self._lanes))
                start = stop
        return frames

    def world_map(self) -> WorldMap:
        """The road the frames are measured against (`frame`'s lanes and drivable area), world frame."""
        road = self.env.unwrapped.road
        self._geometry = _RoadGeometry.of(road.network, self._geometry)
        return self._geometry.world_map()

    def _vehicle(self, vehicle, caller: str):
        vehicle = vehicle if vehicle is not None else self.env.unwrapped.vehicle
        if vehicle is None:
            raise ValueError(f"SceneTracker.{caller}: the environment has no controlled vehicle; reset it first")
        return vehicle


def vehicle_scene(road, vehicle, history: History | None = None, now_s: float = 0.0, token_of=None,
                  lane_cache: _LaneCache | None = None, geometry: _RoadGeometry | None = None) -> Scene:
    """The Scene seen from `vehicle` on a highway-env `road` (history optional: no past without it); `lane_cache`
    and `geometry`: the network's lane samples and drivable area kept from an earlier call (built when None)."""
    token_of = token_of or (lambda obj: id(obj))
    history = history or History()
    pose = vehicle_pose(vehicle)
    network = road.network
    on_lane = _current_s(network, vehicle)
    current_stretch = [] if on_lane is None else [(on_lane[1], on_lane[0], on_lane[2] - WINDOW_BEHIND_M,
                                                   on_lane[2] + WINDOW_AHEAD_M)]  # sampled with the long lanes
    samples = (lane_cache or _LaneCache()).lanes(network, vehicle.position, current_stretch)
    cur = samples.pop() if current_stretch else None

    past_w, past_yaw_w = history.past(token_of(vehicle), now_s)
    target = TargetAgent(
        category=category_of(vehicle), speed_mps=float(vehicle.speed), accel_mps2=accel_mps2(vehicle),
        yaw_rate_radps=yaw_rate_radps(vehicle), length_m=float(vehicle.LENGTH), width_m=float(vehicle.WIDTH),
        past_xy=world_to_agent(past_w, pose).reshape(-1, 2), past_yaw_rad=np.atleast_1d(yaw_world_to_agent(past_yaw_w, pose)),
    )

    current, outgoing = _current_and_outgoing(network, on_lane, cur, pose)
    nearby = [lane for sample in samples for lane in _window_lanes(sample, pose)]

    agents = []
    others = [obj for obj in list(road.vehicles) + list(road.objects) if obj is not vehicle]
    if others:  # the road users that may be near the window, in one array pass with 1 mm to spare; each is then
        # moved and tested alone, as the Scene always did (a (2,) @ (2, 2) product can round unlike a row of (K, 2))
        all_xy = world_to_agent(hw_to_world_xy(np.array([obj.position for obj in others], dtype=np.float64)), pose)
        others = [others[k] for k in np.flatnonzero(_agent_near_window(all_xy, AGENT_MARGIN_M + 1e-3)).tolist()]
    for obj in others:
        xy = world_to_agent(hw_to_world_xy(obj.position), pose)
        if not _agent_near_window(xy):
            continue
        p_xy, p_yaw = history.past(token_of(obj), now_s)
        agents.append(OtherAgent(
            category=category_of(obj), xy=xy, yaw_rad=float(yaw_world_to_agent(hw_to_world_yaw(obj.heading), pose)),
            length_m=float(obj.LENGTH), width_m=float(obj.WIDTH),
            past_xy=world_to_agent(p_xy, pose).reshape(-1, 2), past_yaw_rad=np.atleast_1d(yaw_world_to_agent(p_yaw, pose)),
            speed_mps=float(obj.speed), token=str(token_of(obj)),
        ))
    drivable = _drivable(_RoadGeometry.of(network, geometry).drivable, pose)
    return Scene(target=target, pose=pose, current_lane=current, outgoing_lanes=tuple(outgoing),
                 nearby_lanes=tuple(nearby), agents=tuple(agents), map=drivable)


def _successors(network, index: tuple, lane) -> list[tuple[tuple, object]]:
    """(index, lane) of the lanes continuing `lane` (at `index`): those starting within max(1.5 m, half its width)
    of its end."""
    end = lane.position(lane.length, 0.0)
    _from, _to, _ = index
    return [((_to, nxt, k), cand) for nxt, lanes in network.graph.get(_to, {}).items() for k, cand in enumerate(lanes)
            if np.linalg.norm(cand.position(0.0, 0.0) - end) <= max(1.5, lane.width_at(lane.length) / 2)]


def _current_s(network, vehicle) -> tuple[tuple, object, float] | None:
    """(lane index, lane, longitudinal coordinate [m] of the vehicle on it), None without a lane."""
    index = getattr(vehicle, "lane_index", None)
    if index is None:
        return None
    lane = network.get_lane(index)
    return index, lane, float(lane.local_coordinates(vehicle.position)[0])


def _current_and_outgoing(network, on_lane: tuple[tuple, object, float] | None, cur: LaneSample | None, pose: Pose
                          ) -> tuple[Lane | None, list[Lane]]:
    """The Scene's current lane (`cur`: the stretch s0 - WINDOW_BEHIND_M .. s0 + WINDOW_AHEAD_M of the vehicle's lane,
    `on_lane` = `_current_s`) and the lanes continuing it when its end is near."""
    if on_lane is None:
        return None, []
    index, lane, s0 = on_lane
    current = Lane(cur.token, world_to_agent(cur.centre, pose), width_m=cur.width_m) if len(cur.centre) >= 2 else None
    outgoing: list[Lane] = []
    if lane.length - s0 > OUTGOING_LOOKAHEAD_M:
        return current, outgoing
    for idx, cand in _successors(network, index, lane):
        smp = sample_lane(cand, idx, 0.0, OUTGOING_LOOKAHEAD_M)
        if len(smp.centre) >= 2:
            outgoing.append(Lane(smp.token, world_to_agent(smp.centre, pose), width_m=smp.width_m))
    return current, outgoing


# ---------------------------------------------------------------- light frames (no Scene)


class _RoadGeometry:
    """A road network's lanes as world-frame shapely geometry, built once per network (highway-env builds a new
    one at each reset; its lanes do not move within an episode): each lane's centreline and lane polygon
    (the centreline buffered by half the lane's own width with flat ends, simeval/metric/__init__.py's deviation 1) and the drivable
    area (the union of the lanes' simplified footprints, which every Scene's map is cut from). A StraightLane is
    sampled at its two ends only: the same line as a Scene's 1 m samples, without a 10 km lane's 10 000 vertices in
    every distance query.
    """

    def __init__(self, network) -> None:
        from highway_env.road.lane import StraightLane

        self.network = network
        self.indices = [(_from, _to, _id) for _from, to_dict in network.graph.items() for _to, lanes in to_dict.items()
                        for _id in range(len(lanes))]
        self.order = {idx: k for k, idx in enumerate(self.indices)}
        samples = []
        # a straight lane's start, direction and lateral direction (highway-env's `position` terms) [m]
        self._straight: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._successors: dict[tuple, list[tuple]] = {}  # `successors`, found when first asked
        for idx in self.indices:
            lane = network.get_lane(idx)
            straight = type(lane) is StraightLane  # SineLane is a StraightLane subclass, and curved
            samples.append(sample_lane(lane, idx, step_m=float(lane.length) if straight else LANE_RESOLUTION_M))
            if straight:
                self._straight[idx] = (lane.start, lane.direction, lane.direction_lateral)
        self.centrelines = np.array([shapely.LineString(smp.centre) for smp in samples], dtype=object)
        self.polygons = shapely.buffer(self.centrelines, [lane_half_width_m(smp.width_m) for smp in samples],
                                       cap_style="flat")
        shapely.prepare(self.polygons)
        footprints = [f for f in (_footprint(smp.left, smp.right) for smp in samples) if f is not None]
        area = shapely.union_all([shapely.simplify(f, FOOTPRINT_SIMPLIFY_M) for f in footprints]) if footprints else None
        self.drivable = None if area is None or area.is_empty else area
        if self.drivable is not None:
            shapely.prepare(self.drivable)

    @classmethod
    def of(cls, network, cached: _RoadGeometry | None = None) -> _RoadGeometry:
        """`cached` when it is this network's, else the network's geometry built anew."""
        return cached if cached is not None and cached.network is network else cls(network)

    def world_map(self) -> WorldMap:
        """These lanes' centrelines (by lane_token) and drivable area as a WorldMap."""
        return WorldMap(lanes=tuple((lane_token(idx), shapely.get_coordinates(line))
                                    for idx, line in zip(self.indices, self.centrelines)), drivable=self.drivable)

    def lane_centres(self, stretches: Sequence[tuple[tuple, object, float, float]]) -> list[np.ndarray]:
        """`lane_centre(lane, s_from, s_to)` (N, 2) [m] of each (index, lane, s_from, s_to) of this network's lanes;
        the straight lanes' from their kept terms in one array pass (`_straight_positions`, lateral offset 0)."""
        pieces: list[np.ndarray | None] = [None] * len(stretches)
        straight = []  # the stretches of straight lanes, computed together below
        for k, (index, lane, s_from, s_to) in enumerate(stretches):
            if index in self._straight:
                straight.append(k)
            else:
                pieces[k] = lane_centre(lane, s_from, s_to)
        if straight:
            stations = [_stations(lane, s_from, s_to, LANE_RESOLUTION_M) for _, lane, s_from, s_to in
                        (stretches[k] for k in straight)]
            xy = _straight_positions([self._straight[stretches[k][0]] for k in straight], stations,
                                     [np.zeros_like(st) for st in stations])  # (N', 2)
            for k, part in zip(straight, np.split(xy, np.cumsum([len(st) for st in stations])[:-1])):
                pieces[k] = part
        return pieces

    def lane_centre(self, index: tuple, lane, s_from: float, s_to: float) -> np.ndarray:
        """`lane_centre(lane, s_from, s_to)` of this network's lane at `index` (`lane_centres` of one)."""
        return self.lane_centres([(index, lane, s_from, s_to)])[0]

    def corner_distances_m(self, corners: np.ndarray) -> np.ndarray:
        """(..., 4) [m] distance of each corner (..., 4, 2) to the drivable area: 0 inside, inf without one."""
        if self.drivable is None:
            return np.full(corners.shape[:-1], np.inf)
        return shapely.distance(shapely.points(corners), self.drivable)

    def successors(self, index: tuple) -> list[tuple]:
        """The indices of the lanes continuing this network's lane at `index` (`_successors`), found once per lane."""
        if index not in self._successors:
            self._successors[index] = [idx for idx, _ in _successors(self.network, index, self.network.get_lane(index))]
        return self._successors[index]

    def ego_lanes(self, centres_xy: np.ndarray, corners: np.ndarray, corner_in_drivable: np.ndarray,
                  currents: Sequence[tuple | None], successors: Sequence[Sequence[tuple]]
                  ) -> tuple[list[bool], list[tuple | None]]:
        """Per frame of T (centres (T, 2) [m], corners (T, 4, 2) [m], corner_in_drivable (T, 4), each frame's current
        lane and its successors): the ego box is within one lane, and the index of the lane containing its centre
        or None, by simeval/metric/frames.py's rule for a Scene (deviations 1-2): all corners (that lie in the
        drivable area) in one lane, or each in the current lane or in one of its `successors` (given only near the
        current lane's end); the current lane contains the centre first, else the nearest centreline among the
        successors, then all lanes. One GEOS call per test for all T frames (each element computed alone)."""
        t = len(centres_xy)
        if not self.indices:
            return [False] * t, [None] * t
        inside = shapely.intersects_xy(self.polygons[:, None], corners[None, ..., 0].reshape(1, -1),
                                       corners[None, ..., 1].reshape(1, -1)).reshape(-1, t, 4)  # (M, T, 4)
        inside &= corner_in_drivable[None]
        within = inside.all(axis=2).any(axis=0).tolist()  # (T,)
        holds = shapely.intersects_xy(self.polygons[:, None], centres_xy[None, :, 0], centres_xy[None, :, 1])  # (M, T)
        lanes: list[tuple | None] = [None] * t
        off_current = []  # the frames whose current lane does not hold the centre
        for k, current in enumerate(currents):
            if not within[k] and current is not None:
                cur = inside[self.order[current], k]
                within[k] = any(bool((cur | inside[self.order[nxt], k]).all()) for nxt in successors[k])
            if current is not None and holds[self.order[current], k]:
                lanes[k] = current
            else:
                off_current.append(k)
        if off_current:
            d = shapely.distance(self.centrelines[:, None], shapely.points(centres_xy[off_current])[None])  # (M, T')
            for j, k in enumerate(off_current):
                candidates = list(successors[k]) + self.indices  # a Scene's order: outgoing lanes, then nearby ones
                held = [(float(d[self.order[idx], j]), n, idx) for n, idx in enumerate(candidates)
                        if holds[self.order[idx], k]]
                lanes[k] = min(held)[2] if held else None
        return within, lanes


def road_users_state(objs: Sequence) -> np.ndarray:
    """(N, 6) highway-env x, y [m] (y down the screen), heading [rad], speed [m/s], length, width [m] of N road
    objects, read in one loop (the position as floats: `tolist`)."""
    return np.array([(*obj.position.tolist(), obj.heading, obj.speed, obj.LENGTH, obj.WIDTH) for obj in objs],
                    dtype=np.float64).reshape(-1, 6)


@dataclass(frozen=True)
class FrameState:
    """What the light TraceFrame of one vehicle reads from highway-env at one instant, copied then (`frame_state`):
    `vehicle_frames` builds the frames of many instants from these in one pass, at any later time.

    network:        the road network then (highway-env builds a new one at each reset).
    x_m, y_m:       [m] the vehicle's highway-env position (y down the screen).
    heading_rad:    [rad] its highway-env heading (clockwise on screen).
    speed_mps, accel_mps2, yaw_rate_radps: [m/s], [m/s^2], [rad/s] (counter-clockwise): its speed, the acceleration
                    it applies (`accel_mps2`) and its yaw rate (`yaw_rate_radps`).
    length_m, width_m: [m] its box.
    lane_index:     its highway-env lane index, None without one.
    objects:        (K,) every road object (highway-env's: their categories), the vehicle's own row included.
    objects_state:  (K, 6) their `road_users_state`.
    objects_tokens: (K,) their tokens.
    own_row:        the vehicle's own row in them, -1 where it is none of them.
    """

    network: object
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    accel_mps2: float
    yaw_rate_radps: float
    length_m: float
    width_m: float
    lane_index: tuple | None
    objects: Sequence
    objects_state: np.ndarray
    objects_tokens: Sequence
    own_row: int


def frame_state(road, vehicle, token_of=None, observed: tuple[list, np.ndarray, list] | None = None) -> FrameState:
    """The FrameState of `vehicle` on a highway-env `road` now; observed: (every road object, their
    `road_users_state`, their tokens) read at this instant already (`SceneTracker.observe`; kept, not copied),
    else read here."""
    if observed is None:
        token_of = token_of or (lambda obj: id(obj))
        objs = list(road.vehicles) + list(road.objects)
        observed = objs, road_users_state(objs), [token_of(obj) for obj in objs]
    objs, state, tokens = observed
    x, y = np.asarray(vehicle.position, dtype=np.float64).tolist()
    return FrameState(
        network=road.network, x_m=x, y_m=y, heading_rad=float(vehicle.heading), speed_mps=float(vehicle.speed),
        accel_mps2=accel_mps2(vehicle), yaw_rate_radps=yaw_rate_radps(vehicle),
        length_m=float(vehicle.LENGTH), width_m=float(vehicle.WIDTH), lane_index=getattr(vehicle, "lane_index", None),
        objects=objs, objects_state=state, objects_tokens=tokens,
        own_row=next((k for k, obj in enumerate(objs) if obj is vehicle), -1))


# [m] the near-window test of all frames' road users in one pass is decided alone where it is this far from the edge
_NEAR_MARGIN_SPARE_M = 1e-3


def _near_window(world_xy: np.ndarray, frame_of: np.ndarray, bounds: np.ndarray, ego_xy: np.ndarray,
                 ego_yaw: np.ndarray) -> np.ndarray:
    """(N,) bool: the road users at world positions (N, 2) [m] near the Scene window of their frame's ego (frame_of
    (N,), each frame's rows bounds[k]:bounds[k + 1]; ego_xy (T, 2) [m], ego_yaw (T,) [rad]), as
    `_agent_near_window(world_to_agent(xy, pose))` decides for one frame's (K, 2) rows: in one pass for all frames,
    with world_to_agent's rotation written out per element; a frame with a road user within 1 mm of the edge on
    that pass (where a matrix product's rounding could decide) is tested by world_to_agent itself."""
    theta = np.pi / 2 - ego_yaw  # (T,) world_to_agent's rotation angle
    c, s = np.cos(theta)[frame_of], np.sin(theta)[frame_of]  # (N,)
    d = world_xy - ego_xy[frame_of]  # (N, 2)
    agent = np.empty_like(d)
    agent[:, 0], agent[:, 1] = d[:, 0] * c - d[:, 1] * s, d[:, 0] * s + d[:, 1] * c
    near = _agent_near_window(agent, AGENT_MARGIN_M - _NEAR_MARGIN_SPARE_M)
    unsure = near != _agent_near_window(agent, AGENT_MARGIN_M + _NEAR_MARGIN_SPARE_M)
    for k in np.unique(frame_of[unsure]).tolist():
        rows = slice(bounds[k], bounds[k + 1])
        pose = Pose(float(ego_xy[k, 0]), float(ego_xy[k, 1]), float(ego_yaw[k]))
        near[rows] = _agent_near_window(world_to_agent(world_xy[rows], pose))
    return near


def _tracks(states: Sequence[FrameState], ego_xy: np.ndarray, ego_yaw: np.ndarray) -> list[TrackBoxes]:
    """Per frame, every road user but the ego a Scene seen from it would hold (near its window), world frame: all
    frames' road users in one array pass (the near-window test, the finite check, the conversions: each per
    element, as for one frame), then split into each frame's TrackBoxes."""
    counts = [len(st.objects) for st in states]
    bounds = np.concatenate([[0], np.cumsum(counts)])  # frame k's rows: bounds[k]:bounds[k + 1]
    own = np.array([bounds[k] + st.own_row for k, st in enumerate(states) if st.own_row >= 0], dtype=np.intp)
    if bounds[-1] == len(own):  # no road user but the vehicles themselves
        return [TrackBoxes() for _ in states]
    state = np.concatenate([st.objects_state for st in states])  # (N, 6)
    frame_of = np.repeat(np.arange(len(states)), counts)  # (N,)
    xy = hw_to_world_xy(state[:, :2])  # (N, 2)
    near = _near_window(xy, frame_of, bounds, ego_xy, ego_yaw)  # a NaN position is never near
    near[own] = False  # the vehicle's own row
    held = np.flatnonzero(near)
    state, held_frame = state[held], frame_of[held]  # (H, 6), (H,)
    row = held - bounds[held_frame]  # (H,) each held row's index in its frame
    if not all_finite(state):
        bad = np.flatnonzero(~np.isfinite(state).all(axis=1))
        k = int(held_frame[bad[0]])
        tokens = [str(states[k].objects_tokens[r]) for r in row[bad[held_frame[bad] == k]].tolist()]
        raise ValueError(f"_tracks: road users {tokens} have a non-finite position, heading, speed or size")
    yaw = np.atleast_1d(hw_to_world_yaw(state[:, 2]))  # (H,)
    velocity = np.empty((len(state), 2))  # (H, 2) [m/s]: speed * (cos, sin), each from a contiguous array as before
    velocity[:, 0], velocity[:, 1] = np.cos(yaw), np.sin(yaw)
    velocity *= state[:, 3, None]
    xy = xy[held]
    cuts = np.searchsorted(held_frame, np.arange(len(states) + 1)).tolist()  # frame k's held rows: cuts[k]:cuts[k + 1]
    out = []
    for k, st in enumerate(states):
        if counts[k] == (st.own_row >= 0):  # no road user but the vehicle
            out.append(TrackBoxes())
            continue
        a, b = cuts[k], cuts[k + 1]
        rows = row[a:b].tolist()
        out.append(TrackBoxes.of_checked_arrays(
            tokens=tuple(str(st.objects_tokens[r]) for r in rows),
            categories=tuple(category_of(st.objects[r]) for r in rows),
            xy_m=xy[a:b], yaw_rad=yaw[a:b], length_m=state[a:b, 4], width_m=state[a:b, 5], velocity_mps=velocity[a:b]))
    return out


def vehicle_frames(states: Sequence[FrameState], geometry: _RoadGeometry | None = None,
                   lane_cache: _LaneCache | None = None) -> list[TraceFrame]:
    """The TraceFrames of FrameStates on one road network (T of them, any instants), without a Scene: each equal (to
    float rounding) to `simeval.metric.scene_frame(vehicle_scene(...))` at its instant, and bit for bit the frame
    built from its state alone (every array operation is per element; the GEOS tests and distances of all T frames
    are one call each). Its lane centreline is the one the Scene would hold: the current lane's or a successor's
    stretch as `_current_and_outgoing` samples it, or for another lane its piece inside the Scene window (from
    `lane_cache`'s sample, "#k"-suffixed tokens included)."""
    if not states:
        return []
    network = states[0].network
    if any(st.network is not network for st in states):
        raise ValueError("vehicle_frames: the states are of more than one road network; build each network's apart")
    geometry = _RoadGeometry.of(network, geometry)
    t = len(states)
    position_hw = np.array([(st.x_m, st.y_m) for st in states])  # (T, 2)
    xy = hw_to_world_xy(position_hw)  # (T, 2)
    yaw = hw_to_world_yaw(np.array([st.heading_rad for st in states]))  # (T,)
    length = np.array([st.length_m for st in states])  # (T,)
    width = np.array([st.width_m for st in states])
    corners = box_corners(xy, yaw, length, width)  # (T, 4, 2) front-left, rear-left, rear-right, front-right
    dist = geometry.corner_distances_m(corners)  # (T, 4)
    currents: list[tuple | None] = [None] * t
    successors: list[list[tuple]] = [[] for _ in range(t)]
    stretches = []  # each current lane's stretch, as the Scene's current lane
    for k, st in enumerate(states):
        if st.lane_index is None:
            continue
        lane = network.get_lane(st.lane_index)
        s0 = float(lane.local_coordinates(position_hw[k])[0])
        currents[k] = st.lane_index
        stretches.append((st.lane_index, lane, s0 - WINDOW_BEHIND_M, s0 + WINDOW_AHEAD_M))
        if lane.length - s0 <= OUTGOING_LOOKAHEAD_M:
            successors[k] = geometry.successors(st.lane_index)
    on_lane = [k for k in range(t) if currents[k] is not None]
    current_xy: list[np.ndarray | None] = [None] * t
    heading: list[float | None] = [None] * t
    if on_lane:
        centres = geometry.lane_centres(stretches)
        bounds = np.concatenate([[0], np.cumsum([len(c) for c in centres])])
        for k, c, h in zip(on_lane, centres, lane_headings_rad(np.concatenate(centres), bounds, xy[on_lane])):
            current_xy[k], heading[k] = c, h
    within, centre_index = geometry.ego_lanes(xy, corners, dist <= 0.0, currents, successors)
    lane_tokens: list[str | None] = [None] * t
    lane_xy: list[np.ndarray | None] = [None] * t
    for k, st in enumerate(states):
        current, index = currents[k], centre_index[k]
        if index is not None and index == current:
            lane_tokens[k], lane_xy[k] = lane_token(current), current_xy[k]
        elif index in successors[k]:
            lane_tokens[k] = lane_token(index)
            lane_xy[k] = geometry.lane_centre(index, network.get_lane(index), 0.0,
                                              OUTGOING_LOOKAHEAD_M)  # as a Scene's outgoing lane
        elif index is not None:
            pose = Pose(float(xy[k, 0]), float(xy[k, 1]), float(yaw[k]))
            sample = (lane_cache or _LaneCache()).sample(network, index, network.get_lane(index), position_hw[k])
            piece = min(_window_lanes(sample, pose),
                        key=lambda ln: shapely.LineString(ln.points).distance(shapely.Point(0, 0)))
            lane_tokens[k], lane_xy[k] = piece.token, agent_to_world(piece.points, pose)
    return TraceFrame.many(
        ego_length_m=length, ego_width_m=width, ego_xy_m=xy, ego_yaw_rad=yaw,
        ego_speed_mps=[st.speed_mps for st in states], ego_accel_mps2=[st.accel_mps2 for st in states],
        ego_yaw_rate_radps=[st.yaw_rate_radps for st in states], tracks=_tracks(states, xy, yaw),
        ego_corner_drivable_distance_m=dist, ego_within_one_lane=within, ego_lane_token=lane_tokens,
        ego_lane_xy_m=lane_xy, current_lane_heading_rad=heading)


def vehicle_frame(road, vehicle, token_of=None, geometry: _RoadGeometry | None = None,
                  lane_cache: _LaneCache | None = None) -> TraceFrame:
    """The TraceFrame of `vehicle` on a highway-env `road` now, without a Scene: `vehicle_frames` of its
    `frame_state`."""
    return vehicle_frames([frame_state(road, vehicle, token_of)], geometry, lane_cache)[0]
