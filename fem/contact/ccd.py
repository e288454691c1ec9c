"""Additive continuous collision detection (Li et al. 2021) for point-triangle and edge-edge pairs."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from fem.distance import point_triangle_distance
from fem.edge_distance import edge_edge_distance

from .broadphase import edge_pairs

# the pair distance and how many of its 4 nodes form the first primitive (l_p = max + max)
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
    out = np.ones(len(x))
    if len(x) == 0:
        return out
    dx = dx - dx.mean(axis=1, keepdims=True)                 # relative motion only
    distance, k = _DISTANCE[kind]
    speed = np.linalg.norm(dx, axis=2)
    lp = speed[:, :k].max(1) + speed[:, k:].max(1)
    idx = np.flatnonzero(lp > 0)
    x, dx, lp = x[idx].copy(), dx[idx], lp[idx]
    d = np.sqrt(distance(x[:, 0], x[:, 1], x[:, 2], x[:, 3]))
    if np.any(d <= 0):
        out[idx[d <= 0]] = 0.0
        if prune:
            return out
    xi = np.minimum(min_distance, 0.5 * d)
    gap = (1 - eta) * (d - xi)
    dfun = d - xi
    toi = np.zeros(len(x))
    result = 1.0
    active = np.flatnonzero(d > 0)
    for _ in range(max_iters):
        if active.size == 0:
            break
        # never advance past the end of the step: a pair that only gets close after it must
        # not limit the step (IPC's ACCD overshoots here and returns a needlessly small step)
        tl = np.minimum(eta * dfun[active] / lp[active], 1.0 - toi[active])
        x[active] += tl[:, None, None] * dx[active]
        xa = x[active]
        dfun[active] = np.sqrt(distance(xa[:, 0], xa[:, 1], xa[:, 2], xa[:, 3])) - xi[active]
        hit = (toi[active] > 0) & (dfun[active] < gap[active])
        toi[active] += np.where(hit, 0.0, tl)
        if prune:
            result = min(result, toi[active][hit].min(initial=1.0))
        done = hit | (toi[active] >= min(result, 1.0 - 1e-12))
        active = active[~done]
    out[idx[d > 0]] = np.minimum(toi[d > 0], 1.0)
    return out
