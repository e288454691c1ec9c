"""A closed contact surface and its named face groups: candidate pairs, signed distances,
penetration, and CCD step limits."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from fem.distance import (PT, PE0, PP2, TRIANGLE_EDGES, closest_point_weights, point_triangle_distance,
                          point_triangle_distance_type)

from .ccd import additive_ccd, additive_ccd_times, swept_pairs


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

def face_normals(x, F):
    """(k, 3) unit normals of the triangles F (k, 3) at positions x (n, 3)."""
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
        e = np.sort(F[:, TRIANGLE_EDGES].reshape(-1, 2), axis=1)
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
        facing = (self._vertex_normals(x)[c.v] * face_normals(x, self.F[c.f])).sum(1) < 0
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
        fn = face_normals(x, self.F)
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
        nodes = swept_pairs(self.F, self.directed, x, dx, exclude)
        return additive_ccd(x[nodes], dx[nodes], eta, max_iters, min_distance)
    def vertex_steps(self, x: np.ndarray, dx: np.ndarray, min_distance: float = 0.0) -> np.ndarray:
        """(n,) per-vertex step fractions: each pair's CCD time applied to its four vertices
        (1 for vertices in no limiting pair). Used to clamp a warm start locally."""
        nodes = swept_pairs(self.F, self.directed, x, dx)
        t = additive_ccd_times(x[nodes], dx[nodes], min_distance=min_distance)
        out = np.ones(len(x))
        np.minimum.at(out, nodes.ravel(), np.repeat(t, 4))
        return out
