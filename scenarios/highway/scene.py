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
lanes' footprints (centre +- width_at(s) / 2). The past positions come from a
`History` recorded at each observation and resampled to 2 Hz.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from scenarios.highway.envs import sim_time_s
from simeval import dynamics
from simeval.geometry import LANE_RESOLUTION_M, polyline_lengths, world_to_agent, wrap_angle, yaw_world_to_agent
from simeval.representations import DEFAULT_CONFIG
from simeval.scene import HISTORY_HZ, HISTORY_S, Lane, MapLayers, OtherAgent, Pose, Scene, TargetAgent

# Scene window [m] in the agent frame: the raster's extent plus a margin, so boxes and lanes at its edge are kept
WINDOW_MARGIN_M = 5.0
WINDOW_HALF_WIDTH_M = max(DEFAULT_CONFIG.meters_left, DEFAULT_CONFIG.meters_right) + WINDOW_MARGIN_M  # 30 m
WINDOW_AHEAD_M = DEFAULT_CONFIG.meters_ahead + WINDOW_MARGIN_M  # 45 m
WINDOW_BEHIND_M = DEFAULT_CONFIG.meters_behind + WINDOW_MARGIN_M  # 15 m
OUTGOING_LOOKAHEAD_M = 40.0  # [m] how far ahead a lane end must be for its successors to count as outgoing
LONG_LANE_M = 500.0  # [m] lanes longer than this are sampled only around the vehicle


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
    x, y = hw_to_world_xy(vehicle.position)
    return Pose(x, y, float(hw_to_world_yaw(vehicle.heading)))


def yaw_rate_radps(vehicle) -> float:
    """[rad/s] counter-clockwise yaw rate of a highway-env kinematic vehicle from its current steering
    (the bicycle of `simeval.dynamics`, which is highway-env's)."""
    action = getattr(vehicle, "action", None) or {}
    steering_clockwise = float(action.get("steering", 0.0))  # highway-env's own screen convention
    return dynamics.yaw_rate_radps(float(vehicle.speed), -steering_clockwise, float(vehicle.LENGTH))


# ---------------------------------------------------------------- history


class History:
    """Timestamped world states of every tracked object, resampled to 2 Hz on demand.

    Records arrive at each observation (any rate); `past(key, now)` interpolates the
    positions at now - 0.5 s, now - 1 s, ... now - 2 s that lie inside the record.
    """

    def __init__(self, seconds: float = HISTORY_S, hz: float = HISTORY_HZ) -> None:
        self.seconds, self.hz = seconds, hz
        self._tracks: dict[int, list[tuple[float, float, float, float]]] = {}

    def clear(self) -> None:
        self._tracks.clear()

    def record(self, t_s: float, key: int, xy, yaw_rad: float) -> None:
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
        track = self._tracks.get(key)
        if not track:
            return np.zeros((0, 2)), np.zeros(0)
        arr = np.array(track)  # (N, 4): t, x, y, yaw
        times = now_s - np.arange(int(round(self.seconds * self.hz)), 0, -1) / self.hz  # oldest first
        times = times[times >= arr[0, 0] - 1e-6]
        if len(times) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        xy = np.stack([np.interp(times, arr[:, 0], arr[:, 1]), np.interp(times, arr[:, 0], arr[:, 2])], axis=1)
        yaw_unwrapped = np.unwrap(arr[:, 3])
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

    @property
    def token(self) -> str:
        return f"{self.index[0]}->{self.index[1]}:{self.index[2]}"


def _positions(lane, s: np.ndarray, lateral: np.ndarray) -> np.ndarray:
    """(N, 2) highway-env positions of (s, lateral) pairs on a lane."""
    from highway_env.road.lane import StraightLane

    if isinstance(lane, StraightLane):
        # StraightLane / SineLane.position is numpy arithmetic on (s, lateral): one call for all samples
        return np.asarray(lane.position(s[:, None], lateral[:, None]), dtype=np.float64)
    return np.array([lane.position(si, li) for si, li in zip(s, lateral)], dtype=np.float64)


def sample_lane(lane, index: tuple, s_from: float | None = None, s_to: float | None = None,
                step_m: float = LANE_RESOLUTION_M) -> LaneSample:
    """Sample a highway-env lane every `step_m` of arc length between s_from and s_to (default: whole lane).

    StraightLane and CircularLane are parametrized by arc length already; for the others (SineLane,
    PolyLane, ...) the longitudinal coordinate is not arc length, so the centreline is traced densely
    first and the samples are placed every `step_m` along it.
    """
    from highway_env.road.lane import CircularLane, StraightLane

    lo = 0.0 if s_from is None else max(0.0, s_from)
    hi = float(lane.length) if s_to is None else min(float(lane.length), s_to)
    if hi <= lo:
        hi = min(float(lane.length), lo + step_m)
        lo = max(0.0, hi - step_m)
    if type(lane) in (StraightLane, CircularLane):
        s = np.append(np.arange(lo, hi, step_m), hi)
    else:
        dense_s = np.append(np.arange(lo, hi, step_m / 8), hi)
        arc = polyline_lengths(_positions(lane, dense_s, np.zeros_like(dense_s)))
        stations = np.append(np.arange(0.0, arc[-1], step_m), arc[-1])
        s = np.interp(stations, arc, dense_s)
    half = np.array([lane.width_at(si) for si in s]) / 2.0
    # highway-env's lateral axis points right of travel: -half is the left border
    return LaneSample(index, s, hw_to_world_xy(_positions(lane, s, np.zeros_like(s))),
                      hw_to_world_xy(_positions(lane, s, -half)), hw_to_world_xy(_positions(lane, s, half)))


