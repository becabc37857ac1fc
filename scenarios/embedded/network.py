"""The road network's records (lanes, crossings, spawn points, the world) and the generic builders that fill them.

Every lane and lane connector is a chain of arcline paths (scenarios.embedded.arcs), so the devkit's
`discretize_lanes` reproduces exactly the centrelines the traffic simulation drives on. The builders add
two-way roads cut into lane records, junctions and roundabouts with their lane connectors, conflict zones and
stop lines, ped crossings with their walking routes, walkways and parking strips. The world holds, for the map
writer and the traffic model alike: lanes (token, arclines, dense centreline, width, speed limit, neighbours,
connectivity), ped crossings, walkways, stop lines, parking strips, junction conflict zones and spawn points.
"""
from __future__ import annotations

import bisect
import functools
import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from nuscenes.map_expansion.arcline_path_utils import discretize_lane
from shapely.geometry import Polygon

from scenarios.embedded.arcs import (Pose3, advance, arc_arcline, dubins_arcline, offset_arcline, offset_points,
                                     wrap_angle)

LANE_WIDTH_M = 3.5  # [m]
MAX_LANE_LENGTH_M = 60.0  # [m] roads are cut into lane records at most this long (like nuScenes lanes)
SIM_RESOLUTION_M = 0.5  # [m] spacing of the dense centreline the simulation drives on


# --------------------------------------------------------------------------- records

@functools.lru_cache(maxsize=4096)
def _discretized(arclines: tuple) -> np.ndarray:
    """The devkit's discretize_lane of arcline records given as (start_pose, shape, radius, segment_length) tuples,
    read-only: each map holds the world built in the same frame, so its lanes are discretized once per process."""
    records = [{"start_pose": list(p), "shape": shape, "radius": r, "segment_length": list(lengths)}
               for p, shape, r, lengths in arclines]
    pts = np.array(discretize_lane(records, SIM_RESOLUTION_M), dtype=np.float64)
    pts.flags.writeable = False
    return pts


