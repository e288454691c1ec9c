"""Additive continuous collision detection (Li et al. 2021) for point-triangle and edge-edge pairs."""
from __future__ import annotations

import numba
import numpy as np
from scipy.spatial import cKDTree

from fem.distance import PE0, PT, point_triangle_distance
from fem.edge_distance import (EA0_EB, EA0_EB0, EA0_EB1, EA1_EB, EA1_EB0, EA1_EB1, EA_EB, EA_EB0, EA_EB1,
                               PARALLEL, edge_edge_distance)

from .broadphase import edge_pairs

# the pair distance (numpy; the kernel uses scalar copies) and how many of its 4 nodes form the
# first primitive (l_p = max + max)
_DISTANCE = {"pt": (point_triangle_distance, 1), "ee": (edge_edge_distance, 2)}


def swept_pairs(F: np.ndarray, directed, x: np.ndarray, dx: np.ndarray, exclude=None, return_faces=False):
    """(P, 4) vertex-triangle pairs (of the ``directed`` (vertices, faces) groups of F) whose
    swept bounding spheres over x -> x + dx (n, 3) overlap; ``exclude``: vertices to skip;
    ``return_faces``: also the (P,) face ids."""
    p0, p1 = x, x + dx
    vs, fs = [], []
    for verts, faces in directed:
        if exclude is not None:
            verts = np.setdiff1d(verts, exclude)
        tri = np.concatenate([p0[F[faces]], p1[F[faces]]], axis=1)   # (k, 6, 3) swept corners
        centre = tri.mean(axis=1)
        reach = np.sqrt(((tri - centre[:, None]) ** 2).sum(2).max())
        mid = 0.5 * (p0[verts] + p1[verts])
        rad = 0.5 * np.linalg.norm(dx[verts], axis=1)
        hits = cKDTree(centre).query_ball_point(mid, rad + reach)
        lens = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
        if lens.sum():
            vs.append(np.repeat(verts, lens))
            fs.append(faces[np.concatenate([h for h in hits if h]).astype(np.int64)])
    if not vs:
        z = np.zeros((0, 4), dtype=np.int64)
        return (z, z[:, 0]) if return_faces else z
    v, f = np.concatenate(vs), np.concatenate(fs)
    keep = np.all(F[f] != v[:, None], axis=1)
    nodes = np.column_stack([v[keep], F[f[keep]]])
    return (nodes, f[keep]) if return_faces else nodes


def swept_edge_pairs(E: np.ndarray, groups, x: np.ndarray, dx: np.ndarray, exclude=None, return_edges=False):
    """(P, 4) node quadruples (ea0, ea1, eb0, eb1) of the edges E (m, 2) whose swept bounding
    spheres over x -> x + dx (n, 3) overlap and that share no vertex. ``groups``: (edge ids a,
    edge ids b) pairs to test across, None for every pair; ``exclude``: vertices to skip;
    ``return_edges``: also the (P, 2) edge-id pairs."""
    ab = edge_pairs(np.stack([x, x + dx], axis=1), E, groups, 0.0)
    nodes = np.concatenate([E[ab[:, 0]], E[ab[:, 1]]], axis=1).reshape(-1, 4)
    keep = ~share_vertex(nodes)
    if exclude is not None:
        keep &= ~np.isin(nodes, exclude).any(1)
    return (nodes[keep], ab[keep]) if return_edges else nodes[keep]


def share_vertex(nodes) -> np.ndarray:
    """(P,) True where edge (nodes[:, 0], nodes[:, 1]) and edge (nodes[:, 2], nodes[:, 3]) share a vertex."""
    return (nodes[:, :2, None] == nodes[:, None, 2:]).any(axis=(1, 2))


def additive_ccd(x: np.ndarray, dx: np.ndarray, eta: float = 0.9, max_iters: int = 200,
                 min_distance: float = 0.0, kind: str = "pt") -> float:
    """Conservative time of impact of point-triangle (``kind="pt"``) or edge-edge (``"ee"``) pairs
    moving linearly (the minimum of :func:`additive_ccd_times`)."""
    return float(additive_ccd_times(x, dx, eta, max_iters, min_distance, prune=True, kind=kind).min(initial=1.0))


