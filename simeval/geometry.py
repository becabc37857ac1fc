"""Geometry used everywhere: world <-> agent frame, polyline resampling, cubic Bézier lanes, oriented boxes.

The agent frame has the agent's heading along +y and its left along -x (the
nuscenes-devkit convention of `convert_global_coords_to_local`). These are the
only world <-> agent transforms in simeval; every other module calls them. A source
whose world is not right-handed turns it into one first (`scenarios.highway` flips
highway-env's y-down screen axis) and then calls these.
"""
from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Polygon

from simeval.scene import MapLayers, Pose

LANE_RESOLUTION_M = 1.0  # [m] the paper's lane discretization
MAX_RESAMPLED_POINTS = 1_000_000  # a resampled polyline longer than this is a wrong step_m, not a lane


def _rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def world_to_agent(xy, pose: Pose) -> np.ndarray:
    """(..., 2) world coordinates [m] -> (..., 2) agent-frame coordinates [m]."""
    xy = np.asarray(xy, dtype=np.float64)
    rot = _rotation(np.pi / 2 - pose.yaw_rad)
    return (xy - (pose.x_m, pose.y_m)) @ rot.T


def agent_to_world(xy, pose: Pose) -> np.ndarray:
    """(..., 2) agent-frame coordinates [m] -> (..., 2) world coordinates [m]."""
    xy = np.asarray(xy, dtype=np.float64)
    rot = _rotation(pose.yaw_rad - np.pi / 2)
    return xy @ rot.T + (pose.x_m, pose.y_m)


def yaw_world_to_agent(yaw_rad, pose: Pose):
    """World heading [rad] -> agent-frame heading [rad], wrapped to (-pi, pi]. The target maps to pi/2."""
    return wrap_angle(np.asarray(yaw_rad) + np.pi / 2 - pose.yaw_rad)


def yaw_agent_to_world(yaw_rad, pose: Pose):
    """Agent-frame heading [rad] -> world heading [rad], wrapped to (-pi, pi]."""
    return wrap_angle(np.asarray(yaw_rad) - np.pi / 2 + pose.yaw_rad)


def wrap_angle(angle_rad):
    """Wrap angles [rad] to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(angle_rad, dtype=np.float64), 2 * np.pi)


def polyline_lengths(points: np.ndarray) -> np.ndarray:
    """(N,) cumulative arc length [m] of a (N, 2) polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def _check_step(where: str, step_m) -> None:
    if not (isinstance(step_m, (int, float, np.integer, np.floating)) and np.isfinite(step_m) and step_m > 0):
        raise ValueError(f"{where}: step_m must be a positive number of metres, got {step_m!r}")


def resample_polyline(points, step_m: float = LANE_RESOLUTION_M) -> np.ndarray:
    """Points every `step_m` [m] of arc length along a polyline, first and last point kept.

    (N, 2) -> (M, 2) with M = ceil(length / step) + 1 (the last interval may be shorter).
    """
    _check_step("resample_polyline", step_m)
    points = np.asarray(points, dtype=np.float64)
    s = polyline_lengths(points)
    keep = np.concatenate([[True], np.diff(s) > 1e-12])  # drop repeated points
    points, s = points[keep], s[keep]
    total = s[-1]
    if total <= 0:
        return points[:1].copy()
    if total / step_m > MAX_RESAMPLED_POINTS:
        raise ValueError(f"resample_polyline: a {total:.1f} m polyline every {step_m!r} m would need more than "
                         f"{MAX_RESAMPLED_POINTS} points; use a larger step_m")
    n = int(np.ceil(total / step_m - 1e-9))
    stations = np.minimum(np.arange(n + 1) * step_m, total)
    return np.stack([np.interp(stations, s, points[:, 0]), np.interp(stations, s, points[:, 1])], axis=1)


def _bernstein(t: np.ndarray) -> np.ndarray:
    """(N,) parameters -> (N, 4) cubic Bernstein basis."""
    u = 1.0 - t
    return np.stack([u**3, 3 * u**2 * t, 3 * u * t**2, t**3], axis=-1)