@dataclass
class LaneGeom:
    """One lane or lane connector: its map geometry, rules and connectivity.

    arclines: the map expansion's arcline_path_3 records.
    poses:    (N, 3) dense centreline (x, y, yaw) from the devkit's discretize_lane, repeated points removed.
    s:        (N,) [m] arc length along poses.
    left, right: token of the parallel lane to the left / right in the same direction (lane change), or None.
    stop:     'none', 'yield' (enter only when the conflict zones are free), 'stop' (full stop first) at the lane end,
              or 'end' (the lane ends: leave it by a lane change).
    stop_s:   [m] where a vehicle waits for that rule.
    crossings: (s_enter [m], s_exit [m], crossing index) for every ped crossing over this lane.
    zones:    for a connector entering a junction: [(lane token, s_from, s_to, moving_only)] that must be free of
              vehicles (of moving ones only, for approaching priority traffic) before a vehicle may enter.
    """

    token: str
    kind: str  # "lane" or "connector"
    arclines: list[dict]
    width_m: float
    speed_limit_mps: float
    road: str  # the road it belongs to (a junction or roundabout name for connectors and ring lanes)
    left: str | None = None
    right: str | None = None
    outgoing: list[str] = field(default_factory=list)
    incoming: list[str] = field(default_factory=list)
    stop: str = "none"
    stop_s: float = 0.0
    crossings: list[tuple[float, float, int]] = field(default_factory=list)
    zones: list[tuple[str, float, float, bool]] = field(default_factory=list)
    left_boundary: np.ndarray | None = None  # (M, 2) [m]
    right_boundary: np.ndarray | None = None  # (M, 2) [m]
    poses: np.ndarray = field(init=False)
    s: np.ndarray = field(init=False)
    length_m: float = field(init=False)

    def __post_init__(self) -> None:
        pts = _discretized(tuple((tuple(a["start_pose"]), a["shape"], a["radius"], tuple(a["segment_length"]))
                                 for a in self.arclines))
        step = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
        keep = np.concatenate([[True], step > 1e-6])
        pts = pts[keep]
        self.poses = pts
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1))])
        self.length_m = float(self.s[-1])
        self._s_list = self.s.tolist()  # plain-float copies for the per-step pose_at
        self._pose_list = [tuple(p) for p in pts.tolist()]
        if self.left_boundary is None:
            n = np.stack([-np.sin(pts[:, 2]), np.cos(pts[:, 2])], axis=1)
            self.left_boundary = pts[:, :2] + n * self.width_m / 2
            self.right_boundary = pts[:, :2] - n * self.width_m / 2

    def polygon(self) -> Polygon:
        """The lane's area: left boundary forward, right boundary back."""
        ring = np.concatenate([self.left_boundary, self.right_boundary[::-1]])
        return Polygon(ring)

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, yaw) at arc length s [m] (clamped to the lane)."""
        s_list, length_m = self._s_list, self.length_m
        # min(max(s, 0.0), length_m), min(max(i, 0), n - 2) spelled out: this runs per vehicle per step
        if 0.0 > s:
            s = 0.0
        if length_m < s:
            s = length_m
        i = bisect.bisect_right(s_list, s) - 1
        if 0 > i:
            i = 0
        last = len(s_list) - 2
        if last < i:
            i = last
        ds = s_list[i + 1] - s_list[i]
        f = 0.0 if ds <= 0 else (s - s_list[i]) / ds
        a, b = self._pose_list[i], self._pose_list[i + 1]
        dyaw = b[2] - a[2]
        if dyaw > math.pi:
            dyaw -= 2 * math.pi
        elif dyaw < -math.pi:
            dyaw += 2 * math.pi
        return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * dyaw)

    def project(self, xy: np.ndarray) -> float:
        """Arc length [m] of the centreline point closest to xy."""
        return float(self.s[int(np.argmin(((self.poses[:, :2] - xy) ** 2).sum(1)))])


@dataclass
class Crossing:
    """A ped crossing: its polygon (world metres), the two curb points pedestrians cross between, the lanes under it."""

    polygon: np.ndarray  # (4, 2) [m]
    a: np.ndarray  # (2,) [m] curb point on one side
    b: np.ndarray  # (2,) [m] curb point on the other side
    lanes: list[str] = field(default_factory=list)


@dataclass
class Spawn:
    """Where traffic enters: a lane start, the vehicle types that enter there and a rate [vehicles/s]."""

    lane: str
    rate_per_s: float
    mix: tuple[tuple[str, float], ...]  # (vehicle kind, weight)


@dataclass
class World:
    """The whole road network and its furniture (see the module docstring)."""

    lanes: dict[str, LaneGeom] = field(default_factory=dict)
    crossings: list[Crossing] = field(default_factory=list)
    walkways: list[np.ndarray] = field(default_factory=list)  # polygons (N, 2) [m]
    parking: list[np.ndarray] = field(default_factory=list)  # parking-strip polygons (4, 2) [m]
    parking_slots: list[Pose3] = field(default_factory=list)  # where parked cars stand
    stop_lines: list[tuple[np.ndarray, str, list[int]]] = field(default_factory=list)  # (polygon, type, crossing idx)
    junction_areas: dict[str, np.ndarray] = field(default_factory=dict)  # junction id -> polygon (N, 2)
    road_areas: dict[str, list[str]] = field(default_factory=dict)  # road id -> its lane tokens
    spawns: list[Spawn] = field(default_factory=list)
    ped_paths: list[np.ndarray] = field(default_factory=list)  # (N, 2) [m] walking routes (walkway, crossing, walkway)
    ped_path_crossing: list[tuple[int, float, float]] = field(default_factory=list)  # (crossing, s_enter, s_exit)

    # ------------------------------------------------------------------ building blocks
    def add_lane(self, lane: LaneGeom) -> LaneGeom:
        if lane.token in self.lanes:
            raise ValueError(f"duplicate lane token {lane.token!r}")
        self.lanes[lane.token] = lane
        return lane

    def connect(self, a: str, b: str) -> None:
        if b not in self.lanes[a].outgoing:
            self.lanes[a].outgoing.append(b)
        if a not in self.lanes[b].incoming:
            self.lanes[b].incoming.append(a)

    def add_connector(self, token: str, a: str, b: str, radius_m: float, junction: str, speed_mps: float) -> LaneGeom:
        """A lane connector from the end of lane `a` to the start of lane `b` (Dubins path of the given radius)."""
        la, lb = self.lanes[a], self.lanes[b]
        p0 = tuple(la.poses[-1])
        p1 = tuple(lb.poses[0])
        arc = dubins_arcline(p0, p1, radius_m)
        conn = self.add_lane(LaneGeom(token, "connector", [arc], min(la.width_m, lb.width_m), speed_mps,
                                      road=junction))
        self.connect(a, token)
        self.connect(token, b)
        return conn


# --------------------------------------------------------------------------- roads

@dataclass
class Road:
    """A two-way road along a reference line: a start pose and primitives ('S', length) / ('A', radius, angle).

    Forward lanes lie right of the reference line (right-hand traffic), backward lanes left of it,
    separated by `median_m`. Lane records are cut at most every MAX_LANE_LENGTH_M.
    """

    name: str
    start: Pose3
    prims: list[tuple]
    n_forward: int
    n_backward: int
    speed_mps: float
    median_m: float = 0.0
    lane_width_m: float = LANE_WIDTH_M
    forward: list[list[str]] = field(default_factory=list)  # [lane index from inner][piece] -> token
    backward: list[list[str]] = field(default_factory=list)

    def pieces(self) -> list[tuple[Pose3, str, float, float]]:
        """Reference-line pieces (start pose, kind, signed curvature, length) no longer than MAX_LANE_LENGTH_M."""
        out = []
        pose = self.start
        for prim in self.prims:
            if prim[0] == "S":
                kind, k, length = "S", 0.0, float(prim[1])
            else:
                kind, k, length = "A", (1.0 if prim[2] > 0 else -1.0) / prim[1], abs(prim[1] * prim[2])
            n = max(1, math.ceil(length / MAX_LANE_LENGTH_M - 1e-9))
            for i in range(n):
                out.append((pose, kind, k, length / n))
                pose = advance(pose, kind, k, length / n)
        return out


def build_road(world: World, road: Road, token) -> Road:
    """Add a road's lanes (all pieces, both directions) to the world, with neighbours and piece-to-piece links."""
    lane_width_m = road.lane_width_m
    pieces = road.pieces()
    road.forward = [[] for _ in range(road.n_forward)]
    road.backward = [[] for _ in range(road.n_backward)]
    tokens_all = []
    for direction, n_lanes, store in (("f", road.n_forward, road.forward), ("b", road.n_backward, road.backward)):
        if n_lanes == 0:
            continue
        if direction == "f":
            plist = pieces
        else:  # the reversed reference line
            plist = []
            for pose, kind, k, length in reversed(pieces):
                ex, ey, eh = advance(pose, kind, k, length)
                plist.append(((ex, ey, wrap_angle(eh + math.pi)), kind, -k, length))
        for i in range(n_lanes):
            off = -(road.median_m / 2 + lane_width_m / 2 + i * lane_width_m)
            for j, (pose, kind, k, length) in enumerate(plist):
                arc = offset_arcline(pose, kind, k, length, off)
                lb = offset_points(pose, kind, k, length, off + lane_width_m / 2)
                rb = offset_points(pose, kind, k, length, off - lane_width_m / 2)
                tok = token(f"{road.name}/{direction}{i}/{j}")
                world.add_lane(LaneGeom(tok, "lane", [arc], lane_width_m, road.speed_mps, road=road.name,
                                        left_boundary=lb, right_boundary=rb))
                store[i].append(tok)
                tokens_all.append(tok)
                if j > 0:
                    world.connect(store[i][j - 1], tok)
        for i in range(n_lanes):
            for j in range(len(plist)):
                lane = world.lanes[store[i][j]]
                lane.left = store[i - 1][j] if i > 0 else None
                lane.right = store[i + 1][j] if i + 1 < n_lanes else None
    world.road_areas[road.name] = tokens_all
    return road


