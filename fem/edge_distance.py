"""Edge-edge squared distance and IPC's edge-edge mollifier, with exact derivatives, vectorised.

The squared distance ``s = |c_a - c_b|^2`` between the closest points of two segments
``c_a = ea0 + a (ea1 - ea0)``, ``c_b = eb0 + b (eb1 - eb0)`` is smooth inside each region of
the (a, b) square: interior (EE), one parameter on a side (PE) or a corner (PP). In every
region ``r = c_a - c_b = sum_j w_j x_j`` with weights affine in the free parameters theta
that minimise ``s``, so the envelope theorem gives one formula for all regions (as in
:mod:`fem.distance`)::

    grad s = 2 w (x) r,    hess s = 2 w w^T (x) I - G (2 E^T E)^-1 G^T

with ``E_k = dr/dtheta_k = sum_j D_kj x_j`` and ``G_k = 2 (D_k (x) r + w (x) E_k)``.
Region codes follow IPC Toolkit's ``EdgeEdgeDistanceType``: 0-3 corners EA0_EB0, EA0_EB1,
EA1_EB0, EA1_EB1; 4-5 EA_EB0, EA_EB1 (a point of edge b against edge a); 6-7 EA0_EB,
EA1_EB; 8 EA_EB. DOF order per pair is ``(ea0, ea1, eb0, eb1)``, 12 values.

The mollifier (Li et al. 2020) ``m(c) = (2 - c/eps_x) c/eps_x`` for ``c < eps_x``
(else 1), ``c = |e_a x e_b|^2``, ``eps_x = 1e-3 |e_a|^2 |e_b|^2`` at rest, multiplies the
edge-edge barrier so that it fades to zero as the edges turn parallel (where the EE region
and its derivatives degenerate).
"""
from __future__ import annotations

import numpy as np

EA0_EB0, EA0_EB1, EA1_EB0, EA1_EB1, EA_EB0, EA_EB1, EA0_EB, EA1_EB, EA_EB = range(9)
PARALLEL = 1e-20              # |e_a x e_b|^2 below this times |e_a|^2 |e_b|^2: parallel (as IPC)
MOLLIFIER_SCALE = 1e-3        # eps_x = MOLLIFIER_SCALE |e_a|^2 |e_b|^2 at rest (Li et al. 2020)

# (weights at theta = 0, direction of a, direction of b) per region; r = sum_j w_j x_j
_W0 = np.array([[1, 0, -1, 0], [1, 0, 0, -1], [0, 1, -1, 0], [0, 1, 0, -1],
                [1, 0, -1, 0], [1, 0, 0, -1], [1, 0, -1, 0], [0, 1, -1, 0], [1, 0, -1, 0]], float)
_DA = np.array([-1.0, 1.0, 0.0, 0.0])
_DB = np.array([0.0, 0.0, 1.0, -1.0])
_FREE = np.array([[0, 0]] * 4 + [[1, 0]] * 2 + [[0, 1]] * 2 + [[1, 1]], bool)   # (a free, b free)
_LEVI = np.zeros((3, 3, 3))
_LEVI[0, 1, 2] = _LEVI[1, 2, 0] = _LEVI[2, 0, 1] = 1.0
_LEVI[0, 2, 1] = _LEVI[2, 1, 0] = _LEVI[1, 0, 2] = -1.0


def _as_edges(ea0, ea1, eb0, eb1):
    E = np.stack([np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (ea0, ea1, eb0, eb1)], axis=1)
    if E.ndim != 3 or E.shape[2] != 3:
        raise ValueError(f"ea0, ea1, eb0, eb1 must all be (P, 3); got a stack of shape {E.shape}")
    return E


def _dot(a, b):
    return (a * b).sum(-1)


