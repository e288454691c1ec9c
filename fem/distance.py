"""Point-triangle squared distance with exact gradient and Hessian, vectorised.

The squared distance ``s = |p - c|^2`` to the closest point ``c`` of the
triangle is smooth inside each Voronoi region of the triangle: vertex (PP),
edge (PE) or face (PT). In every region ``c = sum_j w_j t_j`` with weights
affine in 0, 1 or 2 free parameters theta that minimise ``s``; the envelope
theorem then gives the derivatives in one formula for all regions::

    grad s = 2 A^T r,                     A = [I, -w0 I, -w1 I, -w2 I]
    hess s = 2 A^T A - G (2 E^T E)^-1 G^T   (Schur complement over theta)

with ``r = p - c``, ``E_k = dc/dtheta_k`` and ``G_k = d(grad s)/dtheta_k``.
Region codes follow IPC Toolkit's ``PointTriangleDistanceType``: 0-2 vertex
t0..t2, 3-5 edge t0t1, t1t2, t2t0, 6 face. DOF order per pair is
``(p, t0, t1, t2)``, 12 values.
"""
from __future__ import annotations

import numpy as np

PP0, PP1, PP2, PE0, PE1, PE2, PT = range(7)
TRIANGLE_EDGES = np.array([[0, 1], [1, 2], [2, 0]])


def _as_tri(p, t0, t1, t2):
    p = np.atleast_2d(np.asarray(p, dtype=np.float64))
    tri = np.stack([np.atleast_2d(np.asarray(t, dtype=np.float64)) for t in (t0, t1, t2)], axis=1)
    if p.shape[-1] != 3 or tri.shape[0] != p.shape[0]:
        raise ValueError(f"p and t0, t1, t2 must all be (P, 3); got p {p.shape}, triangles {tri.shape}")
    return p, tri


def _face_solve(p, tri):
    """(P, 2) face parameters (u, v) of p and (P,) bool: the triangle is degenerate (zero area),
    where (u, v) = (0, 0) and no point is inside it."""
    e1, e2, w = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], p - tri[:, 0]
    a, b, c = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d, e = (e1 * w).sum(1), (e2 * w).sum(1)
    det = a * c - b * b
    flat = ~(det > 0)
    det = np.where(flat, np.inf, det)
    return np.stack([(c * d - b * e) / det, (a * e - b * d) / det], axis=1), flat


def face_params(p, tri):
    """(P, 2) parameters (u, v) of the projection of p on the triangle's plane ((0, 0) on a
    degenerate triangle)."""
    return _face_solve(p, tri)[0]


def point_triangle_distance_type(p, t0, t1, t2) -> np.ndarray:
    """Voronoi region of the closest point.

    Parameters
    ----------
    p, t0, t1, t2 : (P, 3) float64
        Points and triangle corners.

    Returns
    -------
    (P,) int64 region codes 0..6 (see module docstring).
    """
    p, tri = _as_tri(p, t0, t1, t2)
    uv, flat = _face_solve(p, tri)
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv.sum(1) <= 1) & ~flat
    best = np.full(len(p), np.inf)
    kind = np.full(len(p), PT, dtype=np.int64)
    for k, (i, j) in enumerate(TRIANGLE_EDGES):          # 3 edges, vectorised over pairs
        a, e = tri[:, i], tri[:, j] - tri[:, i]
        t = np.clip(((p - a) * e).sum(1) / np.maximum((e * e).sum(1), 1e-300), 0.0, 1.0)
        s = ((p - a - t[:, None] * e) ** 2).sum(1)
        code = np.where(t <= 0.0, i, np.where(t >= 1.0, j, PE0 + k))
        better = s < best
        best = np.where(better, s, best)
        kind = np.where(better, code, kind)
    return np.where(inside, PT, kind)


