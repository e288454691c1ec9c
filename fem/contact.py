"""Surface self-contact between named face groups.

Two potentials share one :class:`ContactSurface` (a closed surface ``F`` plus
the pairs of face groups that may touch, e.g. arm skin against torso skin):

- :class:`BarrierContact` — IPC's log barrier (Li et al. 2020)
  ``b(s) = -kappa (s - s_hat)^2 ln(s / s_hat)``, ``s`` the squared unsigned
  point-triangle distance, ``s_hat = d_hat^2``, summed over every vertex of one
  group against every triangle of the other (both ways) with ``s < s_hat``.
  Exact gradient and PSD-projected Hessian; ``max_step`` is a conservative
  additive CCD (Li et al. 2021) so a line search never crosses a surface. It
  needs an intersection-free start.
- :class:`PenetrationPenalty` — resolves a start that interpenetrates (a
  skinned extreme pose does): a vertex of one group is *inside* the other part
  when its closest point on the other group lies within ``depth``, the vertex
  is behind it (angle-weighted pseudo-normal, Baerentzen & Aanaes 2005), the
  two surfaces face each other and that closest feature is not on the group's
  rim (passing round a rim flips the sign without crossing anything). Each such vertex keeps that triangle for the
  whole solve (pairs frozen at the solve's start) and gets
  ``k/2 (offset - phi)^2`` in its signed distance ``phi`` to the triangle's
  plane while ``phi < offset``: smooth, finite everywhere, exact gradient,
  Gauss-Newton Hessian (PSD).
- :class:`SelfContact` / :func:`solve_with_contact` — the policy: penalty
  rounds (stiffened x4) while anything interpenetrates, then the barrier from
  the separated state. The same function serves a quasistatic solve and one
  backward-Euler step (``fem.dynamics``).

Why own code and not python-fcl or ipctk (``bench/contact_compare.py``, arm
scene, 1315 group vertices, 2455 triangles): all three find the same 140 near
vertex-triangle pairs; the k-d tree takes ~7 ms, python-fcl BVHs (octahedra
around vertices vs the other group's triangles, rebuilt per call) ~110 ms,
ipctk 17-210 ms just to build, over *all* pairs of the surface (59k
face-vertex + 145k edge-edge candidates) that then need filtering to the named
groups. The barrier matches ipctk per primitive pair to 1e-10 (tests);
energy+gradient+Hessian cost about the same (15-20 vs 12-16 ms cross-group).
ipctk's CCD is faster (27 vs 66 ms) and less conservative (0.76 vs 0.57 of
the step into the armpit pose). ipctk needs an intersection-free start and
cannot resolve a skinned interpenetration; fcl reports intersecting triangles
but no depths. Point-triangle pairs only: edge-edge crossings are not
seen, the stated limitation against full IPC.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from fem.distance import (PT, PE0, PP2, _EDGES, _face_params, closest_point_weights, point_triangle_distance,
                          point_triangle_distance_gradient, point_triangle_distance_hessian,
                          point_triangle_distance_type, psd_projection)


class ContactRegionError(ValueError):
    """A contact region that cannot be used (empty, out of range)."""


@dataclass(frozen=True)
class ContactStats:
    """Contact state of one configuration.

    pairs : active barrier pairs (s < d_hat^2) or penalised vertices.
    min_distance : smallest unsigned vertex-triangle distance between groups (inf if none near).
    max_penetration : deepest vertex inside the other part (0 if none), metres.
    penetrating : number of vertices inside the other part.
    """
    pairs: int
    min_distance: float
    max_penetration: float
    penetrating: int


@dataclass(frozen=True, eq=False)
class Pairs:
    """Vertex-triangle candidate pairs with their geometry at one configuration.

    v : (P,) int vertex ids; f : (P,) int face ids into ``F``;
    nodes : (P, 4) int (vertex, t0, t1, t2); kind : (P,) int region code;
    s : (P,) float64 squared distances.
    """
    v: np.ndarray
    f: np.ndarray
    nodes: np.ndarray
    kind: np.ndarray
    s: np.ndarray


def _face_normals(x, F):
    n = np.cross(x[F[:, 1]] - x[F[:, 0]], x[F[:, 2]] - x[F[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


class ContactSurface:
    """A closed triangle surface and the face groups that may touch.

    Parameters
    ----------
    F : (k, 3) int
        Outward-oriented closed surface triangles indexing mesh nodes.
    pairs : sequence of (faces_a, faces_b)
        Each an array of face indices into ``F``; vertices of ``faces_a`` are
        tested against triangles of ``faces_b`` and the other way round.

    Raises
    ------
    ContactRegionError
        no pairs, a group with no faces, or face indices outside ``[0, k)``.
    """

    def __init__(self, F: np.ndarray, pairs: Sequence[tuple[np.ndarray, np.ndarray]]):
        F = np.ascontiguousarray(F, dtype=np.int64)
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
            raise ContactRegionError(f"F must be a non-empty (k, 3) int array of surface triangles, got {F.shape}")
        if len(pairs) == 0:
            raise ContactRegionError("no contact pairs given: pass at least one (faces_a, faces_b) pair of face-index arrays")
        directed = []
        for i, (fa, fb) in enumerate(pairs):
            groups = []
            for name, g in (("first", fa), ("second", fb)):
                g = np.unique(np.asarray(g, dtype=np.int64).ravel())
                if g.size == 0:
                    raise ContactRegionError(f"contact pair {i}: the {name} region names no surface faces; "
                                             "check the bones/threshold that select it or drop the pair")
                if g.min() < 0 or g.max() >= len(F):
                    raise ContactRegionError(f"contact pair {i}: {name} region has face ids outside [0, {len(F)})")
                groups.append(g)
            fa, fb = groups
            directed.append((np.unique(F[fa]), fb))
            directed.append((np.unique(F[fb]), fa))
        self.F = F
        self.directed = tuple(directed)           # (vertex ids, face ids) tested one way
        self.vertices = np.unique(np.concatenate([v for v, _ in directed]))
        e = np.sort(F[:, _EDGES].reshape(-1, 2), axis=1)
        _, self._edge_of, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        self._edge_of = self._edge_of.reshape(-1, 3)   # (k, 3) edge id of face edge (t0t1, t1t2, t2t0)
        self.closed = bool(np.all(counts == 2))
        # features on the rim of a group: a vertex near the rim can pass round it (onto faces of
        # no group) and flip the pseudo-normal sign without crossing anything, so the "inside"
        # test only trusts closest features interior to their group
        n_edges = self._edge_of.max() + 1
        self._rim_face = np.zeros((len(F), 3), bool)       # per face corner-edge: rim edge?
        self._rim_vertex = np.zeros((len(F), 3), bool)     # per face corner: rim vertex?
        for _, faces in directed:
            in_group = np.zeros(len(F), bool)
            in_group[faces] = True
            per_edge = np.bincount(self._edge_of[faces].ravel(), minlength=n_edges)
            self._rim_face[faces] |= per_edge[self._edge_of[faces]] < 2
            nv = F.max() + 1
            all_faces = np.bincount(F.ravel(), minlength=nv)
            group_faces = np.bincount(F[faces].ravel(), minlength=nv)
            self._rim_vertex[faces] |= (group_faces < all_faces)[F[faces]]

    # ---------------------------------------------------------------- queries
    def candidates(self, x: np.ndarray, radius: float, distinct: bool = True) -> Pairs:
        """Vertex-triangle pairs closer than ``radius`` (unsigned distance).

        Parameters
        ----------
        x : (n, 3) float64 current node positions.
        radius : float, metres.
        distinct : keep one pair per (vertex, closest feature) — a vertex nearest to an edge
            shared by two triangles counts once (as in IPC's collision set); False: every pair.
        """
        vs, fs = [], []
        for verts, faces in self.directed:
            tri = x[self.F[faces]]
            centre = tri.mean(axis=1)
            reach = np.sqrt(((tri - centre[:, None]) ** 2).sum(2).max())
            hits = cKDTree(centre).query_ball_point(x[verts], radius + reach)
            lens = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
            if lens.sum() == 0:
                continue
            vs.append(np.repeat(verts, lens))
            fs.append(faces[np.concatenate([h for h in hits if h]).astype(np.int64)])
        return self._pairs(x, vs, fs, radius, distinct)

    def _pairs(self, x, vs, fs, radius, distinct=True):
        if not vs:
            z = np.zeros(0, dtype=np.int64)
            return Pairs(z, z, np.zeros((0, 4), dtype=np.int64), z, np.zeros(0))
        v, f = np.concatenate(vs), np.concatenate(fs)
        keep = np.all(self.F[f] != v[:, None], axis=1)          # a vertex never contacts its own triangle
        if len(self.directed) > 2:                              # groups of several pairs may overlap
            vf = np.unique(np.stack([v[keep], f[keep]], 1), axis=0)
            v, f = vf[:, 0], vf[:, 1]
        else:
            v, f = v[keep], f[keep]
        p, t = x[v], x[self.F[f]]
        kind = point_triangle_distance_type(p, t[:, 0], t[:, 1], t[:, 2])
        s = point_triangle_distance(p, t[:, 0], t[:, 1], t[:, 2], kind)
        near = np.nonzero(s < radius * radius)[0]
        if distinct:
            near = near[self._distinct_features(v[near], f[near], kind[near])]
        v, f = v[near], f[near]
        return Pairs(v, f, np.column_stack([v, self.F[f]]), kind[near], s[near])

    def _distinct_features(self, v, f, kind):
        """Indices keeping one pair per (vertex, closest feature): a vertex nearest
        to a shared edge or corner is counted once, as IPC's collision set does."""
        nv = self.F.max() + 1
        feature = np.where(kind == PT, f,                                        # face id
                  np.where(kind >= PE0, len(self.F) + self._edge_of[f, np.clip(kind - PE0, 0, 2)],
                           len(self.F) + self._edge_of.max() + 1 + self.F[f, np.clip(kind, 0, 2)]))
        _, first = np.unique(v * (len(self.F) + self._edge_of.max() + 1 + nv) + feature, return_index=True)
        return np.sort(first)

    def signed_distances(self, x: np.ndarray, depth: float):
        """Per-vertex closest point on the other group and its signed distance.

        Parameters
        ----------
        x : (n, 3) float64.
        depth : float
            Search radius: vertices farther than this from the other group are
            ignored (a back side farther than ``depth`` is not "inside").

        Returns
        -------
        pairs : Pairs, one per vertex (its closest triangle of the other group).
        phi : (P,) float64 signed distance (< 0 inside), metres.
        normal : (P, 3) float64 unit outward direction of the other part at the closest point.
        """
        c = self._nearest(x, depth)
        if len(c.v) == 0:
            return c, np.zeros(0), np.zeros((0, 3))
        order = np.lexsort((c.s, c.v))
        first = np.ones(len(order), dtype=bool)
        first[1:] = c.v[order][1:] != c.v[order][:-1]
        i = order[first]
        c = Pairs(c.v[i], c.f[i], c.nodes[i], c.kind[i], c.s[i])
        p, t = x[c.v], x[self.F[c.f]]
        w = closest_point_weights(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        r = p - np.einsum("pj,pjd->pd", w, t)
        pseudo = self._pseudo_normal(x, c)
        sign = np.where((r * pseudo).sum(1) < 0, -1.0, 1.0)
        # surfaces that do not face each other (the same sheet continuing across
        # the group border) are never "inside" each other.
        facing = (self._vertex_normals(x)[c.v] * _face_normals(x, self.F[c.f])).sum(1) < 0
        pe, pp = (c.kind >= PE0) & (c.kind < PT), c.kind <= PP2
        rim = np.zeros(len(c.v), bool)
        rim[pe] = self._rim_face[c.f[pe], c.kind[pe] - PE0]
        rim[pp] = self._rim_vertex[c.f[pp], c.kind[pp]]
        sign = np.where(facing & ~rim, sign, 1.0)
        dist = np.sqrt(c.s)
        unit = np.where(dist[:, None] > 1e-12 * (1 + np.abs(p).max()), r / np.maximum(dist, 1e-300)[:, None], pseudo)
        return c, sign * dist, sign[:, None] * unit

    def _nearest(self, x, depth, k=4):
        """Pairs of each vertex with every triangle of the other group that can be its closest
        one: the k nearest triangle centres bound the distance d_v, then a ball of radius
        d_v + (largest centre-to-corner distance) around the vertex holds the closest triangle."""
        vs, fs = [], []
        for verts, faces in self.directed:
            tri = x[self.F[faces]]
            centre = tri.mean(axis=1)
            reach = np.sqrt(((tri - centre[:, None]) ** 2).sum(2).max())
            tree = cKDTree(centre)
            kk = min(k, len(faces))
            _, j = tree.query(x[verts], kk)
            j = j.reshape(len(verts), kk)
            t = x[self.F[faces[j.ravel()]]]
            s = point_triangle_distance(np.repeat(x[verts], kk, axis=0), t[:, 0], t[:, 1], t[:, 2])
            bound = np.minimum(np.sqrt(s.reshape(len(verts), kk).min(1)), depth)
            hits = tree.query_ball_point(x[verts], bound + reach)
            lens = np.fromiter((len(hh) for hh in hits), dtype=np.int64, count=len(hits))
            if lens.sum():
                vs.append(np.repeat(verts, lens))
                fs.append(faces[np.concatenate([hh for hh in hits if hh]).astype(np.int64)])
        return self._pairs(x, vs, fs, depth, distinct=False)

    def _vertex_normals(self, x):
        n = np.cross(x[self.F[:, 1]] - x[self.F[:, 0]], x[self.F[:, 2]] - x[self.F[:, 0]])
        vn = np.zeros_like(x)
        for j in range(3):
            np.add.at(vn, self.F[:, j], n)
        return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)

    def _pseudo_normal(self, x, c: Pairs):
        """Angle-weighted pseudo-normal of the closest feature (face, edge or vertex)."""
        fn = _face_normals(x, self.F)
        out = fn[c.f].copy()
        pe = (c.kind >= PE0) & (c.kind < PT)
        if pe.any():
            eid = self._edge_of[c.f[pe], c.kind[pe] - PE0]
            en = np.zeros((self._edge_of.max() + 1, 3))
            np.add.at(en, self._edge_of.ravel(), np.repeat(fn, 3, axis=0))
            out[pe] = en[eid]
        pp = c.kind <= PP2
        if pp.any():
            t = x[self.F]
            ang = np.empty((len(self.F), 3))
            for j in range(3):
                a, b = t[:, (j + 1) % 3] - t[:, j], t[:, (j + 2) % 3] - t[:, j]
                cosang = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
                ang[:, j] = np.arccos(np.clip(cosang, -1, 1))
            vn = np.zeros_like(x)
            for j in range(3):
                np.add.at(vn, self.F[:, j], ang[:, j, None] * fn)
            out[pp] = vn[self.F[c.f[pp], c.kind[pp]]]
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)

    def penetration(self, x: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
        """Vertices inside the other part: ids (q,) and depths (q,) > 0, metres."""
        c, phi, _ = self.signed_distances(x, depth)
        inside = phi < 0
        return c.v[inside], -phi[inside]

    def max_step(self, x: np.ndarray, dx: np.ndarray, eta: float = 0.9, max_iters: int = 200,
                 exclude: np.ndarray | None = None, min_distance: float = 0.0) -> float:
        """Largest fraction of ``dx`` keeping every vertex-triangle pair apart.

        Additive CCD (Li et al. 2021, conservative rescaling ``eta``): each pair
        advances by ``eta d / l_p`` (``l_p`` bounds its relative speed) until its
        distance has shrunk to ``(1 - eta)`` of the start. Assumes ``x`` is
        intersection-free for these pairs.

        Parameters
        ----------
        x, dx : (n, 3) float64 positions and step.
        exclude : (q,) int vertices whose pairs are skipped (already inside the other part).
        min_distance : also stop before a pair comes closer than ``min(min_distance, d0 / 2)``
            (a warm start should not land deep in the barrier).
        """
        nodes = self._swept_pairs(x, dx, exclude)
        return additive_ccd(x[nodes], dx[nodes], eta, max_iters, min_distance)

    def _swept_pairs(self, x, dx, exclude=None):
        """(P, 4) vertex-triangle pairs whose swept bounding spheres over x -> x + dx overlap."""
        p0, p1 = x, x + dx
        vs, fs = [], []
        for verts, faces in self.directed:
            if exclude is not None:
                verts = np.setdiff1d(verts, exclude)
            tri = np.concatenate([p0[self.F[faces]], p1[self.F[faces]]], axis=1)   # (k, 6, 3) swept corners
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
            return np.zeros((0, 4), dtype=np.int64)
        v, f = np.concatenate(vs), np.concatenate(fs)
        keep = np.all(self.F[f] != v[:, None], axis=1)
        nodes = np.column_stack([v[keep], self.F[f[keep]]])
        return nodes

    def vertex_steps(self, x: np.ndarray, dx: np.ndarray, min_distance: float = 0.0) -> np.ndarray:
        """(n,) per-vertex step fractions: each pair's CCD time applied to its four vertices
        (1 for vertices in no limiting pair). Used to clamp a warm start locally."""
        nodes = self._swept_pairs(x, dx)
        t = additive_ccd_times(x[nodes], dx[nodes], min_distance=min_distance)
        out = np.ones(len(x))
        np.minimum.at(out, nodes.ravel(), np.repeat(t, 4))
        return out



def additive_ccd(x: np.ndarray, dx: np.ndarray, eta: float = 0.9, max_iters: int = 200,
                 min_distance: float = 0.0) -> float:
    """Conservative time of impact of point-triangle pairs moving linearly (the minimum of
    :func:`additive_ccd_times`)."""
    return float(additive_ccd_times(x, dx, eta, max_iters, min_distance, prune=True).min(initial=1.0))


def additive_ccd_times(x: np.ndarray, dx: np.ndarray, eta: float = 0.9, max_iters: int = 200,
                       min_distance: float = 0.0, prune: bool = False) -> np.ndarray:
    """Per-pair conservative times of impact (additive CCD, Li et al. 2021).

    Each pair keeps a thickness ``xi = min(min_distance, d0 / 2)`` (d0: its start distance)
    and advances by ``eta (d - xi) / l_p`` (``l_p`` bounds its relative speed) until
    ``d - xi`` has shrunk to ``(1 - eta)`` of its start value.

    Parameters
    ----------
    x, dx : (P, 4, 3) float64 (point, t0, t1, t2) positions and displacements (x is not modified).
    prune : stop refining pairs that cannot beat the smallest time found (for the minimum only).

    Returns
    -------
    (P,) float64 in [0, 1]: pair p stays at distance >= xi + (1 - eta)(d0 - xi) up to its time
    (1 when it never comes that close within the step; 0 for a pair already touching).
    """
    out = np.ones(len(x))
    if len(x) == 0:
        return out
    dx = dx - dx.mean(axis=1, keepdims=True)                 # relative motion only
    lp = np.linalg.norm(dx[:, 0], axis=1) + np.linalg.norm(dx[:, 1:], axis=2).max(1)
    idx = np.flatnonzero(lp > 0)
    x, dx, lp = x[idx].copy(), dx[idx], lp[idx]
    d = np.sqrt(point_triangle_distance(x[:, 0], x[:, 1], x[:, 2], x[:, 3]))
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
        dfun[active] = np.sqrt(point_triangle_distance(xa[:, 0], xa[:, 1], xa[:, 2], xa[:, 3])) - xi[active]
        hit = (toi[active] > 0) & (dfun[active] < gap[active])
        toi[active] += np.where(hit, 0.0, tl)
        if prune:
            result = min(result, toi[active][hit].min(initial=1.0))
        done = hit | (toi[active] >= min(result, 1.0 - 1e-12))
        active = active[~done]
    out[idx[d > 0]] = np.minimum(toi[d > 0], 1.0)
    return out


# ---------------------------------------------------------------- assembly
def _scatter_gradient(nodes, g, n):
    dof = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), 3 * nodes.shape[1])
    out = np.zeros(3 * n)
    np.add.at(out, dof.ravel(), g.ravel())
    return out


