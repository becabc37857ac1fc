"""Polylines without repeated points (zero-length segments break shapely's projections)."""
from __future__ import annotations

import numpy as np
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
