"""Polylines without repeated points (zero-length segments break shapely's projections)."""
from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString


def _moved(pts: np.ndarray) -> np.ndarray:
    """(N,) bool of (N, 2) points: the first, and each one more than 1e-9 m from the point before it."""
    return np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])


def distinct_points(path_xy) -> np.ndarray:
    """(N, 2) the polyline's points without consecutive repeats (zero-length segments break projections)."""
    pts = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    return pts[_moved(pts)] if len(pts) else pts


def polyline(path_xy) -> LineString | None:
    """The polyline as a LineString without repeated points (None: fewer than two distinct points)."""
    pts = distinct_points(path_xy)
    return LineString(pts) if len(pts) >= 2 else None


def polylines(paths) -> list[LineString | None]:
    """`polyline` of each (N_k, 2) path, built in one GEOS call: the same LineStrings (None where a path has fewer
    than two distinct points), without a numpy pass and a LineString call per path (nuPlan's per-frame lanes)."""
    pts = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in paths]
    if not pts:
        return []
    sizes = np.array([len(p) for p in pts])
    flat = np.concatenate(pts)  # (sum N_k, 2)
    owner = np.repeat(np.arange(len(pts)), sizes)
    keep = _moved(flat) if len(flat) else np.zeros(0, bool)  # distinct_points' test, across the paths' joins too
    keep[(np.cumsum(sizes) - sizes)[sizes > 0]] = True  # so each path's first point is set again
    built = np.bincount(owner[keep], minlength=len(pts)) >= 2
    take = keep & built[owner]
    lines = shapely.linestrings(flat[take], indices=(np.cumsum(built) - 1)[owner[take]]) if built.any() else []
    out: list[LineString | None] = [None] * len(pts)
    for k, line in zip(np.flatnonzero(built).tolist(), lines):
        out[k] = line
    return out
