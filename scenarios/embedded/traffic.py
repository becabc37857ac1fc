"""Traffic on the embedded world: IDM car following, MOBIL lane changes, junction rules and pedestrians.

Vehicles follow their lane's centreline (the map's arcline paths) with the
Intelligent Driver Model (`simeval.idm`, the one law, with constants of their
own); they slow for curves (2.5 m/s^2 lateral), stop at stop signs, yield at junctions and roundabouts until the movements crossing
theirs are clear, stop for pedestrians on crosswalks, pick a random movement
at every junction and change lanes with MOBIL (mandatory at a lane drop or the
end of an on-ramp's acceleration lane). Pedestrians walk walkway-crosswalk-
walkway routes and wait at the curb for approaching cars. Parked cars stand in
parking strips. The model is integrated at 10 Hz and recorded at 2 Hz.
"""
from __future__ import annotations

import bisect
import functools
import math
import operator
from dataclasses import dataclass, field

import numpy as np

from scenarios.embedded.network import LaneGeom, World
from simeval.idm import IDMParameters, idm_acceleration_mps2
from simeval.scene import HISTORY_HZ

# [s] the generator's integration step: equal to simeval.dynamics.SIMULATION_STEP_S but not it -- it is part of
# what the embedded dataset is (another step is another dataset, a new GENERATOR_VERSION), which must not change
# when the closed loop's step does
DT_S = 0.1
RECORD_EVERY = round(1 / (HISTORY_HZ * DT_S))  # steps between recorded keyframes (the 2 Hz keyframes)


@dataclass(frozen=True)
class VehicleType:
    """A kind of simulated vehicle: its nuScenes category, size and driving parameters."""

    category: str
    length_m: float
    width_m: float
    height_m: float
    speed_factor_range: tuple[float, float]  # desired speed / speed limit, drawn uniformly per vehicle
    max_accel_mps2: float  # IDM maximum acceleration a
    comfort_decel_mps2: float  # IDM comfortable deceleration b

    @functools.cached_property
    def idm(self) -> IDMParameters:
        """This kind's IDM driver (simeval.idm, the one law): a, b of the kind, the shared s0 and T; unclipped
        (MOBIL weighs raw accelerations; a step brakes at most EMERGENCY_BRAKE_MPS2)."""
        return IDMParameters(min_gap_m=MIN_GAP_M, headway_s=HEADWAY_S, accel_max_mps2=self.max_accel_mps2,
                             decel_max_mps2=self.comfort_decel_mps2, brake_max_mps2=math.inf,
                             desired_gap_floor_m=MIN_GAP_M, gap_divisor_floor_m=0.1, desired_speed_floor_mps=0.1)


VEHICLE_TYPES: dict[str, VehicleType] = {
    "car": VehicleType("vehicle.car", 4.6, 1.9, 1.6, (0.85, 1.1), 1.6, 2.2),
    "truck": VehicleType("vehicle.truck", 9.5, 2.6, 3.4, (0.7, 0.8), 1.0, 1.8),
    "bus": VehicleType("vehicle.bus.rigid", 12.0, 2.6, 3.2, (0.8, 0.9), 1.0, 1.6),
    "bicycle": VehicleType("vehicle.bicycle", 1.8, 0.7, 1.4, (0.3, 0.45), 1.0, 1.5),
}
PEDESTRIAN_CATEGORY = "human.pedestrian.adult"
PEDESTRIAN_SIZE_M = (0.7, 0.7, 1.75)  # [m] (width, length, height)
MIN_GAP_M = 2.0  # [m] IDM jam distance s0
HEADWAY_S = 1.3  # [s] IDM time headway T
EMERGENCY_BRAKE_MPS2 = 8.0  # [m/s^2] the hardest a simulated driver brakes (IDM asks for more near an obstacle)
LANE_CHANGE_S = 3.5  # [s] duration of a lane change
POLITENESS = 0.3  # MOBIL p
LC_THRESHOLD_MPS2 = 0.25  # [m/s^2] MOBIL switching threshold
SAFE_DECEL_MPS2 = 4.0  # [m/s^2] MOBIL safety limit for the new follower
MERGE_LOOKAHEAD_M = 30.0  # [m] vehicles this close to a merge point take turns with the other incoming lanes
LATERAL_ACCEL_MPS2 = 2.5  # [m/s^2] lateral acceleration drivers accept in a curve
CURVE_DECEL_MPS2 = 1.5  # [m/s^2] braking drivers use to slow down before a curve
CURVE_BIN_M = 5.0  # [m] bin length of the curve speed profile
# [m] each kind's length, for the per-step loops (a plain dict read, not a property call per vehicle pair)
_LENGTH_M = {kind: vtype.length_m for kind, vtype in VEHICLE_TYPES.items()}
_BY_S = operator.attrgetter("s_m")


