"""Polylines without repeated points (zero-length segments break shapely's projections)."""
from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString


def distinct_points(path_xy) -> np.ndarray:
    """(N, 2) the polyline's points without consecutive repeats (zero-length segments break projections)."""
    pts = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(pts):
        pts = pts[np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])]
    return pts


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
    keep = np.ones(len(flat), bool)
    keep[1:] = np.linalg.norm(np.diff(flat, axis=0), axis=1) > 1e-9  # distinct_points' test, row by row
    keep[(np.cumsum(sizes) - sizes)[sizes > 0]] = True  # each path's first point
    built = np.bincount(owner[keep], minlength=len(pts)) >= 2
    take = keep & built[owner]
    lines = shapely.linestrings(flat[take], indices=(np.cumsum(built) - 1)[owner[take]]) if built.any() else []
    out: list[LineString | None] = [None] * len(pts)
    for k, line in zip(np.flatnonzero(built).tolist(), lines):
        out[k] = line
    return out