def additive_ccd_times(x: np.ndarray, dx: np.ndarray, eta: float = 0.9, max_iters: int = 200,
                       min_distance: float = 0.0, prune: bool = False, kind: str = "pt") -> np.ndarray:
    """Per-pair conservative times of impact (additive CCD, Li et al. 2021).

    Each pair keeps a thickness ``xi = min(min_distance, d0 / 2)`` (d0: its start distance)
    and advances by ``eta (d - xi) / l_p`` (``l_p`` bounds its relative speed) until
    ``d - xi`` has shrunk to ``(1 - eta)`` of its start value.

    Parameters
    ----------
    x, dx : (P, 4, 3) float64 (point, t0, t1, t2) or (ea0, ea1, eb0, eb1) positions and
        displacements (x is not modified).
    prune : stop refining pairs that cannot beat the smallest time found (for the minimum only).
    kind : "pt" (point-triangle) or "ee" (edge-edge).

    Returns
    -------
    (P,) float64 in [0, 1]: pair p stays at distance >= xi + (1 - eta)(d0 - xi) up to its time
    (1 when it never comes that close within the step; 0 for a pair already touching).
    """
    if len(x) == 0:
        return np.ones(0)
    k = _DISTANCE[kind][1]
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 4, 3)
    dx = np.ascontiguousarray(dx, dtype=np.float64).reshape(-1, 4, 3)
    return _accd_times(x, dx, float(eta), int(max_iters), float(min_distance), bool(prune), k)


# ---------------------------------------------------------------- numba kernels
# Scalar versions of fem.distance.point_triangle_distance and fem.edge_distance.edge_edge_distance:
# the same region rules and the same floating-point operations in the same order.

@numba.njit(cache=True)
def _dot3(ax, ay, az, bx, by, bz):
    return ax * bx + ay * by + az * bz


@numba.njit(cache=True)
def _pt_sqdist(y):
    """Squared distance from point y[0] to triangle (y[1], y[2], y[3]), y (4, 3)."""
    px, py, pz = y[0, 0], y[0, 1], y[0, 2]
    ax, ay, az = y[1, 0], y[1, 1], y[1, 2]
    e1x, e1y, e1z = y[2, 0] - ax, y[2, 1] - ay, y[2, 2] - az
    e2x, e2y, e2z = y[3, 0] - ax, y[3, 1] - ay, y[3, 2] - az
    wx, wy, wz = px - ax, py - ay, pz - az
    a, b = _dot3(e1x, e1y, e1z, e1x, e1y, e1z), _dot3(e1x, e1y, e1z, e2x, e2y, e2z)
    c = _dot3(e2x, e2y, e2z, e2x, e2y, e2z)
    d, e = _dot3(e1x, e1y, e1z, wx, wy, wz), _dot3(e2x, e2y, e2z, wx, wy, wz)
    det = a * c - b * b
    flat = not det > 0                                # as fem.distance._face_solve
    if flat:
        det = np.inf
    u = (c * d - b * e) / det
    v = (a * e - b * d) / det
    inside = u >= 0 and v >= 0 and u + v <= 1 and not flat
    # closest edge or vertex, first strictly smaller wins (edges t0t1, t1t2, t2t0)
    best = np.inf
    kind = PT
    t_edge = 0.0                                      # the chosen edge's unclipped projection
    for m in range(3):
        i, j = m, (m + 1) % 3
        qx, qy, qz = y[1 + i, 0], y[1 + i, 1], y[1 + i, 2]
        ex, ey, ez = y[1 + j, 0] - qx, y[1 + j, 1] - qy, y[1 + j, 2] - qz
        t_raw = _dot3(px - qx, py - qy, pz - qz, ex, ey, ez) / max(_dot3(ex, ey, ez, ex, ey, ez), 1e-300)
        t = min(max(t_raw, 0.0), 1.0)
        rx, ry, rz = px - qx - t * ex, py - qy - t * ey, pz - qz - t * ez
        s = _dot3(rx, ry, rz, rx, ry, rz)
        if s < best:
            best, t_edge = s, t_raw
            kind = i if t <= 0.0 else (j if t >= 1.0 else PE0 + m)
    if inside:
        kind = PT
    w0 = w1 = w2 = 0.0
    if kind == 0:
        w0 = 1.0
    elif kind == 1:
        w1 = 1.0
    elif kind == 2:
        w2 = 1.0
    elif kind == PT:
        w0, w1, w2 = 1.0 - (u + v), u, v
    else:                                             # edge region: unclipped projection
        i, t = kind - PE0, t_edge
        if i == 0:
            w0, w1 = 1.0 - t, t
        elif i == 1:
            w1, w2 = 1.0 - t, t
        else:
            w2, w0 = 1.0 - t, t
    rx = px - (w0 * y[1, 0] + w1 * y[2, 0] + w2 * y[3, 0])
    ry = py - (w0 * y[1, 1] + w1 * y[2, 1] + w2 * y[3, 1])
    rz = pz - (w0 * y[1, 2] + w1 * y[2, 2] + w2 * y[3, 2])
    return rx * rx + ry * ry + rz * rz