def curve_speed2_profile(lane: LaneGeom) -> list[float]:
    """[m^2/s^2] per CURVE_BIN_M bin along a lane: the squared speed from which every curve later on the lane
    can be taken (LATERAL_ACCEL_MPS2 in the curve, braking at CURVE_DECEL_MPS2 before it)."""
    poses, s = lane.poses, lane.s
    dyaw = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2]))))
    curv = np.concatenate([dyaw / np.maximum(np.diff(s), 1e-6), [0.0]])
    curv = np.maximum(curv, np.concatenate([[0.0], curv[:-1]]))
    v_curve = np.minimum(lane.speed_limit_mps, np.sqrt(LATERAL_ACCEL_MPS2 / np.maximum(curv, 1e-6)))
    # a coarse profile for anticipating curves: the lowest limit in each bin
    edges = np.arange(0.0, lane.length_m + CURVE_BIN_M, CURVE_BIN_M)
    bins = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, len(edges) - 1)
    v_bin = np.full(len(edges), float(lane.speed_limit_mps))
    np.minimum.at(v_bin, bins, v_curve)
    # anticipated limit: braking at CURVE_DECEL_MPS2 from any later bin's limit (backward pass)
    v2 = v_bin**2
    for i in range(len(v2) - 2, -1, -1):
        v2[i] = min(v2[i], v2[i + 1] + 2 * CURVE_DECEL_MPS2 * CURVE_BIN_M)
    return v2.tolist()


@dataclass(slots=True)
class Vehicle:
    """A simulated vehicle on a lane: arc length s_m along it, its speed, lateral offset during a lane change."""

    vid: int
    kind: str  # key of VEHICLE_TYPES
    lane: str
    s_m: float  # [m] arc length of the vehicle's centre along its lane
    speed_mps: float
    speed_factor: float  # desired speed / speed limit
    route: list[str] = field(default_factory=list)
    accel_mps2: float = 0.0
    lc_offset0_m: float = 0.0  # [m] lateral offset at the start of the current lane change
    lc_elapsed_s: float = LANE_CHANGE_S  # [s] time since the lane change began
    lc_cooldown_s: float = 0.0  # [s] time left before another lane change may start
    granted: str | None = None  # connector this vehicle may enter
    stopped_at_line: bool = False
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lc_from: str | None = None  # lane left by the current lane change (still partly occupied)
    lc_ds_m: float = 0.0  # [m] arc length on lc_from minus arc length on the new lane, at the change
    wobble_m: float = 0.0  # [m] amplitude of the lane-keeping weave (nobody drives exactly on the centreline)
    wobble_radps: float = 1.0  # [rad/s] its angular frequency
    wobble_phase: float = 0.0  # [rad]

    @property
    def type(self) -> VehicleType:
        return VEHICLE_TYPES[self.kind]

    @property
    def length_m(self) -> float:
        return VEHICLE_TYPES[self.kind].length_m


@dataclass
class Pedestrian:
    """A pedestrian walking a route (index into World.ped_paths) forth and back at `speed_mps`."""

    pid: int
    path: int
    s_m: float  # [m] distance along the route
    direction: int  # +1 along the route, -1 back
    speed_mps: float
    pause_s: float = 0.0  # [s] time left standing at a route end
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class AgentState:
    """One agent at one keyframe. x_m, y_m [m], yaw_rad [rad] world frame; speed [m/s]; size_m (w, l, h) [m]."""

    aid: int
    category: str
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    size_m: tuple[float, float, float]
    parked: bool = False