def _scatter_hessian(nodes, H, n):
    dof = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), 3 * nodes.shape[1])
    k = dof.shape[1]
    rows = np.repeat(dof, k, axis=1).ravel()
    cols = np.tile(dof, (1, k)).ravel()
    return sp.csr_matrix((H.ravel(), (rows, cols)), shape=(3 * n, 3 * n))


class _Cached:
    """Recompute pair data only when x changes (energy, gradient, hessian share it)."""

    def __init__(self):
        self._key = None
        self._val = None

    def get(self, x, make):
        if self._key is None or self._key.shape != x.shape or not np.array_equal(self._key, x):
            self._key, self._val = x.copy(), make(x)
        return self._val


class BarrierContact:
    """IPC log-barrier contact potential on a :class:`ContactSurface`.

    Parameters
    ----------
    surface : ContactSurface
    dhat : float
        Activation distance d_hat, metres (> 0).
    stiffness : float
        Barrier stiffness kappa, J / m^4 (the barrier acts on squared distances).
    project : bool
        PSD-project each pair's 12x12 Hessian (Newton needs it; False gives the
        exact Hessian, for derivative checks).

    Notes
    -----
    x is (3n,) node-major. ``energy`` is ``inf`` when a pair touches (s <= 0):
    a line search then backs off.
    """

    def __init__(self, surface: ContactSurface, dhat: float, stiffness: float, project: bool = True):
        if not (np.isfinite(dhat) and dhat > 0):
            raise ValueError(f"dhat must be a finite distance > 0 (e.g. 1 % of the mean edge length), got {dhat}")
        if not (np.isfinite(stiffness) and stiffness > 0):
            raise ValueError(f"barrier stiffness must be finite and > 0, got {stiffness}")
        self.surface, self.dhat, self.kappa, self.project = surface, float(dhat), float(stiffness), project
        self._cache = _Cached()

    def _pairs(self, x):
        return self._cache.get(x, lambda x: self.surface.candidates(x.reshape(-1, 3), self.dhat))

    def _b(self, s):
        sh = self.dhat ** 2
        return -self.kappa * (s - sh) ** 2 * np.log(s / sh)

    def _db(self, s):
        sh = self.dhat ** 2
        return -self.kappa * (s - sh) * (2 * np.log(s / sh) - sh / s + 1)

    def _d2b(self, s):
        sh = self.dhat ** 2
        return -self.kappa * (2 * np.log(s / sh) + (s - sh) * (s + sh) / s ** 2 + 2 * (s - sh) / s)

    def energy(self, x) -> float:
        c = self._pairs(np.asarray(x, dtype=np.float64))
        if np.any(c.s <= 0):
            return np.inf
        return float(self._b(c.s).sum())

    def gradient(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        c = self._pairs(x)
        X = x.reshape(-1, 3)
        p, t = X[c.nodes[:, 0]], X[c.nodes[:, 1:]]
        g = point_triangle_distance_gradient(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        return _scatter_gradient(c.nodes, self._db(c.s)[:, None] * g, len(X))

    has_exact_hessian = True

    def hessian(self, x, project: bool | None = None) -> sp.csr_matrix:
        """(3n, 3n) CSR barrier Hessian, each pair's 12x12 block PSD-projected unless ``project``
        (default ``self.project``) is False: Newton's exact steps near convergence ask for the
        exact one (with the projected barrier a resting contact turned the tail linear: an arm
        pose crawled 1e-4 -> 1.7e-5 in 8 'exact' steps and hit the 60-iteration cap)."""
        x = np.asarray(x, dtype=np.float64)
        c = self._pairs(x)
        X = x.reshape(-1, 3)
        p, t = X[c.nodes[:, 0]], X[c.nodes[:, 1:]]
        g = point_triangle_distance_gradient(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        H = point_triangle_distance_hessian(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        H = self._d2b(c.s)[:, None, None] * g[:, :, None] * g[:, None, :] + self._db(c.s)[:, None, None] * H
        project = self.project if project is None else project
        return _scatter_hessian(c.nodes, psd_projection(H) if project else H, len(X))

    def max_step(self, x, dx) -> float:
        return self.surface.max_step(np.asarray(x, float).reshape(-1, 3), np.asarray(dx, float).reshape(-1, 3))

    def forces(self, x) -> np.ndarray:
        """(n, 3) contact forces -grad E on the nodes, newtons."""
        return -self.gradient(x).reshape(-1, 3)

    def stats(self, x, depth: float | None = None) -> ContactStats:
        """Active pairs, closest distance and penetration (searched within ``depth``, default 10 d_hat)."""
        X = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        c = self._pairs(np.asarray(x, dtype=np.float64))
        v, dep = self.surface.penetration(X, 10 * self.dhat if depth is None else depth)
        return ContactStats(int(len(c.s)), float(np.sqrt(c.s.min())) if len(c.s) else np.inf,
                            float(dep.max(initial=0.0)), int(len(v)))


class PenetrationPenalty:
    """Signed-distance penalty that pushes interpenetrating vertices out.

    The pairing is frozen at ``x_ref`` (the start of a solve): each vertex that
    is inside there keeps its closest triangle of the other group, and its
    energy is ``k/2 (offset - phi)^2`` while ``phi < offset``, ``phi`` the
    signed distance to that triangle's plane (outward positive). Frozen pairs
    and the plane distance make the energy C1 and free of kinks for the whole
    solve (a closest-triangle switch is a convex kink that stalls a line search).
    ``grad phi = [n, -w0 n, -w1 n, -w2 n]`` exactly (w: barycentrics of the
    projection, n: unit normal); the Hessian is Gauss-Newton ``k grad phi grad phi^T``.

    Parameters
    ----------
    surface : ContactSurface
    stiffness : float
        k, N/m per vertex.
    depth : float
        How deep below the other group a vertex still counts as inside, metres.
    offset : float
        Target separation (use the barrier's d_hat so the barrier takes over smoothly).
    x_ref : (3n,) or (n, 3) float64
        Configuration that fixes the pairs.
    ccd : cap steps by CCD for the vertices not inside at ``x_ref`` (``max_step``).
    """

    def __init__(self, surface: ContactSurface, stiffness: float, depth: float, offset: float, x_ref,
                 ccd: bool = True):
        for name, val in (("stiffness", stiffness), ("depth", depth)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"penalty {name} must be finite and > 0, got {val}")
        if not (np.isfinite(offset) and 0 <= offset < depth):
            raise ValueError(f"penalty offset must be in [0, depth), got {offset} (depth {depth})")
        self.surface, self.k, self.depth, self.offset = surface, float(stiffness), float(depth), float(offset)
        self.ccd = bool(ccd)
        c, phi, _ = surface.signed_distances(np.asarray(x_ref, dtype=np.float64).reshape(-1, 3), depth)
        self.nodes = c.nodes[phi < 0]                  # (q, 4) vertex, t0, t1, t2
        self._cache = _Cached()

    def _state(self, x):
        def make(x):
            X = x.reshape(-1, 3)
            p, t = X[self.nodes[:, 0]], X[self.nodes[:, 1:]]
            n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            phi = ((p - t[:, 0]) * n).sum(1)
            act = phi < self.offset
            uv = _face_params(p[act], t[act])
            w = np.column_stack([1.0 - uv.sum(1), uv])
            a = np.concatenate([np.ones((len(w), 1)), -w], axis=1)
            grad = (a[:, :, None] * n[act, None, :]).reshape(len(w), 12)
            return self.nodes[act], phi[act], grad
        return self._cache.get(x, make)

    def max_step(self, x, dx) -> float:
        """CCD for every vertex not already inside: the penalty phase never makes new intersections
        (1.0 when built with ``ccd=False``)."""
        if not self.ccd:
            return 1.0
        return self.surface.max_step(np.asarray(x, float).reshape(-1, 3), np.asarray(dx, float).reshape(-1, 3),
                                     exclude=self.nodes[:, 0])

    def energy(self, x) -> float:
        _, phi, _ = self._state(np.asarray(x, dtype=np.float64))
        return float(0.5 * self.k * ((self.offset - phi) ** 2).sum())

    def gradient(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        nodes, phi, g = self._state(x)
        return _scatter_gradient(nodes, -self.k * (self.offset - phi)[:, None] * g, len(x) // 3)

    def hessian(self, x) -> sp.csr_matrix:
        x = np.asarray(x, dtype=np.float64)
        nodes, _, g = self._state(x)
        return _scatter_hessian(nodes, self.k * g[:, :, None] * g[:, None, :], len(x) // 3)


def barrier_stiffness(force: float, dhat: float) -> float:
    """Barrier stiffness kappa (J/m^4) whose repulsion at d = d_hat / 2 equals ``force`` (N).

    At s = s_hat / 4 the barrier force magnitude is ``|b'(s)| 2 d = (3/4)(3 + 2 ln 4) kappa d_hat^3``.
    """
    return float(force / (0.75 * (3.0 + 2.0 * np.log(4.0)) * dhat ** 3))


@dataclass(frozen=True)
class ContactSettings:
    """Self-contact controls.

    dhat : barrier activation distance (m), e.g. 1 % of the mean edge length.
    stiffness : barrier kappa (J/m^4); see :func:`barrier_stiffness`.
    penalty_stiffness : k (N/m) of the interpenetration penalty.
    depth : how deep below the other part a vertex still counts as inside (m).
    max_rounds : penalty stiffening rounds (x4 each) before giving up.
    penalty_ccd : cap the penalty phase's steps by CCD for the vertices not yet inside, so it
        makes no new intersection. Off, a vertex pushed through a face is caught (and pushed
        back) by the next round instead; on skinned armpit poses of the ``arm`` scene, where the
        capped steps shrank to ~1e-4 for dozens of iterations, off solved a pose in 8.9 s where
        on took 26 s, and failed fewer poses (see ``pipelines.samples.contact_settings``).
    """
    dhat: float
    stiffness: float
    penalty_stiffness: float
    depth: float
    max_rounds: int = 6
    penalty_ccd: bool = True

    def __post_init__(self):
        for name in ("dhat", "stiffness", "penalty_stiffness", "depth"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"contact {name} must be finite and > 0, got {v}")
        if self.depth <= self.dhat:
            raise ValueError(f"contact depth ({self.depth}) must exceed dhat ({self.dhat}): "
                             "use a few mean edge lengths")


class SelfContact:
    """The contact policy: barrier when apart, penalty while interpenetrating.

    Parameters
    ----------
    surface : ContactSurface
    settings : ContactSettings
    """

    def __init__(self, surface: ContactSurface, settings: ContactSettings):
        self.surface, self.settings = surface, settings
        self.barrier = BarrierContact(surface, settings.dhat, settings.stiffness)

    def penalty_at(self, x, stiffness: float | None = None) -> PenetrationPenalty:
        """The penetration penalty with pairs frozen at x (3n,)."""
        s = self.settings
        return PenetrationPenalty(self.surface, stiffness or s.penalty_stiffness, s.depth, s.dhat, x,
                                  ccd=s.penalty_ccd)

    def penetrating(self, x) -> bool:
        """True when some vertex of a group is inside the other part."""
        return len(self.surface.penetration(np.asarray(x, float).reshape(-1, 3), self.settings.depth)[0]) > 0

    def stats(self, x) -> ContactStats:
        return self.barrier.stats(x, self.settings.depth)



def solve_with_contact(potential, x0, contact: SelfContact, fixed=None, settings=None, wrap=None):
    """Minimise ``potential`` + contact from a start that may interpenetrate (quasistatic or one
    backward-Euler step).

    While ``x`` interpenetrates, Newton runs on ``potential + penalty`` (pairs frozen at the
    round's start, stiffness x4 per round, up to ``max_rounds``); once apart, on
    ``potential + barrier`` with the CCD-capped line search.

    Parameters
    ----------
    potential : Potential (elastic + pins + loads, or the incremental potential).
    x0 : (3n,) float64 start; fixed dofs hold their targets.
    contact : SelfContact
    fixed : (3n,) bool or None.
    settings : fem.newton.NewtonSettings or None.
    wrap : optional callable applied to each contact term before it enters the sum (timing).

    Returns
    -------
    result : fem.newton.SolveResult of the barrier phase (iterations include the penalty phase).
    stats : ContactStats at the solution.

    Raises
    ------
    fem.newton.NewtonError when a phase does not converge, PenetrationError when the penalty
    cannot separate the parts.
    """
    from fem.newton import NewtonSettings, newton
    from fem.potentials import Sum
    settings = settings or NewtonSettings()
    wrap = wrap or (lambda p: p)
    x = np.array(x0, dtype=np.float64).ravel()
    iters = 0
    for k in range(contact.settings.max_rounds):
        if not contact.penetrating(x):
            break
        pen = contact.penalty_at(x, contact.settings.penalty_stiffness * 4.0 ** k)
        # this phase only has to separate the parts: the barrier phase converges tightly
        r = newton(Sum([potential, wrap(pen)]), x, fixed, replace(settings, tol=max(settings.tol, 1e-3)))
        x, iters = r.x, iters + r.stats.iterations
    else:
        if contact.penetrating(x):
            st = contact.stats(x)
            raise PenetrationError(f"{st.penetrating} vertices still interpenetrate (deepest "
                                   f"{st.max_penetration:.3g} m) after {contact.settings.max_rounds} penalty "
                                   "rounds: raise penalty_stiffness or depth, or start from a less extreme pose")
    r = newton(Sum([potential, wrap(contact.barrier)]), x, fixed, settings)
    r.stats.iterations += iters
    return r, contact.stats(r.x)


class PenetrationError(RuntimeError):
    """Contact groups that stay interpenetrated after the penalty rounds."""