def bezier_points(ctrl, n: int = 50) -> np.ndarray:
    """(n, 2) points of the cubic Bézier with control points `ctrl` (4, 2) at n uniform parameters in [0, 1]."""
    ctrl = np.asarray(ctrl, dtype=np.float64)
    if ctrl.shape != (4, 2):
        raise ValueError(f"bezier_points: expected control points of shape (4, 2), got {ctrl.shape}")
    return _bernstein(np.linspace(0.0, 1.0, n)) @ ctrl


def fit_cubic_bezier(points, step_m: float = LANE_RESOLUTION_M, refine: bool = False, max_iter: int = 50) -> np.ndarray:
    """Fit a cubic Bézier to a lane polyline; returns its control points (4, 2) [m].

    The first and last control points are the lane's ends. The lane is resampled
    every `step_m` (the paper's 1 m discretization), each resampled point gets
    its chord-length parameter t in [0, 1], and the two inner control points are
    the closed-form linear least-squares solution of
    B(t_i) = b0(t_i) P0 + b1(t_i) P1 + b2(t_i) P2 + b3(t_i) P3 ~ q_i.
    A lane too short to constrain them (2 points, or under ~2 m) gets the inner
    points at thirds of the chord: the straight segment, which is exact there.

    refine=True goes on from that closed-form fit and optimises the parameters
    t_i together with the inner control points (Levenberg-Marquardt on the
    squared distances, endpoints fixed). Chord length is not the parameter a
    Bézier is traced with, so only the refined fit recovers a curve sampled
    from a Bézier exactly; it costs ~10x the closed form (see benchmarks/).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"fit_cubic_bezier: expected points of shape (N, 2), got {pts.shape}")
    if len(pts) < 2:
        raise ValueError(f"fit_cubic_bezier: a lane needs at least 2 points, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("fit_cubic_bezier: points contain NaN or inf")
    _check_step("fit_cubic_bezier", step_m)
    p0, p3 = pts[0], pts[-1]
    thirds = np.stack([p0, p0 + (p3 - p0) / 3, p0 + 2 * (p3 - p0) / 3, p3])
    if len(pts) == 2:
        return thirds
    q = resample_polyline(pts, step_m)
    s = polyline_lengths(q)
    if len(q) < 4 or s[-1] <= 0:
        return thirds
    t = s / s[-1]
    basis = _bernstein(t)  # (N, 4)
    a = basis[:, 1:3]  # (N, 2)
    rhs = q - np.outer(basis[:, 0], p0) - np.outer(basis[:, 3], p3)  # (N, 2)
    ata = a.T @ a
    if np.linalg.cond(ata) > 1e12:
        return thirds
    inner = np.linalg.solve(ata, a.T @ rhs)  # (2, 2)
    ctrl = np.stack([p0, inner[0], inner[1], p3])
    return _refine_bezier(q, t, ctrl, max_iter) if refine else ctrl


def _refine_bezier(q: np.ndarray, t: np.ndarray, ctrl: np.ndarray, max_iter: int) -> np.ndarray:
    """Levenberg-Marquardt over (P1, P2, t_1..t_{N-2}); the t block is diagonal, eliminated by Schur complement."""

    def cost(c: np.ndarray, tt: np.ndarray) -> float:
        return float(((_bernstein(tt) @ c - q) ** 2).sum())

    best, lam = cost(ctrl, t), 1e-6
    for _ in range(max_iter):
        basis, u = _bernstein(t), 1.0 - t
        r = basis @ ctrl - q  # (N, 2)
        d1 = 3 * (np.outer(u**2, ctrl[1] - ctrl[0]) + np.outer(2 * u * t, ctrl[2] - ctrl[1]) + np.outer(t**2, ctrl[3] - ctrl[2]))
        d1[0] = d1[-1] = 0.0  # the endpoints keep t = 0 and t = 1
        jp = np.zeros((len(q), 2, 4))  # d r_i / d (P1x, P1y, P2x, P2y)
        jp[:, 0, 0] = jp[:, 1, 1] = basis[:, 1]
        jp[:, 0, 2] = jp[:, 1, 3] = basis[:, 2]
        h_pp = np.einsum("nai,naj->ij", jp, jp)  # (4, 4)
        h_pt = np.einsum("nai,na->ni", jp, d1)  # (N, 4)
        h_tt = (d1 * d1).sum(1) * (1 + lam) + 1e-12  # (N,)
        g_p, g_t = np.einsum("nai,na->i", jp, r), (d1 * r).sum(1)
        schur = h_pp * (1 + lam * np.eye(4)) - np.einsum("ni,nj->ij", h_pt / h_tt[:, None], h_pt)
        d_p = -np.linalg.solve(schur, g_p - (h_pt * (g_t / h_tt)[:, None]).sum(0))
        d_t = -(g_t + h_pt @ d_p) / h_tt
        cand = ctrl.copy()
        cand[1] += d_p[:2]
        cand[2] += d_p[2:]
        cand_t = np.clip(t + d_t, 0.0, 1.0)
        c = cost(cand, cand_t)
        if c < best:
            converged = best - c < 1e-12 * max(best, 1e-30) or c < 1e-20
            ctrl, t, best, lam = cand, cand_t, c, lam * 0.1
            if converged:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return ctrl


def bezier_fit_error(points, ctrl, n: int = 1000) -> tuple[float, float]:
    """Max and mean distance [m] from the lane's 1 m resampled points to the Bézier curve (sampled densely)."""
    q = resample_polyline(np.asarray(points, dtype=np.float64))
    curve = bezier_points(ctrl, n)
    d = np.sqrt(((q[:, None, :] - curve[None, :, :]) ** 2).sum(-1)).min(axis=1)
    # refine against the curve's segments, not only its samples
    seg_a, seg_b = curve[:-1], curve[1:]
    ab = seg_b - seg_a
    denom = np.maximum((ab**2).sum(-1), 1e-18)
    tt = np.clip((((q[:, None, :] - seg_a[None]) * ab[None]).sum(-1)) / denom[None], 0.0, 1.0)
    proj = seg_a[None] + tt[..., None] * ab[None]
    d = np.minimum(d, np.sqrt(((q[:, None, :] - proj) ** 2).sum(-1)).min(axis=1))
    return float(d.max()), float(d.mean())