def edge_edge_distance_type(ea0, ea1, eb0, eb1) -> np.ndarray:
    """Region of the closest pair of points.

    Parameters
    ----------
    ea0, ea1, eb0, eb1 : (P, 3) float64 edge end points.

    Returns
    -------
    (P,) int64 region codes 0..8 (see module docstring).
    """
    E = _as_edges(ea0, ea1, eb0, eb1)
    u, v, w = E[:, 1] - E[:, 0], E[:, 3] - E[:, 2], E[:, 0] - E[:, 2]
    a, b, c, d, e = _dot(u, u), _dot(u, v), _dot(v, v), _dot(u, w), _dot(v, w)
    det = a * c - b * b
    ok = det > PARALLEL * a * c
    den = np.where(ok, det, 1.0)
    sa, sb = (b * e - c * d) / den, (a * e - b * d) / den
    interior = ok & (sa > 0) & (sa < 1) & (sb > 0) & (sb < 1)
    best = np.full(len(E), np.inf)
    kind = np.full(len(E), EA_EB, dtype=np.int64)
    # the four point-segment projections (end point, other edge's start, direction, codes lo/hi/mid)
    for p, q, dirn, lo, hi, mid in ((E[:, 0], E[:, 2], v, EA0_EB0, EA0_EB1, EA0_EB),
                                    (E[:, 1], E[:, 2], v, EA1_EB0, EA1_EB1, EA1_EB),
                                    (E[:, 2], E[:, 0], u, EA0_EB0, EA1_EB0, EA_EB0),
                                    (E[:, 3], E[:, 0], u, EA0_EB1, EA1_EB1, EA_EB1)):
        t = np.clip(_dot(p - q, dirn) / np.maximum(_dot(dirn, dirn), 1e-300), 0.0, 1.0)
        s = _dot(p - q - t[:, None] * dirn, p - q - t[:, None] * dirn)
        code = np.where(t <= 0.0, lo, np.where(t >= 1.0, hi, mid))
        better = s < best
        best, kind = np.where(better, s, best), np.where(better, code, kind)
    return np.where(interior, EA_EB, kind)


def _region_weights(E, kind):
    """Weights w (P, 4) of r = c_a - c_b, directions D (P, 2, 4) and free-parameter mask (P, 2)."""
    u, v, w = E[:, 1] - E[:, 0], E[:, 3] - E[:, 2], E[:, 0] - E[:, 2]
    free = _FREE[kind]
    a, b, c, d, e = _dot(u, u), _dot(u, v), _dot(v, v), _dot(u, w), _dot(v, w)
    # a corner's fixed parameter, else the projection (one free) or the 2x2 solve (both free)
    sa = np.where(np.isin(kind, (EA1_EB0, EA1_EB1, EA1_EB)), 1.0, 0.0)
    sb = np.where(np.isin(kind, (EA0_EB1, EA1_EB1, EA_EB1)), 1.0, 0.0)
    both = free[:, 0] & free[:, 1]
    det = np.where(both, a * c - b * b, 1.0)
    det = np.where(det != 0, det, 1e-300)
    only_a, only_b = free[:, 0] & ~free[:, 1], free[:, 1] & ~free[:, 0]
    sa = np.where(both, (b * e - c * d) / det, sa)
    sb = np.where(both, (a * e - b * d) / det, sb)
    sa = np.where(only_a, _dot(E[:, 2] + sb[:, None] * v - E[:, 0], u) / np.maximum(a, 1e-300), sa)
    sb = np.where(only_b, _dot(E[:, 0] + sa[:, None] * u - E[:, 2], v) / np.maximum(c, 1e-300), sb)
    wts = np.column_stack([1.0 - sa, sa, sb - 1.0, -sb])
    D = np.stack([free[:, :1] * _DA, free[:, 1:] * _DB], axis=1)
    return wts, D, free