class _LaneCache:
    """Samples of a road network's short lanes, computed once per network."""

    def __init__(self) -> None:
        self._network = None
        self._samples: dict[tuple, LaneSample] = {}

    def lanes(self, network, position_hw: np.ndarray) -> list[LaneSample]:
        if network is not self._network:
            self._network, self._samples = network, {}
        out = []
        for _from, to_dict in network.graph.items():
            for _to, lanes in to_dict.items():
                for _id, lane in enumerate(lanes):
                    idx = (_from, _to, _id)
                    if lane.length > LONG_LANE_M:
                        s0 = lane.local_coordinates(position_hw)[0]
                        reach = WINDOW_AHEAD_M + WINDOW_HALF_WIDTH_M + 10.0
                        out.append(sample_lane(lane, idx, s0 - reach, s0 + reach))
                    else:
                        if idx not in self._samples:
                            self._samples[idx] = sample_lane(lane, idx)
                        out.append(self._samples[idx])
        return out


def _inside_window(xy: np.ndarray) -> np.ndarray:
    return (np.abs(xy[:, 0]) <= WINDOW_HALF_WIDTH_M) & (xy[:, 1] <= WINDOW_AHEAD_M) & (xy[:, 1] >= -WINDOW_BEHIND_M)


def _runs(mask: np.ndarray) -> list[slice]:
    """Contiguous True runs of a boolean mask, as slices."""
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append(slice(start, i))
            start = None
    if start is not None:
        out.append(slice(start, len(mask)))
    return out


def _window_lanes(sample: LaneSample, pose: Pose) -> list[Lane]:
    pts = world_to_agent(sample.centre, pose)
    runs = [r for r in _runs(_inside_window(pts)) if r.stop - r.start >= 2]
    return [Lane(sample.token if len(runs) == 1 else f"{sample.token}#{k}", pts[r]) for k, r in enumerate(runs)]


def _ring(coords) -> np.ndarray:
    arr = np.asarray(coords, dtype=np.float64)
    return arr[:-1] if len(arr) > 1 and np.allclose(arr[0], arr[-1]) else arr


def _drivable(samples: list[LaneSample], pose: Pose) -> MapLayers:
    window = box(-WINDOW_HALF_WIDTH_M, -WINDOW_BEHIND_M, WINDOW_HALF_WIDTH_M, WINDOW_AHEAD_M)
    polys = []
    for sample in samples:
        left = world_to_agent(sample.left, pose)
        right = world_to_agent(sample.right, pose)
        ring = np.concatenate([left, right[::-1]])
        if len(ring) < 4:
            continue
        poly = Polygon(ring)
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        if poly.intersects(window):
            # straight stretches collapse to a few vertices (2 cm tolerance), which makes the union cheap
            polys.append(shapely.simplify(poly, 0.02))
    if not polys:
        return MapLayers()
    area = shapely.union_all(polys).intersection(window)
    exteriors, holes = [], []
    for geom in getattr(area, "geoms", [area]):
        if not isinstance(geom, Polygon) or geom.is_empty or geom.area < 1e-6:
            continue
        exteriors.append(_ring(geom.exterior.coords))
        holes.extend(_ring(r.coords) for r in geom.interiors)
    return MapLayers(drivable_area=tuple(e for e in exteriors if len(e) >= 3),
                     drivable_holes=tuple(h for h in holes if len(h) >= 3))


# ---------------------------------------------------------------- scenes


def category_of(obj) -> str:
    """nuScenes category of a highway-env road object."""
    from highway_env.vehicle.kinematics import Vehicle

    if isinstance(obj, Vehicle):
        return "vehicle.truck" if obj.LENGTH > 6.0 else "vehicle.car"
    return "movable_object.barrier"


