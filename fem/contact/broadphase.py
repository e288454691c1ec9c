"""Broad phase: pairs of bounding spheres that come within a distance, by k-d tree.

``bench/contact_broadphase.py`` measures this against python-fcl's and IPC Toolkit's broad
phases on the same whole-surface queries.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def sphere_pairs(ca, ra, cb=None, rb=None, radius: float = 0.0) -> np.ndarray:
    """(P, 2) int pairs (i, j) of spheres A (centres ca (n, 3), radii ra (n,)) and B (cb (m, 3),
    rb (m,)) with ``|ca_i - cb_j| < radius + ra_i + rb_j``. Without B: pairs i < j within A."""
    ra = np.broadcast_to(np.asarray(ra, float), (len(ca),))
    if len(ca) == 0 or (cb is not None and len(cb) == 0):
        return np.zeros((0, 2), dtype=np.int64)
    if cb is None:
        ij = cKDTree(ca).query_pairs(radius + 2 * ra.max(), output_type="ndarray").astype(np.int64)
        cb, rb = ca, ra
    else:
        rb = np.broadcast_to(np.asarray(rb, float), (len(cb),))
        hits = cKDTree(cb).query_ball_point(ca, radius + ra + rb.max())
        lens = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
        if lens.sum() == 0:
            return np.zeros((0, 2), dtype=np.int64)
        ij = np.column_stack([np.repeat(np.arange(len(ca)), lens),
                              np.concatenate([h for h in hits if h]).astype(np.int64)])
    # the tree used the largest radius: keep the pairs whose own spheres meet
    gap = np.linalg.norm(ca[ij[:, 0]] - cb[ij[:, 1]], axis=1)
    return ij[gap < radius + ra[ij[:, 0]] + rb[ij[:, 1]]]


def primitive_spheres(x, prims):
    """Centres (k, 3) and radii (k,) of bounding spheres of primitives ``prims`` (k, c) over x (n, 3)
    (or over a sweep when x is (n, 2, 3): start and end positions)."""
    p = x[prims].reshape(len(prims), -1, 3)
    centre = p.mean(axis=1)
    return centre, np.sqrt(((p - centre[:, None]) ** 2).sum(2).max(1))


def vertex_face_pairs(x, verts, F, faces, radius: float):
    """(v, f): vertices ``verts`` and faces ``faces`` (ids into F) whose spheres come within radius."""
    cf, rf = primitive_spheres(x, F[faces])
    ij = sphere_pairs(x[verts] if x.ndim == 2 else x[verts].mean(1),
                      0.0 if x.ndim == 2 else 0.5 * np.linalg.norm(x[verts, 1] - x[verts, 0], axis=1),
                      cf, rf, radius)
    return verts[ij[:, 0]], faces[ij[:, 1]]


def edge_pairs(x, E, groups, radius: float) -> np.ndarray:
    """(P, 2) edge-id pairs (a < b) of edges E (m, 2) whose spheres come within radius.

    ``groups`` : sequence of (edge ids a, edge ids b) to pair across, or None for all of E.
    """
    c, r = primitive_spheres(x, E)
    if groups is None:
        return sphere_pairs(c, r, radius=radius)
    out = [np.zeros((0, 2), dtype=np.int64)]
    for ga, gb in groups:
        ij = sphere_pairs(c[ga], r[ga], c[gb], r[gb], radius)
        out.append(np.column_stack([ga[ij[:, 0]], gb[ij[:, 1]]]))
    ab = np.sort(np.concatenate(out), axis=1)
    return np.unique(ab[ab[:, 0] != ab[:, 1]], axis=0)          # groups may share edges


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

    def _read(self, c):
        from operator import attrgetter
        fv, ee = c.fv_candidates, c.ee_candidates
        get = lambda lst, name: np.fromiter(map(attrgetter(name), lst), np.int64, len(lst))
        v, f = self.ids[get(fv, "vertex_id")], get(fv, "face_id")
        ab = np.column_stack([self.to_ours[get(ee, "edge0_id")], self.to_ours[get(ee, "edge1_id")]])
        return v, f, np.sort(ab, axis=1)

    def pairs(self, x, radius: float):
        """Candidates at x (n, 3) within ``radius``: vertices (P,), faces (P,), edge-id pairs (Q, 2)."""
        c = self.ipctk.Candidates()
        c.build(self.mesh, np.asfortranarray(x[self.ids]), radius / 2, self.ipctk.LBVH())
        return self._read(c)

    def swept_pairs(self, x, dx):
        """Candidates whose swept boxes over x -> x + dx (n, 3) overlap, as :meth:`pairs`."""
        c = self.ipctk.Candidates()
        c.build(self.mesh, np.asfortranarray(x[self.ids]), np.asfortranarray((x + dx)[self.ids]), 0.0,
                self.ipctk.LBVH())
        return self._read(c)