def edge_edge_closest_parameters(ea0, ea1, eb0, eb1, kind=None) -> np.ndarray:
    """(P, 2) parameters (a, b) of the closest points ``ea0 + a e_a`` and ``eb0 + b e_b``."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    kind = edge_edge_distance_type(*E.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    w = _region_weights(E, kind)[0]
    return np.column_stack([w[:, 1], -w[:, 3]])


def edge_edge_distance(ea0, ea1, eb0, eb1, kind=None) -> np.ndarray:
    """(P,) squared distances between segments; ``kind`` (P,) fixes the region (IPC's dtype)."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    kind = edge_edge_distance_type(*E.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    r = np.einsum("pj,pjd->pd", _region_weights(E, kind)[0], E)
    return _dot(r, r)


def edge_edge_distance_gradient(ea0, ea1, eb0, eb1, kind=None) -> np.ndarray:
    """(P, 12) gradient of the squared distance w.r.t. (ea0, ea1, eb0, eb1)."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    kind = edge_edge_distance_type(*E.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    w = _region_weights(E, kind)[0]
    r = np.einsum("pj,pjd->pd", w, E)
    return (2.0 * w[:, :, None] * r[:, None, :]).reshape(len(E), 12)


def edge_edge_distance_hessian(ea0, ea1, eb0, eb1, kind=None) -> np.ndarray:
    """(P, 12, 12) Hessian of the squared distance (exact, not PSD-projected)."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    kind = edge_edge_distance_type(*E.transpose(1, 0, 2)) if kind is None else np.asarray(kind)
    w, D, free = _region_weights(E, kind)
    r = np.einsum("pj,pjd->pd", w, E)
    n = len(E)
    H = 2.0 * np.einsum("pi,pj,de->pidje", w, w, np.eye(3)).reshape(n, 12, 12)
    for cols in ([0], [1], [0, 1]):                                  # PE with a, PE with b, EE
        sel = np.all(free == np.isin([0, 1], cols), axis=1)
        if not sel.any():
            continue
        Dk = D[sel][:, cols]                                         # (S, k, 4)
        Ek = np.einsum("skj,sjd->skd", Dk, E[sel])                   # dr/dtheta
        G = 2.0 * (Dk[:, :, :, None] * r[sel, None, None, :]
                   + w[sel, None, :, None] * Ek[:, :, None, :]).reshape(-1, len(cols), 12)
        M = 2.0 * np.einsum("skd,sld->skl", Ek, Ek)
        H[sel] -= np.einsum("ski,skl,slj->sij", G, np.linalg.inv(M), G)
    return H


# ------------------------------------------------------------------ mollifier
_P = np.zeros((6, 12))                       # (e_a, e_b) = _P (ea0, ea1, eb0, eb1)
_P[0:3, 0:3], _P[0:3, 3:6], _P[3:6, 6:9], _P[3:6, 9:12] = -np.eye(3), np.eye(3), -np.eye(3), np.eye(3)


def edge_edge_cross_squarednorm(ea0, ea1, eb0, eb1) -> np.ndarray:
    """(P,) ``|e_a x e_b|^2``: zero for parallel edges."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    c = np.cross(E[:, 1] - E[:, 0], E[:, 3] - E[:, 2])
    return _dot(c, c)


def edge_edge_cross_squarednorm_gradient(ea0, ea1, eb0, eb1) -> np.ndarray:
    """(P, 12) gradient of ``|e_a x e_b|^2``."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    u, v = E[:, 1] - E[:, 0], E[:, 3] - E[:, 2]
    c = np.cross(u, v)
    return np.concatenate([2 * np.cross(v, c), 2 * np.cross(c, u)], axis=1) @ _P


def edge_edge_cross_squarednorm_hessian(ea0, ea1, eb0, eb1) -> np.ndarray:
    """(P, 12, 12) Hessian of ``|e_a x e_b|^2``: 2 J^T J + 2 sum_i c_i hess(c_i), c bilinear."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    u, v = E[:, 1] - E[:, 0], E[:, 3] - E[:, 2]
    c = np.cross(u, v)
    J = np.concatenate([np.einsum("ijk,pk->pij", _LEVI, v),          # dc_i/du_j = eps_ijk v_k
                        np.einsum("ijk,pj->pik", _LEVI, u)], axis=2)     # dc_i/dv_k = eps_ijk u_j
    K = np.einsum("pi,ijk->pjk", c, _LEVI)                            # sum_i c_i d2c_i/du dv
    H6 = 2 * np.einsum("pia,pib->pab", J, J)
    H6[:, :3, 3:] += 2 * K
    H6[:, 3:, :3] += 2 * K.transpose(0, 2, 1)
    return np.einsum("ai,pab,bj->pij", _P, H6, _P)


def edge_edge_mollifier_threshold(ea0, ea1, eb0, eb1) -> np.ndarray:
    """(P,) eps_x = 1e-3 |e_a|^2 |e_b|^2 of rest edges."""
    E = _as_edges(ea0, ea1, eb0, eb1)
    return MOLLIFIER_SCALE * _dot(E[:, 1] - E[:, 0], E[:, 1] - E[:, 0]) * _dot(E[:, 3] - E[:, 2], E[:, 3] - E[:, 2])


def mollifier(c, eps_x) -> np.ndarray:
    """(P,) ``m(c)``; also :func:`mollifier_derivative` and :func:`mollifier_second_derivative`."""
    q = np.asarray(c) / eps_x
    return np.where(q < 1, (2 - q) * q, 1.0)


def mollifier_derivative(c, eps_x) -> np.ndarray:
    q = np.asarray(c) / eps_x
    return np.where(q < 1, 2 * (1 - q) / eps_x, 0.0)


def mollifier_second_derivative(c, eps_x) -> np.ndarray:
    q = np.asarray(c) / eps_x
    return np.where(q < 1, -2 / eps_x ** 2, 0.0)
