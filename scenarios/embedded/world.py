"""The embedded road network: roads, junctions, a roundabout and an on-ramp, built as nuScenes map geometry.

Every lane and lane connector is a chain of arcline paths (the nuScenes map
expansion's exact lane representation: straights and circular arcs, or
Dubins-style curve-straight-curve connectors), so the devkit's
`discretize_lanes` reproduces exactly the centrelines the traffic simulation
drives on. Coordinates are world metres on the `boston-seaport` canvas
(right-hand traffic, inside the devkit's hard-coded map extent).

The world holds, for the map writer and the traffic model alike:
lanes (token, arclines, dense centreline, width, speed limit, neighbours,
connectivity), ped crossings, walkways, stop lines, parking strips, junction
conflict zones and spawn points.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
from nuscenes.map_expansion.arcline_path_utils import discretize_lane
from shapely.geometry import LineString, Polygon

MAP_NAME = "boston-seaport"
MAP_EXTENT_M = (2979.5, 2118.1)  # [m] the devkit's hard-coded size of boston-seaport (get_map_mask)
LANE_WIDTH_M = 3.5  # [m]
STRAIGHT_RADIUS = 999.999  # the map expansion's radius of a straight arcline
MAX_LANE_LENGTH_M = 60.0  # [m] roads are cut into lane records at most this long (like nuScenes lanes)
CURVE_DECEL_MPS2 = 1.5  # [m/s^2] braking drivers use to slow down before a curve
SIM_RESOLUTION_M = 0.5  # [m] spacing of the dense centreline the simulation drives on

Pose3 = tuple[float, float, float]  # (x [m], y [m], yaw [rad]) world frame


# --------------------------------------------------------------------------- arcline primitives

def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def straight_arcline(start: Pose3, length_m: float) -> dict:
    """A straight arcline record of `length_m` [m] starting at `start`."""
    return {"start_pose": [start[0], start[1], start[2]], "shape": "LSL", "radius": STRAIGHT_RADIUS,
            "segment_length": [0.0, float(length_m), 0.0]}


def arc_arcline(start: Pose3, radius_m: float, angle_rad: float) -> dict:
    """A circular arc record: turning left for angle_rad > 0 (shape LSL), right for < 0 (RSR)."""
    return {"start_pose": [start[0], start[1], start[2]], "shape": "LSL" if angle_rad > 0 else "RSR",
            "radius": float(radius_m), "segment_length": [float(radius_m * abs(angle_rad)), 0.0, 0.0]}


def advance(pose: Pose3, kind: str, value: float, t: float) -> Pose3:
    """Pose after `t` [m] along a primitive: kind 'S' (value unused) or 'A' (value = signed curvature [1/m])."""
    x, y, h = pose
    if kind == "S" or abs(value) < 1e-12:
        return (x + t * math.cos(h), y + t * math.sin(h), h)
    k = value
    nh = h + k * t
    return (x + (math.sin(nh) - math.sin(h)) / k, y - (math.cos(nh) - math.cos(h)) / k, _wrap(nh))


def dubins_arcline(p0: Pose3, p1: Pose3, radius_m: float) -> dict:
    """The shortest curve-straight-curve path (LSL, RSR, LSR, RSL) of turning radius `radius_m` from p0 to p1."""
    x0, y0, t0 = p0
    x1, y1, t1 = p1
    r = radius_m
    best = None
    for shape in ("LSL", "RSR", "LSR", "RSL"):
        s0 = 1 if shape[0] == "L" else -1
        s2 = 1 if shape[2] == "L" else -1
        c0 = np.array([x0 - s0 * r * math.sin(t0), y0 + s0 * r * math.cos(t0)])
        c1 = np.array([x1 - s2 * r * math.sin(t1), y1 + s2 * r * math.cos(t1)])
        d = c1 - c0
        dist = float(np.hypot(*d))
        base = math.atan2(d[1], d[0])
        if s0 == s2:
            psi, straight = base, dist
        else:
            if dist < 2 * r:
                continue
            straight = math.sqrt(dist**2 - 4 * r * r)
            psi = base + s0 * math.atan2(2 * r, straight)
        a0 = (s0 * (psi - t0)) % (2 * math.pi)
        a2 = (s2 * (t1 - psi)) % (2 * math.pi)
        a0 = 0.0 if a0 > 2 * math.pi - 1e-9 or a0 < 1e-9 else a0
        a2 = 0.0 if a2 > 2 * math.pi - 1e-9 or a2 < 1e-9 else a2
        total = r * a0 + straight + r * a2
        if best is None or total < best[0] - 1e-9:
            best = (total, shape, [r * a0, straight, r * a2])
    assert best is not None
    return {"start_pose": [x0, y0, t0], "shape": best[1], "radius": float(r), "segment_length": best[2]}


def _arcline_length(arcs: list[dict]) -> float:
    return float(sum(sum(a["segment_length"]) for a in arcs))


# --------------------------------------------------------------------------- world records

@dataclass
class LaneGeom:
    """One lane or lane connector.

    arclines: the map expansion's arcline_path_3 records.
    poses:    (N, 3) dense centreline (x, y, yaw) from the devkit's discretize_lane, repeated points removed.
    s:        (N,) [m] arc length along poses.
    left, right: token of the parallel lane to the left / right in the same direction (lane change), or None.
    stop:     'none', 'yield' (enter only when the conflict zones are free) or 'stop' (full stop first), at the lane end.
    stop_s:   [m] where a vehicle waits for that rule (before a crosswalk when there is one).
    crossings: (s_enter [m], s_exit [m], crossing index) for every ped crossing over this lane.
    zones:    for a connector entering a junction: [(lane token, s_from, s_to, moving_only)] that must be free of
              vehicles (of moving ones only, for approaching priority traffic) before a vehicle may enter.
    """

    token: str
    kind: str  # "lane" or "connector"
    arclines: list[dict]
    width_m: float
    speed_limit_mps: float
    road: str
    offset_left_m: float = 0.0  # [m] signed lateral offset of this lane from its road's reference line
    left: str | None = None
    right: str | None = None
    outgoing: list[str] = field(default_factory=list)
    incoming: list[str] = field(default_factory=list)
    junction: str | None = None
    stop: str = "none"
    stop_s: float = 0.0
    crossings: list[tuple[float, float, int]] = field(default_factory=list)
    zones: list[tuple[str, float, float, bool]] = field(default_factory=list)
    left_boundary: np.ndarray | None = None  # (M, 2) [m]
    right_boundary: np.ndarray | None = None  # (M, 2) [m]
    poses: np.ndarray = field(init=False)
    s: np.ndarray = field(init=False)
    length_m: float = field(init=False)
    vmax: np.ndarray = field(init=False)  # (N,) [m/s] curvature speed limit along the lane
    anticip2: list = field(init=False)  # [m^2/s^2] per 5 m bin: squared speed that still meets every later limit

    def __post_init__(self) -> None:
        pts = np.array(discretize_lane(self.arclines, SIM_RESOLUTION_M), dtype=np.float64)
        step = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
        keep = np.concatenate([[True], step > 1e-6])
        pts = pts[keep]
        self.poses = pts
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1))])
        self.length_m = float(self.s[-1])
        self._s_list = self.s.tolist()
        self._pose_list = [tuple(p) for p in pts.tolist()]
        dyaw = np.abs(np.angle(np.exp(1j * np.diff(pts[:, 2]))))
        curv = np.concatenate([dyaw / np.maximum(np.diff(self.s), 1e-6), [0.0]])
        curv = np.maximum(curv, np.concatenate([[0.0], curv[:-1]]))
        self.vmax = np.minimum(self.speed_limit_mps, np.sqrt(2.5 / np.maximum(curv, 1e-6)))  # 2.5 m/s^2 lateral
        # a coarse profile for anticipating curves: the lowest limit in each 5 m bin
        edges = np.arange(0.0, self.length_m + 5.0, 5.0)
        bins = np.clip(np.searchsorted(edges, self.s, side="right") - 1, 0, len(edges) - 1)
        vbin = np.full(len(edges), float(self.speed_limit_mps))
        np.minimum.at(vbin, bins, self.vmax)
        # anticipated limit: braking at CURVE_DECEL from any later bin's limit (backward pass)
        ant = vbin**2
        for i in range(len(ant) - 2, -1, -1):
            ant[i] = min(ant[i], ant[i + 1] + 2 * CURVE_DECEL_MPS2 * 5.0)
        self.anticip2 = ant.tolist()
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
        s_list = self._s_list
        s = min(max(s, 0.0), self.length_m)
        i = min(max(bisect.bisect_right(s_list, s) - 1, 0), len(s_list) - 2)
        ds = s_list[i + 1] - s_list[i]
        f = 0.0 if ds <= 0 else (s - s_list[i]) / ds
        a, b = self._pose_list[i], self._pose_list[i + 1]
        dyaw = b[2] - a[2]
        if dyaw > math.pi:
            dyaw -= 2 * math.pi
        elif dyaw < -math.pi:
            dyaw += 2 * math.pi
        return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * dyaw)

    def anticipated_speed2(self, s: float) -> float:
        """[m^2/s^2] the squared speed at arc length s from which every curve ahead on this lane can be taken."""
        return self.anticip2[min(max(int(s / 5.0), 0), len(self.anticip2) - 1)]

    def project(self, xy: np.ndarray) -> float:
        """Arc length [m] of the centreline point closest to xy."""
        return float(self.s[int(np.argmin(((self.poses[:, :2] - xy) ** 2).sum(1)))])


@dataclass
class Crossing:
    """A ped crossing: its polygon (world metres) and the two curb points pedestrians cross between."""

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
    """The whole road network and its furniture (see module docstring)."""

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
                                      road=junction, junction=junction))
        self.connect(a, token)
        self.connect(token, b)
        return conn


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

    def end(self) -> Pose3:
        p = self.pieces()[-1]
        return advance(p[0], p[1], p[2], p[3])


def _offset_piece(pose: Pose3, kind: str, k: float, length: float, off: float) -> tuple[dict, Pose3, float]:
    """The arcline of a lane at lateral offset `off` [m] (left positive) of a reference piece."""
    x, y, h = pose
    start = (x - off * math.sin(h), y + off * math.cos(h), h)
    if kind == "S":
        return straight_arcline(start, length), start, length
    radius = 1.0 / abs(k)
    r_off = radius - off if k > 0 else radius + off
    if r_off <= 0.5:
        raise ValueError(f"lane offset {off} m does not fit a curve of radius {radius} m")
    angle = length * k
    return arc_arcline(start, r_off, angle), start, r_off * abs(angle)


def _boundary(pose: Pose3, kind: str, k: float, length: float, off: float) -> np.ndarray:
    """(M, 2) points of the reference piece offset by `off` [m], the end points computed from the piece poses."""
    n = max(2, int(math.ceil(length / 2.0)) + 1) if kind == "A" else 2
    pts = []
    for t in np.linspace(0.0, length, n):
        x, y, h = advance(pose, kind, k, float(t))
        pts.append((x - off * math.sin(h), y + off * math.cos(h)))
    return np.array(pts)


def build_road(world: World, road: Road, token) -> Road:
    """Add a road's lanes (all pieces, both directions) to the world, with neighbours and piece-to-piece links."""
    w = road.lane_width_m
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
                plist.append(((ex, ey, _wrap(eh + math.pi)), kind, -k, length))
        for i in range(n_lanes):
            off = -(road.median_m / 2 + w / 2 + i * w)
            for j, (pose, kind, k, length) in enumerate(plist):
                arc, _, _ = _offset_piece(pose, kind, k, length, off)
                lb = _boundary(pose, kind, k, length, off + w / 2)
                rb = _boundary(pose, kind, k, length, off - w / 2)
                tok = token(f"{road.name}/{direction}{i}/{j}")
                world.add_lane(LaneGeom(tok, "lane", [arc], w, road.speed_mps, road=road.name, offset_left_m=off,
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
            delta = _wrap(b.angle_rad - in_heading)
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
        keys.append((_wrap(arm.angle_rad - math.radians(28)), "exit", k))
        keys.append((_wrap(arm.angle_rad + math.radians(28)), "entry", k))
    keys.sort()
    ring = []
    for n, (ang, kind, k) in enumerate(keys):
        nxt = keys[(n + 1) % len(keys)][0]
        span = (nxt - ang) % (2 * math.pi)
        start = (cx + radius_m * math.cos(ang), cy + radius_m * math.sin(ang), _wrap(ang + math.pi / 2))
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

def _road_frame(world: World, lane_token: str, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x, y, h = world.lanes[lane_token].pose_at(s)
    return np.array([x, y]), np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])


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
    import shapely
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
            p1 = np.array(lane.pose_at(max(s0 - 0.0, 0.0) + 1.5)[:2])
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


def add_walkways(world: World, road: Road, width_m: float = 3.0, gap_m: float = 0.0, right_extra_m: float = 0.0,
                 skip_start_m: float = 0.0, skip_end_m: float = 0.0) -> None:
    """Walkway strips along both sides of a road (polygons following its reference line)."""
    half_left = road.median_m / 2 + road.n_backward * road.lane_width_m + gap_m
    half_right = road.median_m / 2 + road.n_forward * road.lane_width_m + gap_m + right_extra_m
    pieces = road.pieces()
    total = sum(p[3] for p in pieces)
    for off_in, off_out in ((half_left, half_left + width_m), (-half_right, -half_right - width_m)):
        inner, outer = [], []
        travelled = 0.0
        for pose, kind, k, length in pieces:
            for t in np.linspace(0.0, length, max(2, int(length // 5) + 1)):
                st = travelled + t
                if st < skip_start_m or st > total - skip_end_m:
                    continue
                x, y, h = advance(pose, kind, k, float(t))
                n = np.array([-math.sin(h), math.cos(h)])
                inner.append(np.array([x, y]) + n * off_in)
                outer.append(np.array([x, y]) + n * off_out)
            travelled += length
        if len(inner) >= 2:
            world.walkways.append(np.concatenate([np.array(inner), np.array(outer)[::-1]]))


def add_parking(world: World, road: Road, pieces: range, token, width_m: float = 2.5) -> None:
    """A parking strip right of the forward lanes over the given reference pieces, with car slots every 6.5 m."""
    off = -(road.median_m / 2 + road.n_forward * road.lane_width_m)
    for j in pieces:
        pose, kind, k, length = road.pieces()[j]
        inner = _boundary(pose, kind, k, length, off)
        outer = _boundary(pose, kind, k, length, off - width_m)
        world.parking.append(np.concatenate([inner, outer[::-1]]))
        for t in np.arange(4.0, length - 3.0, 6.5):
            x, y, h = advance(pose, kind, k, float(t))
            o = off - width_m / 2
            world.parking_slots.append((x - o * math.sin(h), y + o * math.cos(h), h))


# --------------------------------------------------------------------------- the layout

def _ends_at(road: Road) -> tuple[list[str], list[str]]:
    """(inbound, outbound) lanes of a junction arm where `road` ends."""
    return [f[-1] for f in road.forward], [b[0] for b in road.backward]


def _starts_at(road: Road) -> tuple[list[str], list[str]]:
    """(inbound, outbound) lanes of a junction arm where `road` starts."""
    return [b[-1] for b in road.backward], [f[0] for f in road.forward]


def build_world(token) -> World:
    """The embedded world: a 3+3-lane highway with an on-ramp, a winding rural road, and an urban grid with an
    all-way-stop four-way junction, a priority T-junction, a roundabout, crosswalks, walkways and parking.

    token(name) -> str makes the 32-hex record token for a name (deterministic per seed).
    """
    w = World()
    deg = math.radians
    # highway: several curve radii, 27 m/s limit, trucks; the on-ramp's acceleration lane ends (must merge)
    hw = build_road(w, Road("highway", (60.0, 150.0, 0.0),
                            [("S", 500.0), ("A", 700.0, deg(30)), ("S", 250.0), ("A", 350.0, deg(-60)), ("S", 150.0),
                             ("A", 250.0, deg(30)), ("S", 250.0)], 3, 3, 33.0, median_m=3.0), token)
    acc = []
    acc_off = -(hw.median_m / 2 + 3 * LANE_WIDTH_M + LANE_WIDTH_M / 2)
    for j in (5, 6):
        pose, kind, k, length = hw.pieces()[j]
        arc, _, _ = _offset_piece(pose, kind, k, length, acc_off)
        lane = w.add_lane(LaneGeom(token(f"highway/acc/{j}"), "lane", [arc], LANE_WIDTH_M, 27.0, road="highway",
                                   offset_left_m=acc_off,
                                   left_boundary=_boundary(pose, kind, k, length, acc_off + LANE_WIDTH_M / 2),
                                   right_boundary=_boundary(pose, kind, k, length, acc_off - LANE_WIDTH_M / 2)))
        lane.left = hw.forward[2][j]
        w.lanes[hw.forward[2][j]].right = lane.token
        acc.append(lane.token)
        w.road_areas["highway"].append(lane.token)
    w.connect(acc[0], acc[1])
    w.lanes[acc[1]].stop = "end"
    a0 = w.lanes[acc[0]].poses[0]
    ramp = build_road(w, Road("ramp", (a0[0] - 230.0, a0[1] - 38.25, 0.0), [("S", 90.0)], 1, 0, 20.0), token)
    w.add_connector(token("ramp/merge"), ramp.forward[0][-1], acc[0], 110.0, "ramp", 20.0)

    # a winding two-lane rural road: tight curves (25 .. 80 m) like highway-env's racetrack
    rural = build_road(w, Road("rural", (80.0, 700.0, 0.0),
                               [("S", 150.0), ("A", 60.0, deg(90)), ("S", 60.0), ("A", 30.0, deg(-180)), ("S", 60.0),
                                ("A", 45.0, deg(90)), ("S", 120.0), ("A", 80.0, deg(-60)), ("S", 80.0),
                                ("A", 25.0, deg(120)), ("S", 100.0), ("A", 120.0, deg(-60)), ("S", 300.0)],
                               1, 1, 22.0), token)

    # urban grid, 13.9 m/s (50 km/h)
    y0 = 1500.0
    main_a = build_road(w, Road("mainA", (300.0, y0, 0.0), [("S", 580.0)], 2, 2, 13.9), token)
    main_b = build_road(w, Road("mainB", (920.0, y0, 0.0), [("S", 560.0)], 2, 2, 13.9), token)
    main_c = build_road(w, Road("mainC", (1520.0, y0, 0.0), [("S", 480.0)], 2, 2, 13.9), token)
    main_d = build_road(w, Road("mainD", (2000.0, y0, 0.0), [("S", 255.0)], 1, 1, 12.0), token)
    north_x = build_road(w, Road("northX", (900.0, y0 + 20, math.pi / 2), [("S", 200.0), ("A", 100.0, deg(30)), ("S", 150.0)], 1, 1, 11.0), token)
    south_x = build_road(w, Road("southX", (900.0, y0 - 20, -math.pi / 2), [("S", 300.0)], 1, 1, 11.0), token)
    north_t = build_road(w, Road("northT", (1500.0, y0 + 20, math.pi / 2), [("S", 350.0)], 1, 1, 11.0), token)
    ring_e = build_road(w, Road("ringE", (2345.0, y0, 0.0), [("S", 150.0), ("A", 60.0, deg(60)), ("S", 200.0)], 1, 1, 12.0), token)
    ring_n = build_road(w, Road("ringN", (2300.0, y0 + 45, math.pi / 2), [("S", 200.0), ("A", 80.0, deg(-45)), ("S", 150.0)], 1, 1, 12.0), token)
    ring_s = build_road(w, Road("ringS", (2300.0, y0 - 45, -math.pi / 2), [("S", 250.0)], 1, 1, 12.0), token)
    # lane drop from mainC (2 lanes) to mainD (1 lane): the inner lanes continue, the outer eastbound one ends
    w.connect(main_c.forward[0][-1], main_d.forward[0][0])
    w.connect(main_d.backward[0][-1], main_c.backward[0][0])
    w.lanes[main_c.forward[1][-1]].stop = "end"

    inb, outb = _ends_at(main_a)
    arms = [Arm(inb, outb, math.pi, "yield")]  # two-way stop: the main street has priority
    inb, outb = _starts_at(main_b)
    arms.append(Arm(inb, outb, 0.0, "yield"))
    inb, outb = _starts_at(north_x)
    arms.append(Arm(inb, outb, math.pi / 2))
    inb, outb = _starts_at(south_x)
    arms.append(Arm(inb, outb, -math.pi / 2))
    build_junction(w, "fourway", arms, token)

    inb, outb = _ends_at(main_b)
    arms = [Arm(inb, outb, math.pi, "yield")]
    inb, outb = _starts_at(main_c)
    arms.append(Arm(inb, outb, 0.0, "yield"))
    inb, outb = _starts_at(north_t)
    arms.append(Arm(inb, outb, math.pi / 2, "stop"))
    build_junction(w, "tee", arms, token)

    arms = [Arm(*_ends_at(main_d), math.pi), Arm(*_starts_at(ring_e), 0.0), Arm(*_starts_at(ring_n), math.pi / 2),
            Arm(*_starts_at(ring_s), -math.pi / 2)]
    build_roundabout(w, "roundabout", (2300.0, y0), 24.0, arms, token)

    # crosswalks 4 m outside each junction, walkways, parking along the main street
    for road, at_end in ((main_a, True), (main_b, False), (north_x, False), (south_x, False), (main_b, True),
                         (main_c, False), (north_t, False), (main_d, True), (ring_e, False), (ring_n, False),
                         (ring_s, False)):
        pieces = road.pieces()
        extra = 2.5 if road in (main_a, main_b) else 0.0  # their parking strip lies between lanes and walkway
        if at_end:
            add_crossing(w, road, len(pieces) - 1, pieces[-1][3] - 5.0, right_extra_m=extra, away=-1.0)
        else:
            add_crossing(w, road, 0, 5.0, right_extra_m=extra, away=1.0)
    add_parking(w, main_a, range(2, 8), token)
    add_parking(w, main_b, range(1, 7), token)
    for road in (main_a, main_b):
        add_walkways(w, road, right_extra_m=2.5)
    for road in (main_c, main_d, north_x, south_x, north_t, ring_e, ring_n, ring_s):
        add_walkways(w, road)

    car, truck, bus, bike = "car", "truck", "bus", "bicycle"
    spawn_plan = [
        (hw.forward, 0, 0.35, ((car, 0.8), (truck, 0.2))),
        (hw.backward, 0, 0.35, ((car, 0.8), (truck, 0.2))),
        (ramp.forward, 0, 0.15, ((car, 0.9), (truck, 0.1))),
        (rural.forward, 0, 0.15, ((car, 0.9), (truck, 0.1))),
        (rural.backward, 0, 0.15, ((car, 0.9), (truck, 0.1))),
        (main_a.forward, 0, 0.12, ((car, 0.8), (bus, 0.07), (bike, 0.13))),
        (ring_e.backward, 0, 0.12, ((car, 0.85), (bike, 0.15))),
        (north_x.backward, 0, 0.06, ((car, 0.85), (bike, 0.15))),
        (south_x.backward, 0, 0.06, ((car, 1.0),)),
        (north_t.backward, 0, 0.06, ((car, 0.9), (bike, 0.1))),
        (ring_n.backward, 0, 0.08, ((car, 1.0),)),
        (ring_s.backward, 0, 0.08, ((car, 1.0),)),
    ]
    for lanes, piece, rate, mix in spawn_plan:
        for lane_pieces in lanes:
            w.spawns.append(Spawn(lane_pieces[piece], rate, mix))
    # westbound main street traffic enters at its far east end (mainC backward starts at the lane drop)
    w.spawns.append(Spawn(main_c.backward[1][0], 0.2, ((car, 0.85), (bus, 0.05), (bike, 0.10))))
    _check_extent(w)
    return w


def _check_extent(world: World) -> None:
    pts = np.concatenate([lane.poses[:, :2] for lane in world.lanes.values()] + world.walkways)
    lo, hi = pts.min(0), pts.max(0)
    if lo.min() < 5 or hi[0] > MAP_EXTENT_M[0] - 5 or hi[1] > MAP_EXTENT_M[1] - 5:
        raise ValueError(f"the embedded world leaves the {MAP_NAME} canvas: x {lo[0]:.0f}..{hi[0]:.0f}, "
                         f"y {lo[1]:.0f}..{hi[1]:.0f} (canvas {MAP_EXTENT_M})")