class Traffic:
    """The simulation state; `step()` advances DT_S, `snapshot()` lists every agent's state."""

    def __init__(self, world: World, rng: np.random.Generator, parked_fraction: float = 0.45,
                 peds_per_path: int = 2) -> None:
        self.world = world
        self.rng = rng
        self.time_s = 0.0
        self.vehicles: dict[int, Vehicle] = {}
        self.next_id = 1
        self.on_lane: dict[str, list[Vehicle]] = {}
        self.reserved: dict[str, int] = {}  # connector -> vehicles granted to it, not yet on it
        # lane -> curve speed profile (curve_speed2_profile), computed once per world
        self.curve_speed2 = {tok: curve_speed2_profile(lane) for tok, lane in world.lanes.items()}
        self.next_spawn_s = [float(rng.exponential(1.0 / sp.rate_per_s)) for sp in world.spawns]
        self.parked: list[AgentState] = []
        car = VEHICLE_TYPES["car"]
        for x, y, h in world.parking_slots:
            if rng.random() < parked_fraction:
                dx, dy, dh = rng.normal(0.0, 0.15), rng.normal(0.0, 0.15), rng.normal(0.0, 0.03)  # parked imperfectly
                self.parked.append(AgentState(self._new_id(), car.category, x + dx, y + dy, h + dh, 0.0,
                                              (car.width_m, car.length_m, car.height_m), True))
        self.peds: list[Pedestrian] = []
        for k, path in enumerate(world.ped_paths):
            total = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
            for _ in range(peds_per_path):
                self.peds.append(Pedestrian(self._new_id(), k, float(rng.uniform(0, total)), int(rng.choice([-1, 1])),
                                            float(rng.uniform(1.1, 1.6))))
        self._path_cum = [np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
                          for p in world.ped_paths]
        # per crossing: a pedestrian on it (a list: read per vehicle per step)
        self.crossing_busy: list[bool] = [False] * len(world.crossings)
        self._lane_length_m = {tok: lane.length_m for tok, lane in world.lanes.items()}
        # lane -> what _obstacles reads of it, once per world: (length [m], crossings, stop rule, stop_s [m],
        # curve speed profile, whether it is a connector)
        self._obstacle_info = {tok: (lane.length_m, lane.crossings, lane.stop, lane.stop_s, self.curve_speed2[tok],
                                     lane.kind == "connector") for tok, lane in world.lanes.items()}
        self._index()

    def prepopulate(self) -> None:
        """Place moving vehicles on every plain lane at the density its road's inflow implies (saves warm-up time)."""
        lanes, rng = self.world.lanes, self.rng
        road_rate: dict[str, tuple[float, tuple]] = {}
        for sp in self.world.spawns:
            road = lanes[sp.lane].road
            if sp.rate_per_s > road_rate.get(road, (0.0, ()))[0]:
                road_rate[road] = (sp.rate_per_s, sp.mix)
        for tok in sorted(lanes):
            lane = lanes[tok]
            if lane.kind != "lane" or lane.stop == "end" or lane.road not in road_rate:
                continue
            rate, mix = road_rate[lane.road]
            kinds, weights = zip(*mix)
            s_m = float(rng.uniform(3.0, 20.0))
            while s_m < lane.length_m - 8.0:
                kind = kinds[int(rng.choice(len(kinds), p=np.array(weights) / sum(weights)))]
                vtype = VEHICLE_TYPES[kind]
                speed_factor = float(rng.uniform(*vtype.speed_factor_range))
                speed = min(speed_factor * lane.speed_limit_mps, math.sqrt(self._anticipated_speed2(tok, s_m)))
                self._new_vehicle(kind, tok, s_m, speed, speed_factor)
                s_m += max(vtype.length_m + MIN_GAP_M + speed * HEADWAY_S, float(rng.exponential(speed / rate)))
        self._index()

    def _new_id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def _anticipated_speed2(self, lane: str, s_m: float) -> float:
        """[m^2/s^2] the squared speed at arc length s_m from which every curve ahead on `lane` can be taken."""
        profile = self.curve_speed2[lane]
        return profile[min(max(int(s_m / CURVE_BIN_M), 0), len(profile) - 1)]

    # ------------------------------------------------------------------ bookkeeping
    def _index(self) -> None:
        self.on_lane = {}
        self.ghosts: dict[str, list[Vehicle]] = {}  # lane -> vehicles still half in it while changing out
        for veh in self.vehicles.values():
            self.on_lane.setdefault(veh.lane, []).append(veh)
            if veh.lc_from is not None and veh.lc_elapsed_s < 0.6 * LANE_CHANGE_S:
                self.ghosts.setdefault(veh.lc_from, []).append(veh)
        for lst in self.on_lane.values():
            lst.sort(key=_BY_S)

    def _extend_route(self, veh: Vehicle, horizon_m: float = 160.0) -> None:
        lanes, length_m = self.world.lanes, self._lane_length_m
        ahead = length_m[veh.lane] - veh.s_m
        route = veh.route
        for tok in route:
            ahead += length_m[tok]
        last = route[-1] if route else veh.lane
        while ahead < horizon_m:
            outs = lanes[last].outgoing
            if not outs:
                break
            nxt = outs[0] if len(outs) == 1 else outs[int(self.rng.integers(len(outs)))]
            route.append(nxt)
            ahead += length_m[nxt]
            last = nxt

    # ------------------------------------------------------------------ perception
    def _leader(self, veh: Vehicle, lane: str, s_m: float, route: list[str], horizon_m: float,
                ignore: int | None = None) -> tuple[float, float]:
        """(gap [m], leader speed [m/s]) ahead of arc length s_m on `lane` then `route`; (inf, 0) when free."""
        lanes, ghosts, on_lane, length_m = self.world.lanes, self.ghosts, self.on_lane, _LENGTH_M
        me, my_length = veh.vid, length_m[veh.kind]
        offset = -s_m  # arc length from us to the start of the lane being searched
        tokens = [lane] + route
        best_gap, best_v = math.inf, 0.0
        for n, tok in enumerate(tokens):
            if tok in ghosts:
                for other in ghosts[tok]:
                    ghost_s = other.s_m + other.lc_ds_m
                    vid = other.vid
                    if vid == me or vid == ignore or (n == 0 and ghost_s <= s_m):
                        continue
                    gap = offset + ghost_s - (length_m[other.kind] + my_length) / 2
                    if gap < best_gap:
                        best_gap, best_v = gap, other.speed_mps
            if tok in on_lane:
                for other in on_lane[tok]:
                    vid = other.vid
                    if vid == me or vid == ignore:
                        continue
                    if n == 0 and other.s_m <= s_m:
                        continue
                    gap = offset + other.s_m - (length_m[other.kind] + my_length) / 2
                    return (gap, other.speed_mps) if gap < best_gap else (best_gap, best_v)
            offset += lanes[tok].length_m
            if n + 1 < len(tokens) and offset < MERGE_LOOKAHEAD_M:
                # a merge: whoever is closer to the merge point goes first (zipper), the other follows it
                nxt = lanes[tokens[n + 1]]
                if len(nxt.incoming) > 1:
                    for other_lane in nxt.incoming:
                        if other_lane == tok:
                            continue
                        other_length = lanes[other_lane].length_m
                        for other in on_lane.get(other_lane, ()):
                            d_other = other_length - other.s_m
                            vid = other.vid
                            if vid == me or vid == ignore or d_other > MERGE_LOOKAHEAD_M:
                                continue
                            if (d_other, vid) < (offset, me):
                                gap = offset - d_other - (length_m[other.kind] + my_length) / 2
                                if gap < best_gap:
                                    best_gap, best_v = gap, other.speed_mps
            if offset > horizon_m:
                break
        return best_gap, best_v

    def _zones_free(self, conn: str, me: int) -> bool:
        lanes = self.world.lanes
        for tok, s0, s1, moving_only in lanes[conn].zones:
            if self.reserved.get(tok) and not moving_only:
                return False
            for other in self.on_lane.get(tok, ()):
                if other.vid != me and s0 <= other.s_m <= s1 and (not moving_only or other.speed_mps > 2.0):
                    return False
        return True

    def _obstacles(self, veh: Vehicle, horizon_m: float) -> tuple[float, float]:
        """Distance [m] to the nearest place ahead where veh must stop, and the curve-limited desired speed."""
        info = self._obstacle_info
        s_m, speed_factor, granted = veh.s_m, veh.speed_factor, veh.granted
        half_length_m = _LENGTH_M[veh.kind] / 2
        v_des = speed_factor * self.world.lanes[veh.lane].speed_limit_mps
        factor = speed_factor if speed_factor < 1.0 else 1.0  # min(1.0, speed_factor)
        stop = math.inf
        offset = -s_m
        tokens = [veh.lane] + veh.route
        last = len(tokens) - 1
        busy = self.crossing_busy
        for n, tok in enumerate(tokens):
            length_m, crossings, lane_stop, stop_s, profile, _ = info[tok]
            # curve speed: what still allows every curve ahead with comfortable braking
            if n == 0:
                k = int(s_m / CURVE_BIN_M)  # _anticipated_speed2(tok, s_m)
                if k < 0:
                    k = 0
                v2 = profile[k if k < len(profile) - 1 else len(profile) - 1]
            else:
                v2 = profile[0] + 2 * CURVE_DECEL_MPS2 * (offset - 2.0 if offset > 2.0 else 0.0)
            v_lim = math.sqrt(v2) * factor
            if v_lim < v_des:
                v_des = v_lim
            for s_in, _s_out, ci in crossings:
                if busy[ci] and offset + s_in - half_length_m > 0.5 and offset + s_in - 1.5 < stop:
                    stop = offset + s_in - 1.5
            if lane_stop != "none":
                if n == last:
                    if lane_stop == "end" and offset + length_m < stop:
                        stop = offset + length_m
                else:
                    nxt = tokens[n + 1]
                    if info[nxt][5] and granted != nxt and offset + stop_s < stop:
                        stop = offset + stop_s
            offset += length_m
            if offset > horizon_m:
                break
        return stop - half_length_m, v_des

    # ------------------------------------------------------------------ one step
    # The per-vehicle code below is written for speed (lookups hoisted, min / max spelled out as the comparisons
    # they make) but keeps every float operation and its order: the embedded dataset's bytes depend on them.
    def step(self) -> None:
        lanes = self.world.lanes
        self._update_pedestrians()
        extend_route, leader, obstacles = self._extend_route, self._leader, self._obstacles
        for veh in self.vehicles.values():
            extend_route(veh)
            vtype = VEHICLE_TYPES[veh.kind]
            idm = vtype.idm
            speed = veh.speed_mps
            horizon = speed * 5 + 30
            if not horizon > 60.0:  # max(60.0, speed * 5 + 30)
                horizon = 60.0
            route = veh.route
            gap, v_lead = leader(veh, veh.lane, veh.s_m, route, horizon)
            stop, v_des = obstacles(veh, horizon)
            acc = idm_acceleration_mps2(speed, v_des, gap, v_lead, idm)
            if stop < math.inf:
                acc = min(acc, idm_acceleration_mps2(speed, v_des, stop + MIN_GAP_M - 0.5, 0.0, idm))
            veh.accel_mps2 = -EMERGENCY_BRAKE_MPS2 if -EMERGENCY_BRAKE_MPS2 > acc else acc  # max(acc, -EMERGENCY_...)
            # junction entry: ask for the movement once close to the stop position
            if not route:
                continue
            nxt = route[0]
            cur = lanes[veh.lane]
            if lanes[nxt].kind == "connector" and cur.stop != "none" and veh.granted != nxt:
                to_line = cur.stop_s - veh.s_m - veh.length_m / 2
                if cur.stop == "stop" and to_line < 4.0 and speed < 0.5:
                    veh.stopped_at_line = True
                ask = to_line < max(6.0, speed**2 / (2 * vtype.comfort_decel_mps2) + 4.0)
                if ask and (cur.stop != "stop" or veh.stopped_at_line) and self._zones_free(nxt, veh.vid):
                    veh.granted = nxt
                    self.reserved[nxt] = self.reserved.get(nxt, 0) + 1
        # MOBIL lane changes, staggered over vehicles (each considers once per second)
        tick = int(round(self.time_s / DT_S))
        for veh in list(self.vehicles.values()):
            if (veh.vid + tick) % 10 == 0:
                self._consider_lane_change(veh)
        # integrate
        gone = []
        vehicle_pose = self._vehicle_pose
        for veh in self.vehicles.values():
            speed = veh.speed_mps + veh.accel_mps2 * DT_S
            veh.speed_mps = speed = speed if speed > 0.0 else 0.0  # max(0.0, ...)
            veh.s_m += speed * DT_S
            veh.lc_elapsed_s += DT_S
            veh.lc_cooldown_s -= DT_S
            lane = lanes[veh.lane]
            while veh.s_m > lane.length_m:
                veh.s_m -= lane.length_m
                if lane.kind == "connector" and veh.granted == veh.lane:
                    veh.granted = None
                if not veh.route:
                    gone.append(veh.vid)
                    break
                new = veh.route.pop(0)
                if veh.granted == new:
                    self.reserved[new] -= 1
                veh.lane = new
                lane = lanes[new]
                veh.lc_from = None  # the old lane's arc lengths no longer apply
                veh.stopped_at_line = False
            veh.pose = vehicle_pose(veh)
        for vid in gone:
            veh = self.vehicles.pop(vid)
            if veh.granted and veh.granted != veh.lane and self.reserved.get(veh.granted):
                self.reserved[veh.granted] -= 1
        self._index()
        self._spawn()
        self.time_s += DT_S

    def _new_vehicle(self, kind: str, lane: str, s_m: float, speed_mps: float, speed_factor: float) -> Vehicle:
        rng = self.rng
        veh = Vehicle(self._new_id(), kind, lane, s_m, speed_mps, speed_factor, wobble_m=float(rng.uniform(0.05, 0.3)),
                      wobble_radps=2 * math.pi / float(rng.uniform(5.0, 12.0)),
                      wobble_phase=float(rng.uniform(0, 2 * math.pi)))
        veh.pose = self._vehicle_pose(veh)
        self.vehicles[veh.vid] = veh
        return veh

    def _vehicle_pose(self, veh: Vehicle) -> tuple[float, float, float]:
        x, y, h = self.world.lanes[veh.lane].pose_at(veh.s_m)
        speed = veh.speed_mps
        ratio = speed / 5.0
        amp = veh.wobble_m * (ratio if ratio < 1.0 else 1.0)  # a stopped car does not weave
        speed_floor = 1.0 if 1.0 > speed else speed  # max(speed, 1.0)
        if amp > 0:
            wobble_radps = veh.wobble_radps
            arg = wobble_radps * self.time_s + veh.wobble_phase
            d = amp * math.sin(arg)
            x, y = x - d * math.sin(h), y + d * math.cos(h)
            h = h + math.atan2(amp * wobble_radps * math.cos(arg), speed_floor)
        lc_elapsed_s = veh.lc_elapsed_s
        if lc_elapsed_s < LANE_CHANGE_S:
            f = lc_elapsed_s / LANE_CHANGE_S
            d = veh.lc_offset0_m * 0.5 * (1 + math.cos(math.pi * f))
            dd = -veh.lc_offset0_m * 0.5 * math.pi / LANE_CHANGE_S * math.sin(math.pi * f)  # [m/s]
            x, y = x - d * math.sin(h), y + d * math.cos(h)
            h = h + math.atan2(dd, speed_floor)
        return (x, y, h)

    def _consider_lane_change(self, veh: Vehicle) -> None:
        lanes = self.world.lanes
        cur = lanes[veh.lane]
        if veh.kind == "bicycle" or veh.lc_elapsed_s < LANE_CHANGE_S or veh.lc_cooldown_s > 0 or cur.kind != "lane":
            return
        ends = cur.stop == "end" or (veh.route and lanes[veh.route[-1]].stop == "end" and not lanes[veh.route[-1]].outgoing)
        remaining = cur.length_m - veh.s_m + sum(lanes[t].length_m for t in veh.route[:1])
        if not ends and (veh.route and lanes[veh.route[0]].kind == "connector") and cur.length_m - veh.s_m < 40:
            return
        vtype = veh.type
        idm = vtype.idm
        _, v_des = self._obstacles(veh, 60.0)
        gap, v_lead = self._leader(veh, veh.lane, veh.s_m, veh.route, 120.0)
        a_cur = idm_acceleration_mps2(veh.speed_mps, v_des, gap, v_lead, idm)
        if ends:
            stop, _ = self._obstacles(veh, 200.0)
            if stop < math.inf:
                a_cur = min(a_cur, idm_acceleration_mps2(veh.speed_mps, v_des, stop + 1.5, 0.0, idm))
        best = None
        for side, target in (("left", cur.left), ("right", cur.right)):
            if target is None:
                continue
            tl = lanes[target]
            xy = np.array(veh.pose[:2])
            s_new = tl.project(xy)
            if s_new < 1.0 or s_new > tl.length_m - 1.0:
                continue
            # new leader / follower on the target lane
            lead_gap, lead_v = self._leader(veh, target, s_new, [], 120.0)
            if lead_gap == math.inf and tl.outgoing:
                rest = tl.outgoing[:1]
                lead_gap, lead_v = self._leader(veh, target, s_new, rest, 120.0)
            follower = None
            for other in self.on_lane.get(target, ()):
                if other.s_m <= s_new:
                    follower = other
            if lead_gap < 1.0:
                continue
            a_new = idm_acceleration_mps2(veh.speed_mps, v_des, lead_gap, lead_v, idm)
            if tl.stop == "end" and not tl.outgoing:
                continue
            gain_f = 0.0
            if follower is not None:
                ftype = follower.type
                f_gap = s_new - follower.s_m - (veh.length_m + follower.length_m) / 2
                if f_gap < 1.0:
                    continue
                fv_des = follower.speed_factor * tl.speed_limit_mps
                f_old_gap, f_old_v = self._leader(follower, target, follower.s_m, [], 120.0, ignore=veh.vid)
                a_f_old = idm_acceleration_mps2(follower.speed_mps, fv_des, f_old_gap, f_old_v, ftype.idm)
                a_f_new = idm_acceleration_mps2(follower.speed_mps, fv_des, f_gap, veh.speed_mps, ftype.idm)
                if a_f_new < -SAFE_DECEL_MPS2:
                    continue
                gain_f = a_f_new - a_f_old
            incentive = a_new - a_cur + POLITENESS * gain_f + (0.1 if side == "right" else 0.0)
            if ends:
                incentive += 1.0 + 3.0 * max(0.0, 1.0 - remaining / 150.0)
            if incentive > LC_THRESHOLD_MPS2 and (best is None or incentive > best[0]):
                best = (incentive, target, s_new)
        if best is None:
            return
        _, target, s_new = best
        tl = lanes[target]
        x, y, h = tl.pose_at(s_new)
        offset0 = -(veh.pose[0] - x) * math.sin(h) + (veh.pose[1] - y) * math.cos(h)
        if veh.granted and self.reserved.get(veh.granted):
            self.reserved[veh.granted] -= 1
        veh.granted = None
        old_list = self.on_lane.get(veh.lane, [])
        if veh in old_list:
            old_list.remove(veh)
        veh.lc_from, veh.lc_ds_m = veh.lane, veh.s_m - s_new
        self.ghosts.setdefault(veh.lane, []).append(veh)
        veh.lane, veh.s_m, veh.route = target, s_new, []
        veh.lc_offset0_m, veh.lc_elapsed_s, veh.lc_cooldown_s = offset0, 0.0, LANE_CHANGE_S + 3.0
        new_list = self.on_lane.setdefault(target, [])
        new_list.insert(bisect.bisect_left([v.s_m for v in new_list], s_new), veh)

    def _spawn(self) -> None:
        lanes = self.world.lanes
        for k, sp in enumerate(self.world.spawns):
            if self.time_s < self.next_spawn_s[k]:
                continue
            self.next_spawn_s[k] = self.time_s + float(self.rng.exponential(1.0 / sp.rate_per_s))
            kinds, weights = zip(*sp.mix)
            kind = kinds[int(self.rng.choice(len(kinds), p=np.array(weights) / sum(weights)))]
            vtype = VEHICLE_TYPES[kind]
            first = self.on_lane.get(sp.lane, [])
            lane = lanes[sp.lane]
            speed_factor = float(self.rng.uniform(*vtype.speed_factor_range))
            speed = speed_factor * lane.speed_limit_mps * float(self.rng.uniform(0.7, 1.0))
            if first:
                gap = first[0].s_m - first[0].length_m / 2 - vtype.length_m / 2
                if gap < 8.0 + speed * 1.0:
                    continue  # no room: this arrival is skipped
                speed = min(speed, first[0].speed_mps + 2.0)
            veh = self._new_vehicle(kind, sp.lane, vtype.length_m / 2, speed, speed_factor)
            self.on_lane.setdefault(sp.lane, []).insert(0, veh)

    # ------------------------------------------------------------------ pedestrians
    def _ped_pose(self, ped: Pedestrian) -> tuple[float, float, float]:
        path, cum = self.world.ped_paths[ped.path], self._path_cum[ped.path]
        s = min(max(ped.s_m, 0.0), cum[-1])
        i = min(int(np.searchsorted(cum, s, side="right")) - 1, len(cum) - 2)
        f = (s - cum[i]) / max(cum[i + 1] - cum[i], 1e-9)
        p = path[i] + f * (path[i + 1] - path[i])
        d = (path[i + 1] - path[i]) * ped.direction
        return (float(p[0]), float(p[1]), math.atan2(d[1], d[0]))

    def _crossing_clear_of_cars(self, ci: int) -> bool:
        lanes = self.world.lanes
        for tok in self.world.crossings[ci].lanes:
            s_in, s_out = next((c[0], c[1]) for c in lanes[tok].crossings if c[2] == ci)
            for other in self.on_lane.get(tok, ()):
                front, rear = other.s_m + other.length_m / 2, other.s_m - other.length_m / 2
                if rear < s_out + 0.5 and front > s_in - 0.5:
                    return False  # a car stands on the crosswalk
                if front <= s_in - 0.5 and s_in - front < 4.0 + other.speed_mps * 4.0:
                    return False  # one arrives within ~4 s
            for up in lanes[tok].incoming:
                for other in self.on_lane.get(up, ()):
                    dist = lanes[up].length_m - other.s_m - other.length_m / 2 + s_in
                    if dist < 4.0 + other.speed_mps * 4.0:
                        return False
        return True

    def _update_pedestrians(self) -> None:
        busy = np.zeros(len(self.world.crossings), dtype=bool)
        for ped in self.peds:
            ci, s_in, s_out = self.world.ped_path_crossing[ped.path]
            total = self._path_cum[ped.path][-1]
            if ped.pause_s > 0:
                ped.pause_s -= DT_S
            else:
                new_s = ped.s_m + ped.direction * ped.speed_mps * DT_S
                entering = (ped.direction > 0 and ped.s_m <= s_in < new_s) or (ped.direction < 0 and ped.s_m >= s_out > new_s)
                if entering and not self._crossing_clear_of_cars(ci):
                    new_s = ped.s_m  # wait at the curb
                ped.s_m = new_s
                if ped.s_m <= 0 or ped.s_m >= total:
                    ped.s_m = min(max(ped.s_m, 0.0), total)
                    ped.direction *= -1
                    ped.pause_s = float(self.rng.uniform(0.0, 6.0))
            if s_in < ped.s_m < s_out:  # on the crossing (one waiting at the curb does not block it)
                busy[ci] = True
            ped.pose = self._ped_pose(ped)
        self.crossing_busy = busy.tolist()

    # ------------------------------------------------------------------ output
    def snapshot(self) -> list[AgentState]:
        """Every agent now: moving vehicles, parked cars and pedestrians."""
        out = list(self.parked)
        for veh in self.vehicles.values():
            vtype = veh.type
            x, y, h = veh.pose
            out.append(AgentState(veh.vid, vtype.category, x, y, h, veh.speed_mps,
                                  (vtype.width_m, vtype.length_m, vtype.height_m)))
        for ped in self.peds:
            x, y, h = ped.pose
            out.append(AgentState(ped.pid, PEDESTRIAN_CATEGORY, x, y, h, ped.speed_mps if ped.pause_s <= 0 else 0.0,
                                  PEDESTRIAN_SIZE_M))
        return out