# --------------------------------------------------------------------------- junctions

def _set_stop(world: World, lane_token: str, rule: str) -> None:
    """Give a lane's end a stop rule and draw its stop line (STOP_SIGN / YIELD) once."""
    lane = world.lanes[lane_token]
    if lane.stop == rule:
        return
    lane.stop, lane.stop_s = rule, lane.length_m
    x0, y0, h = lane.pose_at(lane.length_m - 1.5)
    x1, y1, _ = lane.pose_at(lane.length_m)
    n = np.array([-math.sin(h), math.cos(h)]) * lane.width_m / 2
    p0, p1 = np.array([x0, y0]), np.array([x1, y1])
    world.stop_lines.append((np.array([p0 - n, p1 - n, p1 + n, p0 + n]), "STOP_SIGN" if rule == "stop" else "YIELD", []))


@dataclass
class Arm:
    """One arm of a junction: lanes arriving (inner to outer), lanes leaving (inner to outer), its direction."""

    inbound: list[str]  # tokens of the arriving lanes' last pieces
    outbound: list[str]  # tokens of the leaving lanes' first pieces
    angle_rad: float  # direction from the junction centre out along the arm
    stop: str = "stop"  # rule at the end of the inbound lanes


def build_junction(world: World, name: str, arms: list[Arm], token, speed_mps: float = 7.0) -> list[str]:
    """Lane connectors for every straight / left / right movement between arms, with conflict zones."""
    conns = []
    for ia, a in enumerate(arms):
        in_heading = a.angle_rad + math.pi
        for ib, b in enumerate(arms):
            if ia == ib or not a.inbound or not b.outbound:
                continue
            delta = wrap_angle(b.angle_rad - in_heading)
            if abs(delta) < math.radians(30):
                pairs = [(i, min(i, len(b.outbound) - 1)) for i in range(len(a.inbound))]
                radius = 40.0
            elif delta > 0:  # left turn from the inner lane
                pairs, radius = [(0, 0)], 11.0
            else:  # right turn from the outer lane
                pairs, radius = [(len(a.inbound) - 1, len(b.outbound) - 1)], 7.0
            for i, j in pairs:
                tok = token(f"{name}/c/{ia}.{i}-{ib}.{j}")
                conns.append(world.add_connector(tok, a.inbound[i], b.outbound[j], radius, name, speed_mps).token)
                _set_stop(world, a.inbound[i], a.stop)
    for c in conns:
        lc = world.lanes[c]
        src = lc.incoming[0]
        for d in conns:
            ld = world.lanes[d]
            if d == c or ld.incoming[0] == src:
                continue
            dist = np.linalg.norm(lc.poses[:, None, :2] - ld.poses[None, :, :2], axis=2)  # (Nc, Nd)
            close = np.nonzero(dist.min(axis=0) < 2.5)[0]
            if len(close) == 0:
                continue
            # vehicles on d before (or in) the conflict area block c; those past it do not
            lc.zones.append((d, 0.0, float(ld.s[close.max()]) + 3.0, False))
            approach = world.lanes[ld.incoming[0]]
            if approach.stop == "yield":  # priority traffic about to enter d blocks c too
                lc.zones.append((approach.token, max(0.0, approach.length_m - 30.0), approach.length_m, True))
    hull = Polygon(np.concatenate([world.lanes[c].polygon().exterior.coords for c in conns])).convex_hull
    world.junction_areas[name] = np.array(hull.exterior.coords)[:-1]
    return conns