@numba.njit(cache=True)
def _ee_sqdist(y):
    """Squared distance between segments (y[0], y[1]) and (y[2], y[3]), y (4, 3)."""
    ux, uy, uz = y[1, 0] - y[0, 0], y[1, 1] - y[0, 1], y[1, 2] - y[0, 2]
    vx, vy, vz = y[3, 0] - y[2, 0], y[3, 1] - y[2, 1], y[3, 2] - y[2, 2]
    wx, wy, wz = y[0, 0] - y[2, 0], y[0, 1] - y[2, 1], y[0, 2] - y[2, 2]
    a, b, c = _dot3(ux, uy, uz, ux, uy, uz), _dot3(ux, uy, uz, vx, vy, vz), _dot3(vx, vy, vz, vx, vy, vz)
    d, e = _dot3(ux, uy, uz, wx, wy, wz), _dot3(vx, vy, vz, wx, wy, wz)
    det = a * c - b * b
    ok = det > PARALLEL * a * c
    den = det if ok else 1.0
    sa = (b * e - c * d) / den
    sb = (a * e - b * d) / den
    interior = ok and 0 < sa < 1 and 0 < sb < 1
    # the four end-point-to-segment projections: (point, segment start, codes lo, hi, mid)
    best = np.inf
    kind = EA_EB
    for m in range(4):
        if m == 0:
            ip, iq, lo, hi, mid = 0, 2, EA0_EB0, EA0_EB1, EA0_EB
        elif m == 1:
            ip, iq, lo, hi, mid = 1, 2, EA1_EB0, EA1_EB1, EA1_EB
        elif m == 2:
            ip, iq, lo, hi, mid = 2, 0, EA0_EB0, EA1_EB0, EA_EB0
        else:
            ip, iq, lo, hi, mid = 3, 0, EA0_EB1, EA1_EB1, EA_EB1
        if m < 2:
            gx, gy, gz = vx, vy, vz
        else:
            gx, gy, gz = ux, uy, uz
        qx, qy, qz = y[ip, 0] - y[iq, 0], y[ip, 1] - y[iq, 1], y[ip, 2] - y[iq, 2]
        t = min(max(_dot3(qx, qy, qz, gx, gy, gz) / max(_dot3(gx, gy, gz, gx, gy, gz), 1e-300), 0.0), 1.0)
        rx, ry, rz = qx - t * gx, qy - t * gy, qz - t * gz
        s = _dot3(rx, ry, rz, rx, ry, rz)
        if s < best:
            best = s
            kind = lo if t <= 0.0 else (hi if t >= 1.0 else mid)
    if interior:
        kind = EA_EB
    # a corner's fixed parameter, else the projection (one free) or the 2x2 solve (both free)
    sa = 1.0 if kind == EA1_EB0 or kind == EA1_EB1 or kind == EA1_EB else 0.0
    sb = 1.0 if kind == EA0_EB1 or kind == EA1_EB1 or kind == EA_EB1 else 0.0
    if kind == EA_EB:
        if det == 0:
            det = 1e-300
        sa = (b * e - c * d) / det
        sb = (a * e - b * d) / det
    elif kind == EA_EB0 or kind == EA_EB1:
        sa = (((y[2, 0] + sb * vx) - y[0, 0]) * ux + ((y[2, 1] + sb * vy) - y[0, 1]) * uy
              + ((y[2, 2] + sb * vz) - y[0, 2]) * uz) / max(a, 1e-300)
    elif kind == EA0_EB or kind == EA1_EB:
        sb = (((y[0, 0] + sa * ux) - y[2, 0]) * vx + ((y[0, 1] + sa * uy) - y[2, 1]) * vy
              + ((y[0, 2] + sa * uz) - y[2, 2]) * vz) / max(c, 1e-300)
    w0, w1, w2, w3 = 1.0 - sa, sa, sb - 1.0, -sb
    rx = w0 * y[0, 0] + w1 * y[1, 0] + w2 * y[2, 0] + w3 * y[3, 0]
    ry = w0 * y[0, 1] + w1 * y[1, 1] + w2 * y[2, 1] + w3 * y[3, 1]
    rz = w0 * y[0, 2] + w1 * y[1, 2] + w2 * y[2, 2] + w3 * y[3, 2]
    return rx * rx + ry * ry + rz * rz


