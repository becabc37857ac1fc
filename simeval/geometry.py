"""Geometry used everywhere: world <-> agent frame, polyline resampling, cubic Bézier lanes, oriented boxes.

The agent frame has the agent's heading along +y and its left along -x (the
nuscenes-devkit convention of `convert_global_coords_to_local`). These are the
only world <-> agent transforms in simeval; every other module calls them. A source
whose world is not right-handed turns it into one first (`scenarios.highway` flips
highway-env's y-down screen axis) and then calls these.
"""
from __future__ import annotations

import functools

import numpy as np
import shapely
from shapely.geometry import Polygon

from simeval.scene import MapLayers, Pose

LANE_RESOLUTION_M = 1.0  # [m] the paper's lane discretization
MAX_RESAMPLED_POINTS = 1_000_000  # a resampled polyline longer than this is a wrong step_m, not a lane


@functools.lru_cache(maxsize=64)
def _rotation(theta: float) -> np.ndarray:
    """(2, 2) read-only rotation by theta [rad], kept for the last angles: a Scene, its raster and its prompt turn
    dozens of arrays by one pose's angle."""
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    rot.setflags(write=False)
    return rot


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


def _derivatives(ctrl: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivatives (N, 2) of the cubic Bézier `ctrl` (4, 2) at parameters t (N,)."""
    u = 1.0 - t
    legs = np.diff(ctrl, axis=0)  # (3, 2)
    first = 3 * (np.outer(u**2, legs[0]) + np.outer(2 * u * t, legs[1]) + np.outer(t**2, legs[2]))
    second = 6 * (np.outer(u, legs[1] - legs[0]) + np.outer(t, legs[2] - legs[1]))
    return first, second


def bezier_points(ctrl, n: int = 50) -> np.ndarray:
    """(n, 2) points of the cubic Bézier with control points `ctrl` (4, 2) at n uniform parameters in [0, 1]."""
    ctrl = np.asarray(ctrl, dtype=np.float64)
    if ctrl.shape != (4, 2):
        raise ValueError(f"bezier_points: expected control points of shape (4, 2), got {ctrl.shape}")
    return _bernstein(np.linspace(0.0, 1.0, n)) @ ctrl


REFINE_SPEED_RATIOS = (0.25, 4.0)  # end-to-start speed ratios of the refinement's extra starts (see fit_cubic_bezier)
REFINE_PROBE_ITER = 3  # Levenberg-Marquardt steps an extra start gets to beat the fit so far before it is dropped
REFINE_STEP_TOL = 1e-10  # the refinement stops at a control-point step below this fraction of the lane length
# the refinement keeps each inner control point within this many lane lengths of its end: a cubic can trace a
# short, nearly straight lane with a handle kilometres long and its points crowded near one end, a valley of
# the cost that runs off to infinity (and, that far, rotating the lane changes the result); lane-like curves
# have handles under a lane length
REFINE_MAX_HANDLE = 2.0
# refine=None refines a closed-form fit that misses a resampled lane point by more than this: straight and gently
# curved lanes (most of them) keep the closed form, the few it fits loosely are refined (see fit_cubic_bezier)
REFINE_ABOVE_M = 0.1  # [m]
REFINE_MAX_ITER = 50  # Levenberg-Marquardt steps of refine=True: recovering a sampled Bézier exactly takes up to ~50
REFINE_AUTO_MAX_ITER = 15  # those of refine=None: as close on real lanes (none is a Bézier) at a third of the cost


def fit_cubic_bezier(points, step_m: float = LANE_RESOLUTION_M, refine: bool | None = None,
                     max_iter: int | None = None) -> np.ndarray:
    """Fit a cubic Bézier to a lane polyline; returns its control points (4, 2) [m].

    The first and last control points are the lane's ends. The lane is resampled
    every `step_m` (the paper's 1 m discretization), each resampled point gets
    its chord-length parameter t in [0, 1], and the two inner control points are
    the closed-form linear least-squares solution of
    B(t_i) = b0(t_i) P0 + b1(t_i) P1 + b2(t_i) P2 + b3(t_i) P3 ~ q_i.
    A lane too short to constrain them (2 points, or under ~2 m) gets the inner
    points at thirds of the chord: the straight segment, which is exact there.

    refine=True goes on from that closed-form fit and minimises the squared
    distances of the points to the curve: Levenberg-Marquardt over the inner
    control points and the parameters t_i (endpoints fixed), each t_i moved back
    onto the closest point of the curve after every step, at most `max_iter`
    (default REFINE_MAX_ITER) steps from a start. Chord length is not the parameter a Bézier is traced with, so only
    the refined fit recovers a curve sampled from a Bézier exactly. Cubics whose
    control points lie metres apart can run within millimetres of each other
    (shared ends, end tangents and end curvatures), so the distances have
    distant local minima; when the Bézier traces the lane at an uneven speed, the
    chord-length start lies in the wrong one. Two more starts, parametrised as a
    curve whose speed grows 4x or falls 4x from end to end (REFINE_SPEED_RATIOS),
    get REFINE_PROBE_ITER steps each and are followed on when they beat the fit
    so far. It costs ~20x the closed form (see benchmarks/).

    refine=None (the default, the prompts' fit) refines only where the closed-form
    fit misses a resampled point by more than REFINE_ABOVE_M (distance to the
    curve's closest point), with at most REFINE_AUTO_MAX_ITER steps: on the embedded
    val split's prompt lanes that refines 15 % of them, and the per-lane maximum error falls from p99 0.65 m to 0.30 m at
    ~7x the closed form's time (`python benchmarks/representations.py`).

    The last FIT_MEMO_SIZE fits are remembered by their exact input: a parked car's scenes repeat their lanes
    sample after sample, and the refinement is most of a Bézier prompt's time.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"fit_cubic_bezier: expected points of shape (N, 2), got {pts.shape}")
    if len(pts) < 2:
        raise ValueError(f"fit_cubic_bezier: a lane needs at least 2 points, got {len(pts)}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("fit_cubic_bezier: points contain NaN or inf")
    _check_step("fit_cubic_bezier", step_m)
    key = (pts.tobytes(), len(pts), float(step_m), refine, max_iter)
    ctrl = _FIT_MEMO.get(key)
    if ctrl is None:
        if len(_FIT_MEMO) >= FIT_MEMO_SIZE:
            _FIT_MEMO.clear()
        ctrl = _FIT_MEMO[key] = _fit_cubic_bezier(pts, step_m, refine, max_iter)
    return ctrl.copy()


FIT_MEMO_SIZE = 4096  # fits fit_cubic_bezier remembers (a few MB)
_FIT_MEMO: dict[tuple, np.ndarray] = {}


def _fit_cubic_bezier(pts: np.ndarray, step_m: float, refine: bool | None, max_iter: int | None) -> np.ndarray:
    """fit_cubic_bezier of checked (N, 2) float64 points."""
    p0, p3 = pts[0], pts[-1]
    thirds = np.stack([p0, p0 + (p3 - p0) / 3, p0 + 2 * (p3 - p0) / 3, p3])
    if len(pts) == 2:
        return thirds
    q = resample_polyline(pts, step_m)
    q[0], q[-1] = p0, p3  # the control points take the ends from q: exactly the lane's, not interpolated
    s = polyline_lengths(q)
    if len(q) < 4 or s[-1] <= 0:
        return thirds
    chord = s / s[-1]
    ctrl = _inner_least_squares(q, chord)
    if ctrl is None:
        return thirds
    if refine is None:
        refine = _max_miss(q, ctrl, chord) > REFINE_ABOVE_M
        max_iter = REFINE_AUTO_MAX_ITER if max_iter is None else max_iter
    max_iter = REFINE_MAX_ITER if max_iter is None else max_iter
    return _refine_bezier(q, chord, ctrl, s[-1], max_iter) if refine else ctrl


def _max_miss(q: np.ndarray, ctrl: np.ndarray, t: np.ndarray) -> float:
    """[m] the largest distance from the points q (N, 2) to the Bézier `ctrl`, each at its closest parameter
    (Newton from t)."""
    return float(np.sqrt(((_bernstein(_closest_parameters(q, ctrl, t)) @ ctrl - q) ** 2).sum(1)).max())


def _inner_least_squares(q: np.ndarray, t: np.ndarray) -> np.ndarray | None:
    """(4, 2) control points with the ends of q (N, 2) and the inner two fitting B(t_i) ~ q_i; None when the
    parameters t (N,) do not constrain them."""
    basis = _bernstein(t)  # (N, 4)
    a = basis[:, 1:3]  # (N, 2)
    rhs = q - np.outer(basis[:, 0], q[0]) - np.outer(basis[:, 3], q[-1])  # (N, 2)
    ata = a.T @ a
    if np.linalg.cond(ata) > 1e12:
        return None
    inner = np.linalg.solve(ata, a.T @ rhs)  # (2, 2)
    return np.stack([q[0], inner[0], inner[1], q[-1]])


def _speed_ratio_parameters(chord: np.ndarray, ratio: float) -> np.ndarray:
    """The parameters t at the chord-length fractions `chord` of a curve whose speed changes linearly in t to
    `ratio` times its start speed: the inverse of s(t) = (t + (ratio - 1) t^2 / 2) / ((ratio + 1) / 2)."""
    a = (ratio - 1) / 2
    return 2 * chord * (1 + a) / (1 + np.sqrt(1 + 4 * a * (1 + a) * chord))


def _closest_parameters(q: np.ndarray, ctrl: np.ndarray, t: np.ndarray, newton_steps: int = 2) -> np.ndarray:
    """(N,) parameters of the points of the Bézier `ctrl` closest to q (N, 2), by Newton steps from t; the
    first and last stay 0 and 1."""
    for _ in range(newton_steps):
        r = _bernstein(t) @ ctrl - q  # (N, 2)
        first, second = _derivatives(ctrl, t)
        slope = (first * r).sum(1)
        speed2 = (first * first).sum(1)
        curv = speed2 + (second * r).sum(1)
        # where the distance is not convex in t, a Gauss-Newton step (speed^2) still goes downhill
        t = np.clip(t - slope / (np.where(curv > 0, curv, speed2) + 1e-300), 0.0, 1.0)
        t[0], t[-1] = 0.0, 1.0
    return t


def _refine_bezier(q: np.ndarray, chord: np.ndarray, ctrl: np.ndarray, length_m: float, max_iter: int) -> np.ndarray:
    """The refined fit of `fit_cubic_bezier`: from the chord-length fit `ctrl`, then the probes of the other starts."""
    best, _, best_cost = _levenberg_marquardt(q, _closest_parameters(q, ctrl, chord), ctrl, length_m, max_iter)
    if best_cost <= len(q) * (REFINE_STEP_TOL * length_m) ** 2:
        return best  # exact up to rounding (a straight lane): another start would only pick by rounding
    for ratio in REFINE_SPEED_RATIOS:
        t = _speed_ratio_parameters(chord, ratio)
        start = _inner_least_squares(q, t)
        if start is None:
            continue
        probe, t, cost = _levenberg_marquardt(q, _closest_parameters(q, start, t), start, length_m,
                                              min(REFINE_PROBE_ITER, max_iter))
        if cost < best_cost:
            best, _, best_cost = _levenberg_marquardt(q, t, probe, length_m, max_iter)
    return best


def _levenberg_marquardt(q: np.ndarray, t: np.ndarray, ctrl: np.ndarray, length_m: float, max_iter: int
                         ) -> tuple[np.ndarray, np.ndarray, float]:
    """Minimise sum |B(t_i) - q_i|^2 over (P1, P2, t_1..t_{N-2}) from `ctrl`, `t`; returns the control points
    (4, 2), the parameters (N,) and the cost [m^2].

    The t block of the normal equations is diagonal and is eliminated by Schur complement; after each step the
    t_i move to the closest points of the new curve. The damping follows Nielsen's rule (it shrinks by how
    well the linear model predicted the decrease): a plain x10 / x0.1 rule alternates between rejected
    Gauss-Newton steps and steps too short along the long, curved valleys of this cost.
    """

    def cost(c: np.ndarray, tt: np.ndarray) -> float:
        return float(((_bernstein(tt) @ c - q) ** 2).sum())

    best, lam, grow = cost(ctrl, t), 1e-6, 2.0
    for _ in range(max_iter):
        basis = _bernstein(t)  # (N, 4)
        inner = basis[:, 1:3]  # (N, 2) the basis of P1 and P2
        r = basis @ ctrl - q  # (N, 2)
        d1 = _derivatives(ctrl, t)[0]  # (N, 2)
        d1[0] = d1[-1] = 0.0  # the endpoints keep t = 0 and t = 1
        # the parameters are (P1x, P1y, P2x, P2y): d r_i / d P_k = inner[i, k] for each coordinate alone
        h_pp = np.kron(inner.T @ inner, np.eye(2))  # (4, 4)
        h_pt = (inner[:, :, None] * d1[:, None, :]).reshape(-1, 4)  # (N, 4)
        h_tt0 = (d1 * d1).sum(1)  # (N,)
        h_tt = h_tt0 * (1 + lam) + 1e-12
        g_p, g_t = (inner.T @ r).reshape(4), (d1 * r).sum(1)
        schur = h_pp * (1 + lam * np.eye(4)) - (h_pt / h_tt[:, None]).T @ h_pt
        try:
            d_p = -np.linalg.solve(schur, g_p - (g_t / h_tt) @ h_pt)
        except np.linalg.LinAlgError:  # singular (a degenerate curve): more damping makes it regular
            d_p = None
        if d_p is not None and np.abs(d_p).max() <= REFINE_STEP_TOL * length_m:
            break
        c = np.inf
        if d_p is not None:
            d_t = -(g_t + h_pt @ d_p) / h_tt
            cand = ctrl.copy()
            cand[1:3] += d_p.reshape(2, 2)
            handles = np.linalg.norm(cand[1:3] - cand[[0, 3]], axis=1)
            if handles.max() <= REFINE_MAX_HANDLE * length_m:  # else rejected: a step down the runaway valley
                cand_t = _closest_parameters(q, cand, np.clip(t + d_t, 0.0, 1.0))
                c = cost(cand, cand_t)
        if c < best:
            # the decrease the damped linear model predicts: (d . (lam D d) - g . d) / 2
            predicted = 0.5 * (lam * (np.diag(h_pp) @ d_p**2 + h_tt0 @ d_t**2) - g_p @ d_p - g_t @ d_t)
            gain = (best - c) / max(predicted, 1e-300)
            ctrl, t, best = cand, cand_t, c
            lam *= max(1 / 3, 1 - (2 * gain - 1) ** 3)
            grow = 2.0
        else:
            lam *= grow
            grow *= 2.0
            if lam > 1e8:
                break
    return ctrl, t, best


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


_CORNER_LONGITUDINAL = np.array([1.0, -1.0, -1.0, 1.0])  # front-left, rear-left, rear-right, front-right
_CORNER_LATERAL = np.array([1.0, 1.0, -1.0, -1.0])


def box_corners(xy, yaw_rad, length_m, width_m) -> np.ndarray:
    """(..., 4, 2) [m] corners of oriented boxes (front-left, rear-left, rear-right, front-right): centres
    xy (..., 2) [m], headings yaw [rad] (length along the heading) and sizes broadcast to (...)."""
    xy = np.asarray(xy, dtype=np.float64)
    shape = xy.shape[:-1]

    def per_box(value) -> np.ndarray:  # (...) (a call at every step of every episode: no copy when it is so already)
        arr = np.asarray(value, dtype=np.float64)
        return arr if arr.shape == shape else np.broadcast_to(arr, shape)

    yaw = per_box(yaw_rad)
    lx = (per_box(length_m) / 2)[..., None] * _CORNER_LONGITUDINAL
    ly = (per_box(width_m) / 2)[..., None] * _CORNER_LATERAL
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    out = np.empty(shape + (4, 2))
    out[..., 0] = xy[..., 0, None] + lx * c - ly * s
    out[..., 1] = xy[..., 1, None] + lx * s + ly * c
    return out


def one_box_corners(xy: np.ndarray, yaw_rad: float, length_m: float, width_m: float) -> np.ndarray:
    """(4, 2) [m] `box_corners` of one box (centre xy (2,) [m], scalars), bit for bit, in a third of its calls (the
    ego's box at every step): the same operations per element without the broadcasting."""
    lx, ly = (float(length_m) / 2) * _CORNER_LONGITUDINAL, (float(width_m) / 2) * _CORNER_LATERAL  # (4,)
    c, s = np.cos(float(yaw_rad)), np.sin(float(yaw_rad))
    out = np.empty((4, 2))
    out[:, 0] = xy[0] + lx * c - ly * s
    out[:, 1] = xy[1] + lx * s + ly * c
    return out


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of oriented boxes: corners a, b (..., 4, 2) (broadcast) -> (...) bool."""
    overlap = np.ones(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]), dtype=bool)
    for box in (a, b):
        for e in (box[..., 1, :] - box[..., 0, :], box[..., 2, :] - box[..., 1, :]):
            axis = np.stack([-e[..., 1], e[..., 0]], axis=-1)[..., None, :]
            pa, pb = (a * axis).sum(-1), (b * axis).sum(-1)
            overlap &= (pa.max(-1) >= pb.min(-1)) & (pb.max(-1) >= pa.min(-1))
    return overlap


def drivable_geometry(layers: MapLayers):
    """The drivable area of a Scene's map layers as one shapely geometry (holes cut out), agent frame;
    None when there is none."""
    if not layers.drivable_area:
        return None
    area = shapely.union_all([shapely.make_valid(Polygon(p)) for p in layers.drivable_area])
    if layers.drivable_holes:
        area = area.difference(shapely.union_all([shapely.make_valid(Polygon(h)) for h in layers.drivable_holes]))
    return None if area.is_empty else area
