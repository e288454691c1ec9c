"""A closed contact surface, either its named face groups or the whole surface: candidate
vertex-triangle and edge-edge pairs, signed distances, penetration, and CCD step limits."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from fem.distance import (PT, PE0, PP2, TRIANGLE_EDGES, closest_point_weights, point_triangle_distance,
                          point_triangle_distance_type)

from fem.edge_distance import edge_edge_distance, edge_edge_distance_type, MOLLIFIER_SCALE

from .broadphase import (IpcBroadPhase, edge_pairs, ipctk_available, primitive_spheres, sphere_pairs,
                         vertex_face_pairs)
from .intersection import segment_triangle_intersects
from .ccd import additive_ccd, additive_ccd_times, share_vertex, swept_edge_pairs, swept_pairs


class ContactRegionError(ValueError):
    """A contact region that cannot be used (empty, out of range)."""


@dataclass(frozen=True)
class ContactStats:
    """Contact state of one configuration.

    pairs : active barrier pairs (s < d_hat^2, vertex-triangle plus edge-edge) or penalised vertices.
    min_distance : smallest unsigned vertex-triangle or edge-edge distance of the candidate
        pairs (inf if none near).
    max_penetration : deepest vertex inside the other part (0 if none), metres.
    penetrating : number of vertices inside the other part.
    ee_pairs : the active edge-edge pairs among ``pairs``.
    """
    pairs: int
    min_distance: float
    max_penetration: float
    penetrating: int
    ee_pairs: int = 0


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


@dataclass(frozen=True, eq=False)
class EdgePairs:
    """Edge-edge candidate pairs with their geometry at one configuration.

    e : (P, 2) int edge ids into ``ContactSurface.edges`` (a < b);
    nodes : (P, 4) int (ea0, ea1, eb0, eb1); kind : (P,) int region code (fem.edge_distance);
    s : (P,) float64 squared distances; eps_x : (P,) float64 mollifier thresholds from the rest edges.
    """
    e: np.ndarray
    nodes: np.ndarray
    kind: np.ndarray
    s: np.ndarray
    eps_x: np.ndarray


def face_normals(x, F):
    """(k, 3) unit normals of the triangles F (k, 3) at positions x (n, 3)."""
    n = np.cross(x[F[:, 1]] - x[F[:, 0]], x[F[:, 2]] - x[F[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

class ContactSurface:
    """A closed triangle surface and the face groups that may touch (or all of it).

    Parameters
    ----------
    F : (k, 3) int
        Outward-oriented closed surface triangles indexing mesh nodes.
    pairs : sequence of (faces_a, faces_b), or None for the whole surface
        Each an array of face indices into ``F``; vertices of ``faces_a`` are
        tested against triangles of ``faces_b`` and the other way round (and, with
        ``edge_edge``, edges of one against edges of the other). None: every vertex
        against every triangle and every edge against every edge of F (self-contact of
        the whole surface), minus the pairs adjacent at rest (see ``rest_gap``).
    rest : (n, 3) float64 or None
        Rest positions: the edge-edge mollifier thresholds and the rest exclusions need them.
    edge_edge : bool or None
        Also edge-edge pairs (default: only for the whole surface, so named-pair scenes keep
        their point-triangle numbers).
    rest_gap : float
        Whole surface only: pairs closer than this at rest whose primitives are within two
        edges of each other on the surface (a vertex of one in the 2-ring of a vertex of the
        other) never count (a few d_hat; the pipeline passes 5). Those are neighbours that
        badly shaped or sharply creased rest triangles put at or near the barrier, where any
        strain would switch it on; the elements between them keep them apart, and excluding
        them keeps the rest state and its neighbourhood barrier-free. Pairs far apart on the
        surface stay candidates however close at rest: a fold of skin touching itself is contact.
    broad_phase : "auto" | "ipctk" | "kdtree"
        Whole surface only: IPC Toolkit's LBVH (fewer, tighter candidates; ``auto`` when
        ``ipctk`` imports) or our k-d tree over bounding spheres (``bench/contact_broadphase.py``
        compares them; the pairs are the same).

    Raises
    ------
    ContactRegionError
        no pairs, a group with no faces, face indices outside ``[0, k)``, edge-edge contact
        or ``rest_gap`` without ``rest``, or ``rest`` of the wrong shape.

    Notes
    -----
    For the whole surface the "inside" test (penalty phase, ``penetration``) only trusts a
    vertex behind a face when its patch of such vertices has an edge through a triangle: a
    concave nook reads as "behind a nearby face" without crossing anything.
    """

    def __init__(self, F: np.ndarray, pairs: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
                 rest: np.ndarray | None = None, edge_edge: bool | None = None, rest_gap: float = 0.0,
                 broad_phase: str = "auto"):
        F = np.ascontiguousarray(F, dtype=np.int64)
        if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
            raise ContactRegionError(f"F must be a non-empty (k, 3) int array of surface triangles, got {F.shape}")
        self.whole = pairs is None
        if not self.whole and len(pairs) == 0:
            raise ContactRegionError("no contact pairs given: pass at least one (faces_a, faces_b) pair of "
                                     "face-index arrays, or pairs=None for the whole surface")
        directed, face_pairs = [], []
        for i, (fa, fb) in enumerate(pairs or ()):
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
            face_pairs.append((fa, fb))
            directed.append((np.unique(F[fa]), fb))
            directed.append((np.unique(F[fb]), fa))
        if self.whole:
            directed.append((np.unique(F), np.arange(len(F))))
        self.F = F
        self.directed = tuple(directed)           # (vertex ids, face ids) tested one way
        self.vertices = np.unique(np.concatenate([v for v, _ in directed]))
        e = np.sort(F[:, TRIANGLE_EDGES].reshape(-1, 2), axis=1)
        self.edges, self._edge_of, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        self._edge_of = self._edge_of.reshape(-1, 3)   # (k, 3) edge id of face edge (t0t1, t1t2, t2t0)
        self.closed = bool(np.all(counts == 2))
        # edge groups tested against each other (None: all pairs of the whole surface)
        self.edge_groups = None if self.whole else tuple(
            (np.unique(self._edge_of[fa]), np.unique(self._edge_of[fb])) for fa, fb in face_pairs)
        self.edge_edge = self.whole if edge_edge is None else bool(edge_edge)
        self.rest = None if rest is None else np.ascontiguousarray(rest, dtype=np.float64)
        if self.rest is not None and (self.rest.ndim != 2 or self.rest.shape[1] != 3 or len(self.rest) <= F.max()):
            raise ContactRegionError(f"rest must be (n, 3) positions of every node F indexes (n > {F.max()}), "
                                     f"got {self.rest.shape}")
        if self.edge_edge and self.rest is None:
            raise ContactRegionError("edge-edge contact needs the rest positions for its mollifier: "
                                     "pass rest=X (n, 3)")
        if self.rest is not None:
            d = self.rest[self.edges[:, 1]] - self.rest[self.edges[:, 0]]
            self._rest_len2 = (d * d).sum(1)            # (m,) rest squared edge lengths
        n_edges = self._edge_of.max() + 1
        # features on the rim of a group: a vertex near the rim can pass round it (onto faces of
        # no group) and flip the pseudo-normal sign without crossing anything, so the "inside"
        # test only trusts closest features interior to their group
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
        self._ring = self._excluded_vf = self._excluded_ee = self._ipc = None
        if broad_phase not in ("auto", "ipctk", "kdtree"):
            raise ValueError(f"broad_phase must be 'auto', 'ipctk' or 'kdtree', got {broad_phase!r}")
        if self.whole and (broad_phase == "ipctk" or (broad_phase == "auto" and ipctk_available())):
            self._ipc = IpcBroadPhase(F, self.edges)
        self._ipc_last = None
        if self.whole:
            self._ring = _two_ring(self.edges, F.max() + 1)
            n = int(F.max()) + 1
            self._adjacency = sp.coo_matrix((np.ones(2 * len(self.edges)), (self.edges.ravel(),
                                             self.edges[:, ::-1].ravel())), shape=(n, n)).tocsr()
            if rest_gap > 0:
                if self.rest is None:
                    raise ContactRegionError("rest_gap needs the rest positions: pass rest=X (n, 3)")
                self._excluded_vf, self._excluded_ee = self._rest_exclusions(float(rest_gap))

    # ---------------------------------------------------------------- queries
    def candidates(self, x: np.ndarray, radius: float) -> Pairs:
        """Vertex-triangle pairs closer than ``radius`` (unsigned distance), every pair.

        A vertex nearest to an edge shared by two triangles is in two pairs: each pair's
        distance is continuous in x, so their barrier sum is too. Keeping one pair per closest
        feature would not be: as the vertex crosses from one triangle's face region into the
        shared edge's region the pair count drops by one at an unchanged distance, and the
        energy jumps by a whole barrier term (Newton then stalls on the step).

        Parameters
        ----------
        x : (n, 3) float64 current node positions.
        radius : float, metres.
        """
        vs, fs = [], []
        if self.whole:
            v, f = self._whole_vf(x, radius)
            vs, fs = ([v], [f]) if len(v) else ([], [])
        for verts, faces in self.directed if not self.whole else ():
            tri = x[self.F[faces]]
            centre = tri.mean(axis=1)
            reach = np.sqrt(((tri - centre[:, None]) ** 2).sum(2).max())
            hits = cKDTree(centre).query_ball_point(x[verts], radius + reach)
            lens = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
            if lens.sum() == 0:
                continue
            vs.append(np.repeat(verts, lens))
            fs.append(faces[np.concatenate([h for h in hits if h]).astype(np.int64)])
        return self._pairs(x, vs, fs, radius, None if self._excluded_vf is None else self._rest_excluded_vf)

    def _pairs(self, x, vs, fs, radius, drop=None):
        if not vs:
            z = np.zeros(0, dtype=np.int64)
            return Pairs(z, z, np.zeros((0, 4), dtype=np.int64), z, np.zeros(0))
        v, f = np.concatenate(vs), np.concatenate(fs)
        keep = np.all(self.F[f] != v[:, None], axis=1)          # a vertex never contacts its own triangle
        if drop is not None:
            keep &= ~drop(v, f)
        if len(self.directed) > 2:                              # groups of several pairs may overlap
            vf = np.unique(np.stack([v[keep], f[keep]], 1), axis=0)
            v, f = vf[:, 0], vf[:, 1]
        else:
            v, f = v[keep], f[keep]
        p, t = x[v], x[self.F[f]]
        kind = point_triangle_distance_type(p, t[:, 0], t[:, 1], t[:, 2])
        s = point_triangle_distance(p, t[:, 0], t[:, 1], t[:, 2], kind)
        near = np.nonzero(s < radius * radius)[0]
        v, f = v[near], f[near]
        return Pairs(v, f, np.column_stack([v, self.F[f]]), kind[near], s[near])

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

        For the whole surface only a self-intersecting x has inside vertices (a part swallowed
        whole by another component, with no crossing, is not seen); the pairs returned are those
        of the vertices searched from the crossings outward (every face within ``depth`` outside
        the vertex's 2-ring), not of every vertex.
        """
        if self.whole:
            return self._whole_signed_distances(x, depth)
        c = self._nearest(x, depth)
        if len(c.v) == 0:
            return c, np.zeros(0), np.zeros((0, 3))
        c, sign, dist, unit = self._closest_signed(x, c)
        return c, sign * dist, sign[:, None] * unit

    def _closest_signed(self, x, c):
        """Each vertex's closest pair of c, its inside sign (-1 / +1), distance and unit direction."""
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
        return c, sign, dist, unit

    def _whole_signed_distances(self, x, depth):
        """:meth:`signed_distances` of the whole surface, searched outward from the crossings:
        starting at the crossing edges' and faces' vertices, then the neighbours of every vertex
        found inside, until no new one is (a certified inside patch is connected to a crossing)."""
        cross = self._crossings(x)
        parts, known = [], np.zeros(len(x), bool)
        frontier = np.unique(np.r_[self.edges[cross[:, 0]].ravel(), self.F[cross[:, 1]].ravel()])
        while len(frontier):
            known[frontier] = True
            v, f = vertex_face_pairs(x, frontier, self.F, self.directed[0][1], depth)
            c = self._pairs(x, [v], [f], depth, drop=self._ring_vf)
            if len(c.v) == 0:
                break
            parts.append(self._closest_signed(x, c))
            inside = parts[-1][0].v[parts[-1][1] < 0]
            nb = np.unique(self._adjacency[inside].indices)
            frontier = nb[~known[nb]]
        if not parts:
            z = np.zeros(0, dtype=np.int64)
            return Pairs(z, z, np.zeros((0, 4), dtype=np.int64), z, np.zeros(0)), np.zeros(0), np.zeros((0, 3))
        c = Pairs(*(np.concatenate([getattr(p[0], k) for p in parts]) for k in ("v", "f", "nodes", "kind", "s")))
        sign, dist, unit = (np.concatenate([p[i] for p in parts]) for i in (1, 2, 3))
        if np.any(sign < 0):
            sign = np.where(self._certified(x, c.v, sign < 0, cross), sign, 1.0)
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
            # a vertex with no centre within depth + reach has no triangle within depth: skipped
            dc, j = tree.query(x[verts], kk, distance_upper_bound=depth + reach)
            dc, j = dc.reshape(len(verts), kk), j.reshape(len(verts), kk)
            near = np.isfinite(dc[:, 0])
            verts, j = verts[near], j[near]
            j = np.where(j < len(faces), j, j[:, :1])       # centres beyond the bound: the nearest again
            if not len(verts):
                continue
            t = x[self.F[faces[j.ravel()]]]
            s = point_triangle_distance(np.repeat(x[verts], kk, axis=0), t[:, 0], t[:, 1], t[:, 2])
            bound = np.minimum(np.sqrt(s.reshape(len(verts), kk).min(1)), depth)
            hits = tree.query_ball_point(x[verts], bound + reach)
            lens = np.fromiter((len(hh) for hh in hits), dtype=np.int64, count=len(hits))
            if lens.sum():
                vs.append(np.repeat(verts, lens))
                fs.append(faces[np.concatenate([hh for hh in hits if hh]).astype(np.int64)])
        return self._pairs(x, vs, fs, depth)

    # ------------------------------------------------------- whole-surface rules
    def _ring_vf(self, v, f):
        """(P,) True where face f has a vertex in the 2-ring of vertex v."""
        if len(v) == 0:
            return np.zeros(0, bool)
        return np.asarray(self._ring[np.repeat(v, 3), self.F[f].ravel()]).reshape(-1, 3).any(1)

    def _ring_ee(self, nodes):
        """(P,) True where an end of edge a is in the 2-ring of an end of edge b (nodes (P, 4))."""
        if len(nodes) == 0:
            return np.zeros(0, bool)
        a, b = np.repeat(nodes[:, :2], 2, axis=1), np.tile(nodes[:, 2:], (1, 2))
        return np.asarray(self._ring[a.ravel(), b.ravel()]).reshape(-1, 4).any(1)

    def _rest_excluded_vf(self, v, f):
        if self._excluded_vf is None:
            return np.zeros(len(v), bool)
        return np.isin(v * len(self.F) + f, self._excluded_vf)

    def _rest_excluded_ee(self, e):
        if self._excluded_ee is None:
            return np.zeros(len(e), bool)
        return np.isin(e[:, 0] * len(self.edges) + e[:, 1], self._excluded_ee)

    def _rest_exclusions(self, gap):
        """Keys of the vertex-face (v k + f) and edge-edge (a m + b) pairs closer than ``gap`` at rest
        and within each other's 2-ring (see the class docstring)."""
        c = self.candidates(self.rest, gap)
        near = self._ring_vf(c.v, c.f)
        vf = np.unique(c.v[near] * len(self.F) + c.f[near])
        ee = np.zeros(0, dtype=np.int64)
        if self.edge_edge:
            e = self.edge_candidates(self.rest, gap)
            near = self._ring_ee(e.nodes)
            ee = np.unique(e.e[near, 0] * len(self.edges) + e.e[near, 1])
        return vf, ee

    def _crossings(self, x):
        """(P, 2) (edge, face) crossings at x; ipctk's has_intersections answers "none" first."""
        if self._ipc is not None and not self._ipc.has_intersections(x):
            return np.zeros((0, 2), dtype=np.int64)
        return self.intersections(x)

    def _certified(self, x, v, inside, cross):
        """(P,) bool: the flagged vertices v[inside] whose connected patch of flagged vertices has an
        edge through a triangle. A part pushed into another is bounded by such edges; a concave
        nook of the whole surface (a vertex in front of nothing but behind a nearby face's plane)
        has none, and the flag is dropped."""
        if len(cross) == 0:
            return np.zeros(len(v), bool)
        n = len(x)
        flag = np.zeros(n, bool)
        flag[v[inside]] = True
        E = self.edges[flag[self.edges].all(1)]
        A = sp.coo_matrix((np.ones(len(E)), (E[:, 0], E[:, 1])), shape=(n, n))
        _, label = connected_components(A, directed=False)
        hit = np.zeros(label.max() + 1, bool)
        ends = self.edges[cross[:, 0]].ravel()
        hit[label[ends[flag[ends]]]] = True
        return inside & hit[label[v]]

    def intersections(self, x: np.ndarray) -> np.ndarray:
        """(P, 2) int (edge id, face id): surface edges crossing a triangle they do not touch, at x (n, 3)."""
        ce, re = primitive_spheres(x, self.edges)
        cf, rf = primitive_spheres(x, self.F)
        ij = sphere_pairs(ce, re, cf, rf, 0.0)
        E, T = self.edges[ij[:, 0]], self.F[ij[:, 1]]
        ij = ij[~(E[:, :, None] == T[:, None, :]).any(axis=(1, 2))]
        E, T = self.edges[ij[:, 0]], self.F[ij[:, 1]]
        return ij[segment_triangle_intersects(x[E[:, 0]], x[E[:, 1]], x[T[:, 0]], x[T[:, 1]], x[T[:, 2]])]

    def rest_exclusions(self) -> tuple[int, int]:
        """Numbers of vertex-face and edge-edge pairs excluded as adjacent at rest."""
        return (0 if self._excluded_vf is None else len(self._excluded_vf),
                0 if self._excluded_ee is None else len(self._excluded_ee))

    def edge_candidates(self, x: np.ndarray, radius: float) -> EdgePairs:
        """Edge-edge pairs closer than ``radius`` that share no vertex (and are not excluded at rest).

        Parameters
        ----------
        x : (n, 3) float64 current node positions.
        radius : float, metres.
        """
        ab = edge_pairs(x, self.edges, self.edge_groups, radius) if self._ipc is None else self._ipc_pairs(x, radius)[2]
        nodes = self.edges[ab].reshape(-1, 4)
        keep = ~share_vertex(nodes) & ~self._rest_excluded_ee(ab)
        ab, nodes = ab[keep], nodes[keep]
        q = x[nodes].transpose(1, 0, 2)
        kind = edge_edge_distance_type(*q)
        s = edge_edge_distance(*q, kind)
        near = np.flatnonzero(s < radius * radius)
        ab = ab[near]
        eps_x = MOLLIFIER_SCALE * self._rest_len2[ab[:, 0]] * self._rest_len2[ab[:, 1]]
        return EdgePairs(ab, nodes[near], kind[near], s[near], eps_x)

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
                 exclude: np.ndarray | None = None, min_distance: float = 0.0,
                 edge_edge: bool | None = None) -> float:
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
        edge_edge : also edge-edge pairs (default: ``self.edge_edge``). The penalty phase turns
            them off: undoing a crossing moves crossed edges back through each other.
        """
        nodes = self._swept(x, dx, exclude)
        t = additive_ccd(x[nodes], dx[nodes], eta, max_iters, min_distance)
        if self.edge_edge if edge_edge is None else edge_edge:
            en = self._swept_edges(x, dx, exclude)
            t = min(t, additive_ccd(x[en], dx[en], eta, max_iters, min_distance, kind="ee"))
        return t

    def _ipc_pairs(self, x, radius, dx=None):
        """ipctk's candidates at x (or swept by dx), kept for the PT and EE queries of the same x."""
        key = self._ipc_last
        if (key is None or key[0] != radius or not np.array_equal(key[1], x)
                or (dx is None) != (key[2] is None) or (dx is not None and not np.array_equal(key[2], dx))):
            out = self._ipc.pairs(x, radius) if dx is None else self._ipc.swept_pairs(x, dx)
            self._ipc_last = key = (radius, x.copy(), None if dx is None else dx.copy(), out)
        return key[3]

    def _whole_vf(self, x, radius, dx=None):
        """Whole surface: candidate (v, f) within radius at x, or swept over x -> x + dx."""
        if self._ipc is not None:
            return self._ipc_pairs(x, radius, dx)[:2]
        verts, faces = self.directed[0]
        return vertex_face_pairs(x if dx is None else np.stack([x, x + dx], axis=1), verts, self.F, faces, radius)

    def _swept(self, x, dx, exclude=None):
        if not self.whole:
            return swept_pairs(self.F, self.directed, x, dx, exclude)
        v, f = self._whole_vf(x, 0.0, dx)
        keep = np.all(self.F[f] != v[:, None], axis=1) & ~self._rest_excluded_vf(v, f)
        if exclude is not None:
            keep &= ~np.isin(v, exclude)
        return np.column_stack([v[keep], self.F[f[keep]]]).astype(np.int64).reshape(-1, 4)

    def _swept_edges(self, x, dx, exclude=None):
        if self._ipc is not None:
            ab = self._ipc_pairs(x, 0.0, dx)[2]
            nodes = self.edges[ab].reshape(-1, 4)
            keep = ~share_vertex(nodes)
            if exclude is not None:
                keep &= ~np.isin(nodes, exclude).any(1)
            nodes, ab = nodes[keep], ab[keep]
        else:
            nodes, ab = swept_edge_pairs(self.edges, self.edge_groups, x, dx, exclude, return_edges=True)
        return nodes[~self._rest_excluded_ee(ab)]

    def vertex_steps(self, x: np.ndarray, dx: np.ndarray, min_distance: float = 0.0) -> np.ndarray:
        """(n,) per-vertex step fractions: each pair's CCD time applied to its four vertices
        (1 for vertices in no limiting pair). Used to clamp a warm start locally."""
        out = np.ones(len(x))
        for nodes, kind in ((self._swept(x, dx), "pt"),) + (((self._swept_edges(x, dx), "ee"),)
                                                            if self.edge_edge else ()):
            t = additive_ccd_times(x[nodes], dx[nodes], min_distance=min_distance, kind=kind)
            np.minimum.at(out, nodes.ravel(), np.repeat(t, 4))
        return out


def _two_ring(E, n):
    """(n, n) bool CSR: vertices within two edges of each other (E (m, 2) edges)."""
    A = sp.coo_matrix((np.ones(2 * len(E), bool), (E.ravel(), E[:, ::-1].ravel())), shape=(n, n)).tocsr()
    A = (A + sp.identity(n, dtype=bool, format="csr")).astype(np.int32)
    return ((A @ A) > 0).tocsr()