def build_roundabout(world: World, name: str, centre: tuple[float, float], radius_m: float, arms: list[Arm],
                     token, speed_mps: float = 8.0) -> None:
    """A one-lane counter-clockwise ring of arc lanes; arms enter (yielding to the ring) and leave by connectors."""
    cx, cy = centre
    keys = []  # (angle, kind, arm index)
    for k, arm in enumerate(arms):
        keys.append((wrap_angle(arm.angle_rad - math.radians(28)), "exit", k))
        keys.append((wrap_angle(arm.angle_rad + math.radians(28)), "entry", k))
    keys.sort()
    ring = []
    for n, (ang, kind, k) in enumerate(keys):
        nxt = keys[(n + 1) % len(keys)][0]
        span = (nxt - ang) % (2 * math.pi)
        start = (cx + radius_m * math.cos(ang), cy + radius_m * math.sin(ang), wrap_angle(ang + math.pi / 2))
        tok = token(f"{name}/ring/{n}")
        world.add_lane(LaneGeom(tok, "lane", [arc_arcline(start, radius_m, span)], LANE_WIDTH_M + 1.0, speed_mps,
                                road=name))
        ring.append(tok)
    for n in range(len(ring)):
        world.connect(ring[n], ring[(n + 1) % len(ring)])
    for n, (ang, kind, k) in enumerate(keys):
        arm = arms[k]
        if kind == "exit" and arm.outbound:
            # ring[n-1] ends at this exit angle
            tok = token(f"{name}/exit/{k}")
            world.add_connector(tok, ring[n - 1], arm.outbound[-1], 14.0, name, speed_mps)
        elif kind == "entry" and arm.inbound:
            tok = token(f"{name}/entry/{k}")
            c = world.add_connector(tok, arm.inbound[-1], ring[n], 14.0, name, speed_mps)
            _set_stop(world, arm.inbound[-1], "yield")
            for up in (ring[n - 1], ring[n - 2]):
                c.zones.append((up, 0.0, world.lanes[up].length_m, False))
            # a vehicle already leaving the previous entry's connector is in the way too
            for other in world.lanes[ring[n - 1]].incoming:
                if world.lanes[other].kind == "connector" and other != tok:
                    c.zones.append((other, 0.0, world.lanes[other].length_m, False))


# --------------------------------------------------------------------------- furniture