def _region_weights(p, tri, kind):
    """Weights w (P, 3) of the closest point and their parameter directions D (P, k, 3)."""
    n = len(p)
    w = np.zeros((n, 3))
    D = np.zeros((n, 2, 3))
    nparam = np.zeros(n, dtype=np.int64)
    pp = kind <= PP2
    w[pp, kind[pp]] = 1.0
    pe = (kind >= PE0) & (kind <= PE2)
    if pe.any():
        ij = TRIANGLE_EDGES[kind[pe] - PE0]
        rows = np.nonzero(pe)[0]
        a, b = tri[rows, ij[:, 0]], tri[rows, ij[:, 1]]
        e = b - a
        t = ((p[rows] - a) * e).sum(1) / np.maximum((e * e).sum(1), 1e-300)
        w[rows, ij[:, 0]], w[rows, ij[:, 1]] = 1.0 - t, t
        D[rows, 0, ij[:, 0]], D[rows, 0, ij[:, 1]] = -1.0, 1.0
        nparam[rows] = 1
    pt = kind == PT
    if pt.any():
        uv = face_params(p[pt], tri[pt])
        w[pt] = np.stack([1.0 - uv.sum(1), uv[:, 0], uv[:, 1]], axis=1)
        D[pt, 0] = (-1.0, 1.0, 0.0)
        D[pt, 1] = (-1.0, 0.0, 1.0)
        nparam[pt] = 2
    return w, D, nparam


def closest_point_weights(p, t0, t1, t2, kind=None) -> np.ndarray:
    """(P, 3) barycentric weights of the closest point on each triangle."""
    p, tri = _as_tri(p, t0, t1, t2)
    kind = point_triangle_distance_type(p, *tri.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    return _region_weights(p, tri, kind)[0]


def _residual(p, tri, w):
    return p - np.einsum("pj,pjd->pd", w, tri)


def point_triangle_distance(p, t0, t1, t2, kind=None) -> np.ndarray:
    """(P,) squared distances between points and triangles.

    ``kind`` (P,) fixes the region (as IPC's ``dtype``); default: the true one.
    """
    p, tri = _as_tri(p, t0, t1, t2)
    kind = point_triangle_distance_type(p, *tri.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    w = _region_weights(p, tri, kind)[0]
    return (_residual(p, tri, w) ** 2).sum(1)


def point_triangle_distance_gradient(p, t0, t1, t2, kind=None) -> np.ndarray:
    """(P, 12) gradient of the squared distance w.r.t. (p, t0, t1, t2)."""
    p, tri = _as_tri(p, t0, t1, t2)
    kind = point_triangle_distance_type(p, *tri.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    w = _region_weights(p, tri, kind)[0]
    r = _residual(p, tri, w)
    a = np.concatenate([np.ones((len(p), 1)), -w], axis=1)
    return (2.0 * a[:, :, None] * r[:, None, :]).reshape(len(p), 12)


def point_triangle_distance_hessian(p, t0, t1, t2, kind=None) -> np.ndarray:
    """(P, 12, 12) Hessian of the squared distance (exact, not PSD-projected)."""
    p, tri = _as_tri(p, t0, t1, t2)
    kind = point_triangle_distance_type(p, *tri.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    w, D, nparam = _region_weights(p, tri, kind)
    r = _residual(p, tri, w)
    n = len(p)
    a = np.concatenate([np.ones((n, 1)), -w], axis=1)                       # (P, 4)
    H = 2.0 * np.einsum("pi,pj,de->pidje", a, a, np.eye(3)).reshape(n, 12, 12)
    for k in (1, 2):                                                         # PE: 1 parameter, PT: 2
        sel = nparam == k
        if not sel.any():
            continue
        Dk = D[sel, :k]                                                      # (S, k, 3)
        E = np.einsum("skj,sjd->skd", Dk, tri[sel])                          # dc/dtheta
        b = np.concatenate([np.zeros(Dk.shape[:2] + (1,)), -Dk], axis=2)     # dA/dtheta rows
        G = 2.0 * (b[:, :, :, None] * r[sel, None, None, :]
                   - a[sel, None, :, None] * E[:, :, None, :]).reshape(-1, k, 12)
        M = 2.0 * np.einsum("skd,sld->skl", E, E)
        H[sel] -= np.einsum("ski,skl,slj->sij", G, np.linalg.inv(M), G)
    return H


def psd_projection(H) -> np.ndarray:
    """(P, d, d) nearest PSD matrices (negative eigenvalues clamped to 0)."""
    lam, V = np.linalg.eigh(0.5 * (H + np.swapaxes(H, 1, 2)))
    return np.einsum("pij,pj,pkj->pik", V, np.maximum(lam, 0.0), V)