@numba.njit(cache=True)
def _sqdist(y, ee):
    return _ee_sqdist(y) if ee else _pt_sqdist(y)


@numba.njit(cache=True)
def _accd_times(x, dx, eta, max_iters, min_distance, prune, k):
    """additive_ccd_times on C-contiguous (P, 4, 3) float64 x, dx; k nodes in the first primitive."""
    n = x.shape[0]
    ee = k == 2
    out = np.ones(n)
    rel = np.empty((n, 4, 3))
    lp = np.zeros(n)
    d0 = np.zeros(n)
    y = np.empty((4, 3))
    touching = False
    for p in range(n):
        for c in range(3):                            # relative motion only
            mean = (((dx[p, 0, c] + dx[p, 1, c]) + dx[p, 2, c]) + dx[p, 3, c]) / 4
            for j in range(4):
                rel[p, j, c] = dx[p, j, c] - mean
        sa = sb = 0.0
        for j in range(4):
            s = np.sqrt(rel[p, j, 0] * rel[p, j, 0] + rel[p, j, 1] * rel[p, j, 1] + rel[p, j, 2] * rel[p, j, 2])
            if j < k:
                sa = s if j == 0 else max(sa, s)
            else:
                sb = s if j == k else max(sb, s)
        lp[p] = sa + sb
        if lp[p] > 0:
            d0[p] = np.sqrt(_sqdist(x[p], ee))
            if d0[p] <= 0:
                out[p] = 0.0
                touching = True
    if touching and prune:
        return out
    result = 1.0                                      # smallest hit time so far (prune only)
    for p in range(n):
        d = d0[p]
        if not (lp[p] > 0 and d > 0):
            continue
        for j in range(4):
            for c in range(3):
                y[j, c] = x[p, j, c]
        xi = min(min_distance, 0.5 * d)
        gap = (1 - eta) * (d - xi)
        dfun = d - xi
        toi = 0.0
        for _ in range(max_iters):
            # never advance past the end of the step: a pair that only gets close after it must
            # not limit the step (IPC's ACCD overshoots here and returns a needlessly small step)
            tl = min(eta * dfun / lp[p], 1.0 - toi)
            for j in range(4):
                for c in range(3):
                    y[j, c] += tl * rel[p, j, c]
            dfun = np.sqrt(_sqdist(y, ee)) - xi
            hit = toi > 0 and dfun < gap
            if not hit:
                toi += tl
            elif prune:
                result = min(result, toi)
            if hit or toi >= min(result, 1.0 - 1e-12):
                break
        out[p] = min(toi, 1.0)
    return out
