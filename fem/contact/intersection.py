"""Segment-triangle intersection in floating point (Moller-Trumbore), vectorised."""
from __future__ import annotations

import numpy as np


def segment_triangle_intersects(p0, p1, t0, t1, t2, tol: float = 0.0) -> np.ndarray:
    """(P,) True where segment p0 -> p1 crosses triangle (t0, t1, t2) (all (P, 3) float64).

    Barycentrics and the segment parameter must lie in [-tol, 1 + tol]; ``tol`` > 0 also counts
    near-misses (relative to the triangle). A segment in the triangle's plane counts as missing.
    """
    d = p1 - p0
    e1, e2 = t1 - t0, t2 - t0
    q = np.cross(d, e2)
    det = (e1 * q).sum(1)
    scale = np.linalg.norm(d, axis=1) * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    ok = np.abs(det) > 1e-14 * np.maximum(scale, 1e-300)     # not parallel to the plane
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0 - t0
    u = (s * q).sum(1) * inv
    r = np.cross(s, e1)
    v = (d * r).sum(1) * inv
    t = (e2 * r).sum(1) * inv
    return ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t >= -tol) & (t <= 1 + tol)