def add_crossing(world: World, road: Road, piece: int, t_m: float, width_m: float = 4.0,
                 walk_m: float = 3.0, right_extra_m: float = 0.0, away: float = -1.0) -> int:
    """A ped crossing across a straight road at `t_m` [m] along reference piece `piece`, with its stop lines.

    right_extra_m: [m] room right of the forward lanes before the walkway (a parking strip).
    away: +1 or -1, the direction along the road (relative to its reference direction) away from the junction,
          where the pedestrians' walkway stretches lie."""
    pose, kind, k, length = road.pieces()[piece]
    x, y, h = advance(pose, kind, k, t_m)
    c, d, n = np.array([x, y]), np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
    half_left = road.median_m / 2 + road.n_backward * road.lane_width_m
    half_right = road.median_m / 2 + road.n_forward * road.lane_width_m + right_extra_m
    left, right = c + n * half_left, c - n * half_right
    poly = np.array([right - d * width_m / 2, right + d * width_m / 2, left + d * width_m / 2, left - d * width_m / 2])
    world.crossings.append(Crossing(poly, right - n * walk_m / 2, left + n * walk_m / 2))
    idx = len(world.crossings) - 1
    shp = Polygon(poly)
    for tok in world.road_areas[road.name]:
        lane = world.lanes[tok]
        inside = shapely.contains_xy(shp, lane.poses[:, 0], lane.poses[:, 1])
        if inside.any():
            ss = lane.s[inside]
            lane.crossings.append((float(ss.min()), float(ss.max()), idx))
            world.crossings[idx].lanes.append(tok)
            if ss.min() < 3.0:
                continue  # the crossing is at the start of this lane: its stop line belongs to the lane before
            # a ped-crossing stop line across this lane just before the crossing
            s0 = max(float(ss.min()) - 2.0, 0.0)
            p0 = np.array(lane.pose_at(s0)[:2])
            p1 = np.array(lane.pose_at(s0 + 1.5)[:2])
            hh = lane.pose_at(s0)[2]
            nn = np.array([-math.sin(hh), math.cos(hh)]) * lane.width_m / 2
            world.stop_lines.append((np.array([p0 - nn, p1 - nn, p1 + nn, p0 + nn]), "PED_CROSSING", [idx]))
    # a walking route: along the walkway on one side, across, along the other side
    a_far = world.crossings[idx].a + away * d * 25.0
    b_far = world.crossings[idx].b + away * d * 25.0
    path = np.array([a_far, world.crossings[idx].a, world.crossings[idx].b, b_far])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    world.ped_paths.append(path)
    world.ped_path_crossing.append((idx, float(seg[0]), float(seg[0] + seg[1])))
    return idx


def add_walkways(world: World, road: Road, width_m: float = 3.0, right_extra_m: float = 0.0) -> None:
    """Walkway strips along both sides of a road (polygons following its reference line).

    right_extra_m: [m] room right of the forward lanes before the walkway (a parking strip)."""
    half_left = road.median_m / 2 + road.n_backward * road.lane_width_m
    half_right = road.median_m / 2 + road.n_forward * road.lane_width_m + right_extra_m
    pieces = road.pieces()
    for off_in, off_out in ((half_left, half_left + width_m), (-half_right, -half_right - width_m)):
        inner, outer = [], []
        for pose, kind, k, length in pieces:
            for t in np.linspace(0.0, length, max(2, int(length // 5) + 1)):
                x, y, h = advance(pose, kind, k, float(t))
                n = np.array([-math.sin(h), math.cos(h)])
                inner.append(np.array([x, y]) + n * off_in)
                outer.append(np.array([x, y]) + n * off_out)
        if len(inner) >= 2:
            world.walkways.append(np.concatenate([np.array(inner), np.array(outer)[::-1]]))


def add_parking(world: World, road: Road, pieces: range, width_m: float = 2.5) -> None:
    """A parking strip right of the forward lanes over the given reference pieces, with car slots every 6.5 m."""
    off = -(road.median_m / 2 + road.n_forward * road.lane_width_m)
    for j in pieces:
        pose, kind, k, length = road.pieces()[j]
        inner = offset_points(pose, kind, k, length, off)
        outer = offset_points(pose, kind, k, length, off - width_m)
        world.parking.append(np.concatenate([inner, outer[::-1]]))
        for t in np.arange(4.0, length - 3.0, 6.5):
            x, y, h = advance(pose, kind, k, float(t))
            o = off - width_m / 2
            world.parking_slots.append((x - o * math.sin(h), y + o * math.cos(h), h))