class SceneTracker:
    """Follows one highway-env environment: records every object's state, builds Scenes for any vehicle.

    Call `observe()` once after each reset and step (it is cheap when called twice at the same time),
    then `scene(vehicle)` for the ego (default) or any other vehicle of the road.
    """

    def __init__(self, env, backfill: bool = True) -> None:
        self.env = env
        self.backfill = backfill
        self.history = History()
        self._lanes = _LaneCache()
        self._tokens: dict[object, int] = {}
        self._last_t: float | None = None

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
        for obj in list(u.road.vehicles) + list(u.road.objects):
            key, xy, yaw = self.token_of(obj), hw_to_world_xy(obj.position), float(hw_to_world_yaw(obj.heading))
            if reset and self.backfill:
                # highway-env spawns vehicles already moving but without a past: assume they drove the last
                # HISTORY_S at their current speed and heading (constant velocity), so the first policy steps
                # see a full 2 s history instead of a vehicle that seems to have just appeared
                back = HISTORY_S + 0.5
                speed = float(getattr(obj, "speed", 0.0))
                self.history.record(t - back, key, xy - back * speed * np.array([np.cos(yaw), np.sin(yaw)]), yaw)
            self.history.record(t, key, xy, yaw)

    def scene(self, vehicle=None) -> Scene:
        u = self.env.unwrapped
        vehicle = vehicle if vehicle is not None else u.vehicle
        if vehicle is None:
            raise ValueError("SceneTracker.scene: the environment has no controlled vehicle; reset it first")
        return vehicle_scene(u.road, vehicle, self.history, sim_time_s(u), self.token_of, self._lanes)


def vehicle_scene(road, vehicle, history: History | None = None, now_s: float = 0.0, token_of=None,
                  lane_cache: _LaneCache | None = None) -> Scene:
    """The Scene seen from `vehicle` on a highway-env `road` (history optional: no past without it)."""
    token_of = token_of or (lambda obj: id(obj))
    history = history or History()
    pose = vehicle_pose(vehicle)
    network = road.network
    samples = (lane_cache or _LaneCache()).lanes(network, vehicle.position)

    past_w, past_yaw_w = history.past(token_of(vehicle), now_s)
    accel = float((getattr(vehicle, "action", None) or {}).get("acceleration", 0.0))
    target = TargetAgent(
        category=category_of(vehicle), speed_mps=float(vehicle.speed), accel_mps2=accel,
        yaw_rate_radps=yaw_rate_radps(vehicle), length_m=float(vehicle.LENGTH), width_m=float(vehicle.WIDTH),
        past_xy=world_to_agent(past_w, pose).reshape(-1, 2), past_yaw_rad=np.atleast_1d(yaw_world_to_agent(past_yaw_w, pose)),
    )

    current, outgoing = _current_and_outgoing(network, vehicle, pose)
    nearby = [lane for sample in samples for lane in _window_lanes(sample, pose)]

    agents = []
    for obj in list(road.vehicles) + list(road.objects):
        if obj is vehicle:
            continue
        xy = world_to_agent(hw_to_world_xy(obj.position), pose)
        if not (abs(xy[0]) <= WINDOW_HALF_WIDTH_M + 10 and -WINDOW_BEHIND_M - 10 <= xy[1] <= WINDOW_AHEAD_M + 10):
            continue
        p_xy, p_yaw = history.past(token_of(obj), now_s)
        agents.append(OtherAgent(
            category=category_of(obj), xy=xy, yaw_rad=float(yaw_world_to_agent(hw_to_world_yaw(obj.heading), pose)),
            length_m=float(obj.LENGTH), width_m=float(obj.WIDTH),
            past_xy=world_to_agent(p_xy, pose).reshape(-1, 2), past_yaw_rad=np.atleast_1d(yaw_world_to_agent(p_yaw, pose)),
            speed_mps=float(obj.speed), token=str(token_of(obj)),
        ))
    return Scene(target=target, pose=pose, current_lane=current, outgoing_lanes=tuple(outgoing),
                 nearby_lanes=tuple(nearby), agents=tuple(agents), map=_drivable(samples, pose))


def _current_and_outgoing(network, vehicle, pose: Pose) -> tuple[Lane | None, list[Lane]]:
    index = getattr(vehicle, "lane_index", None)
    if index is None:
        return None, []
    lane = network.get_lane(index)
    s0 = lane.local_coordinates(vehicle.position)[0]
    cur = sample_lane(lane, index, s0 - WINDOW_BEHIND_M, s0 + WINDOW_AHEAD_M)
    current = Lane(cur.token, world_to_agent(cur.centre, pose)) if len(cur.centre) >= 2 else None
    outgoing: list[Lane] = []
    if lane.length - s0 > OUTGOING_LOOKAHEAD_M:
        return current, outgoing
    end = lane.position(lane.length, 0.0)
    _from, _to, _ = index
    for nxt, lanes in network.graph.get(_to, {}).items():
        for k, cand in enumerate(lanes):
            if np.linalg.norm(cand.position(0.0, 0.0) - end) > max(1.5, lane.width_at(lane.length) / 2):
                continue
            smp = sample_lane(cand, (_to, nxt, k), 0.0, OUTGOING_LOOKAHEAD_M)
            if len(smp.centre) >= 2:
                outgoing.append(Lane(smp.token, world_to_agent(smp.centre, pose)))
    return current, outgoing
