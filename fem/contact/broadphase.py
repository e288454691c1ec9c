"""Broad phase: pairs of bounding spheres that come within a distance, by k-d tree.

``bench/contact_broadphase.py`` measures this against python-fcl's and IPC Toolkit's broad
phases on the same whole-surface queries.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _size_classes(r, k=3):
    """Index arrays splitting radii r into up to k classes at quantiles (small spheres need a
    small search radius: one tree over all would search every sphere with the largest one)."""
    cuts = np.unique(np.quantile(r, np.linspace(0, 1, k + 1)[1:-1]))
    label = np.searchsorted(cuts, r)
    return [np.flatnonzero(label == c) for c in range(len(cuts) + 1) if np.any(label == c)]


def sphere_pairs(ca, ra, cb=None, rb=None, radius: float = 0.0) -> np.ndarray:
    """(P, 2) int pairs (i, j) of spheres A (centres ca (n, 3), radii ra (n,)) and B (cb (m, 3),
    rb (m,)) with ``|ca_i - cb_j| < radius + ra_i + rb_j``. Without B: pairs i < j within A."""
    ra = np.broadcast_to(np.asarray(ra, float), (len(ca),))
    if len(ca) == 0 or (cb is not None and len(cb) == 0):
        return np.zeros((0, 2), dtype=np.int64)
    same = cb is None
    cb, rb = (ca, ra) if same else (cb, np.broadcast_to(np.asarray(rb, float), (len(cb),)))
    out = []
    ka, kb = _size_classes(ra), _size_classes(rb)
    trees_b = [cKDTree(cb[j]) for j in kb]
    for i, ia in enumerate(ka):
        ta = cKDTree(ca[ia])
        for j, jb in enumerate(kb):
            if same and j < i:
                continue
            r = radius + ra[ia].max() + rb[jb].max()
            if same and i == j:
                ij = ta.query_pairs(r, output_type="ndarray").astype(np.int64)
            else:
                m = ta.sparse_distance_matrix(trees_b[j], r, output_type="ndarray")
                ij = np.column_stack([m["i"], m["j"]]).astype(np.int64)
            out.append(np.column_stack([ia[ij[:, 0]], jb[ij[:, 1]]]))
    ij = np.concatenate(out)
    if same:
        ij = np.sort(ij, axis=1)
    # the trees used each class's largest radius: keep the pairs whose own spheres meet
    gap = np.linalg.norm(ca[ij[:, 0]] - cb[ij[:, 1]], axis=1)
    return ij[gap < radius + ra[ij[:, 0]] + rb[ij[:, 1]]]


def _points(x, prims):
    """(k, c, 3) the positions of primitives prims (k, c) (c * 2 of them for sweeps x (n, 2, 3))."""
    p = x[prims]
    return p.reshape(len(prims), int(np.prod(p.shape[1:-1])), 3)


def primitive_spheres(x, prims):
    """Centres (k, 3) and radii (k,) of bounding spheres of primitives ``prims`` (k, c) over x (n, 3)
    (or over a sweep when x is (n, 2, 3): start and end positions)."""
    p = _points(x, prims)
    centre = p.mean(axis=1)
    return centre, np.sqrt(((p - centre[:, None]) ** 2).sum(2).max(1))


def boxes_meet(x, pa, pb, pad: float) -> np.ndarray:
    """(P,) True where the bounding boxes of primitives pa (P, ca) and pb (P, cb) (node ids into
    x (n, 3), or (n, 2, 3) for sweeps) come within ``pad`` on every axis."""
    a, b = _points(x, pa), _points(x, pb)
    return np.all((a.min(1) - pad <= b.max(1)) & (b.min(1) - pad <= a.max(1)), axis=1)


def vertex_face_pairs(x, verts, F, faces, radius: float):
    """(v, f): vertices ``verts`` and faces ``faces`` (ids into F) not containing them whose
    spheres and boxes come within radius (x (n, 3), or (n, 2, 3) for sweeps)."""
    cf, rf = primitive_spheres(x, F[faces])
    cv, rv = primitive_spheres(x, verts[:, None])
    ij = sphere_pairs(cv, rv, cf, rf, radius)
    v, f = verts[ij[:, 0]], faces[ij[:, 1]]
    own = np.any(F[f] == v[:, None], axis=1)                   # a vertex never meets its own faces
    v, f = v[~own], f[~own]
    keep = boxes_meet(x, v[:, None], F[f], radius)
    return v[keep], f[keep]


def edge_pairs(x, E, groups, radius: float) -> np.ndarray:
    """(P, 2) edge-id pairs (a < b) of edges E (m, 2) sharing no vertex whose spheres and boxes
    come within radius (x (n, 3), or (n, 2, 3) for sweeps).

    ``groups`` : sequence of (edge ids a, edge ids b) to pair across, or None for all of E.
    """
    c, r = primitive_spheres(x, E)
    if groups is None:
        return _meet(x, E, sphere_pairs(c, r, radius=radius), radius)
    out = [np.zeros((0, 2), dtype=np.int64)]
    for ga, gb in groups:
        ij = sphere_pairs(c[ga], r[ga], c[gb], r[gb], radius)
        out.append(np.column_stack([ga[ij[:, 0]], gb[ij[:, 1]]]))
    ab = np.sort(np.concatenate(out), axis=1)
    return _meet(x, E, np.unique(ab[ab[:, 0] != ab[:, 1]], axis=0), radius)   # groups may share edges


def _meet(x, E, ab, radius):
    """The edge pairs ab (P, 2) that share no vertex and whose boxes come within radius."""
    a, b = E[ab[:, 0]], E[ab[:, 1]]
    ab = ab[~(a[:, :, None] == b[:, None, :]).any(axis=(1, 2))]
    return ab[boxes_meet(x, E[ab[:, 0]], E[ab[:, 1]], radius)]


def ipctk_available() -> bool:
    try:
        import ipctk  # noqa: F401
    except ImportError:
        return False
    return True


class IpcBroadPhase:
    """IPC Toolkit's LBVH broad phase over a whole surface (optional dependency ``ipctk``).

    Parameters
    ----------
    F : (k, 3) int surface triangles indexing mesh nodes; E : (m, 2) int our edge list of F
        (candidate edge ids are returned in its numbering).
    """

    def __init__(self, F, E):
        import ipctk
        self.ipctk = ipctk
        self._args = (F, E)
        self.ids = np.unique(F)                                   # surface nodes, in mesh numbering
        local = np.full(int(F.max()) + 1, -1, dtype=np.int64)
        local[self.ids] = np.arange(len(self.ids))
        Fl = local[F].astype(np.int32)
        El = ipctk.edges(Fl)
        self.mesh = ipctk.CollisionMesh(np.zeros((len(self.ids), 3)), El, Fl)
        # ipctk numbers edges its own way: map them onto E through their sorted end points
        n = int(F.max()) + 1
        keys = E[:, 0] * n + E[:, 1]
        e = np.sort(self.ids[El], axis=1)
        self.to_ours = np.searchsorted(keys, e[:, 0] * n + e[:, 1])

    def __reduce__(self):                  # ipctk objects do not pickle: rebuild on the other side
        return IpcBroadPhase, self._args

    def _read(self, c):
        from operator import attrgetter
        fv, ee = c.fv_candidates, c.ee_candidates
        get = lambda lst, name: np.fromiter(map(attrgetter(name), lst), np.int64, len(lst))
        v, f = self.ids[get(fv, "vertex_id")], get(fv, "face_id")
        ab = np.sort(np.column_stack([self.to_ours[get(ee, "edge0_id")], self.to_ours[get(ee, "edge1_id")]]), axis=1)
        # ipctk's threads return candidates in any order: sort, so that sums (and results) repeat
        i, j = np.lexsort((f, v)), np.lexsort((ab[:, 1], ab[:, 0]))
        return v[i], f[i], ab[j]

    def pairs(self, x, radius: float):
        """Candidates at x (n, 3) within ``radius``: vertices (P,), faces (P,), edge-id pairs (Q, 2)."""
        c = self.ipctk.Candidates()
        c.build(self.mesh, np.asfortranarray(x[self.ids]), radius / 2, self.ipctk.LBVH())
        return self._read(c)

    def has_intersections(self, x) -> bool:
        """True when some edge of the surface at x (n, 3) crosses one of its triangles."""
        return bool(self.ipctk.has_intersections(self.mesh, np.asfortranarray(x[self.ids])))

    def swept_pairs(self, x, dx):
        """Candidates whose swept boxes over x -> x + dx (n, 3) overlap, as :meth:`pairs`."""
        c = self.ipctk.Candidates()
        c.build(self.mesh, np.asfortranarray(x[self.ids]), np.asfortranarray((x + dx)[self.ids]), 0.0,
                self.ipctk.LBVH())
        return self._read(c)
