"""Arcline geometry: the nuScenes map expansion's lane primitives (straights, circular arcs, Dubins connectors).

Plain functions on poses (x [m], y [m], yaw [rad]) and arcline_path_3 records, so the devkit's
`discretize_lane` reproduces exactly the centrelines built here. A reference piece is
(start pose, kind 'S' or 'A', signed curvature [1/m], length [m]).
"""
from __future__ import annotations

import math

import numpy as np

STRAIGHT_RADIUS = 999.999  # the map expansion's radius of a straight arcline

Pose3 = tuple[float, float, float]  # (x [m], y [m], yaw [rad]) world frame


def wrap_angle(angle_rad: float) -> float:
    """The angle wrapped into [-pi, pi)."""
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi


def straight_arcline(start: Pose3, length_m: float) -> dict:
    """A straight arcline record of `length_m` [m] starting at `start`."""
    return {"start_pose": [start[0], start[1], start[2]], "shape": "LSL", "radius": STRAIGHT_RADIUS,
            "segment_length": [0.0, float(length_m), 0.0]}


def arc_arcline(start: Pose3, radius_m: float, angle_rad: float) -> dict:
    """A circular arc record: turning left for angle_rad > 0 (shape LSL), right for < 0 (RSR)."""
    return {"start_pose": [start[0], start[1], start[2]], "shape": "LSL" if angle_rad > 0 else "RSR",
            "radius": float(radius_m), "segment_length": [float(radius_m * abs(angle_rad)), 0.0, 0.0]}


def advance(pose: Pose3, kind: str, curvature: float, t_m: float) -> Pose3:
    """Pose after `t_m` [m] along a primitive: kind 'S' (curvature unused) or 'A' (signed curvature [1/m])."""
    x, y, h = pose
    if kind == "S" or abs(curvature) < 1e-12:
        return (x + t_m * math.cos(h), y + t_m * math.sin(h), h)
    k = curvature
    nh = h + k * t_m
    return (x + (math.sin(nh) - math.sin(h)) / k, y - (math.cos(nh) - math.cos(h)) / k, wrap_angle(nh))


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


def offset_arcline(pose: Pose3, kind: str, k: float, length_m: float, off_m: float) -> dict:
    """The arcline of a lane at lateral offset `off_m` [m] (left positive) of a reference piece."""
    x, y, h = pose
    start = (x - off_m * math.sin(h), y + off_m * math.cos(h), h)
    if kind == "S":
        return straight_arcline(start, length_m)
    radius = 1.0 / abs(k)
    r_off = radius - off_m if k > 0 else radius + off_m
    if r_off <= 0.5:
        raise ValueError(f"lane offset {off_m} m does not fit a curve of radius {radius} m")
    return arc_arcline(start, r_off, length_m * k)


def offset_points(pose: Pose3, kind: str, k: float, length_m: float, off_m: float) -> np.ndarray:
    """(M, 2) points of the reference piece offset by `off_m` [m], the end points computed from the piece poses."""
    n = max(2, int(math.ceil(length_m / 2.0)) + 1) if kind == "A" else 2
    pts = []
    for t in np.linspace(0.0, length_m, n):
        x, y, h = advance(pose, kind, k, float(t))
        pts.append((x - off_m * math.sin(h), y + off_m * math.cos(h)))
    return np.array(pts)