def box_corners(xy, yaw_rad, length_m, width_m) -> np.ndarray:
    """(..., 4, 2) [m] corners of oriented boxes (front-left, rear-left, rear-right, front-right): centres
    xy (..., 2) [m], headings yaw [rad] (length along the heading) and sizes broadcast to (...)."""
    xy = np.asarray(xy, dtype=np.float64)
    shape = xy.shape[:-1]
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=np.float64), shape)
    lx = np.broadcast_to(np.asarray(length_m, dtype=np.float64) / 2, shape)[..., None] * np.array([1.0, -1.0, -1.0, 1.0])
    ly = np.broadcast_to(np.asarray(width_m, dtype=np.float64) / 2, shape)[..., None] * np.array([1.0, 1.0, -1.0, -1.0])
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    return np.stack([xy[..., 0, None] + lx * c - ly * s, xy[..., 1, None] + lx * s + ly * c], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of oriented boxes: corners a, b (..., 4, 2) (broadcast) -> (...) bool."""
    overlap = np.ones(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]), dtype=bool)
    for box in (a, b):
        for e in (box[..., 1, :] - box[..., 0, :], box[..., 2, :] - box[..., 1, :]):
            axis = np.stack([-e[..., 1], e[..., 0]], axis=-1)[..., None, :]
            pa, pb = (a * axis).sum(-1), (b * axis).sum(-1)
            overlap &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return overlap


def box_polygon(xy, yaw_rad: float, length_m: float, width_m: float) -> Polygon:
    """The oriented box of an agent as a shapely Polygon (see `box_corners`)."""
    return Polygon(box_corners(xy, yaw_rad, length_m, width_m))


def drivable_geometry(layers: MapLayers):
    """The drivable area of a Scene's map layers as one shapely geometry (holes cut out), agent frame;
    None when there is none."""
    if not layers.drivable_area:
        return None
    area = shapely.union_all([shapely.make_valid(Polygon(p)) for p in layers.drivable_area])
    if layers.drivable_holes:
        area = area.difference(shapely.union_all([shapely.make_valid(Polygon(h)) for h in layers.drivable_holes]))
    return None if area.is_empty else area
