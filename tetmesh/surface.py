"""Region of interest: the part of the skin a scene simulates, cut out and capped.

The region is the set of vertices whose summed skinning weight on the region
bones is at least ``threshold``. It is cut from the body by planes the rig
gives: where a region bone's child is outside the region, a plane near the
child's head; where a region bone's parent is outside, a plane near the bone's
head. Each cut is *local*: the surface is split along the plane and only the
far-side pieces holding mostly outside-bone weight are removed (an infinite
plane through the elbow also crosses the waist, and must not cut it there).
Each hole is capped flat with a quality triangulation; cap vertices are where
the region meets the rest of the body, and later stages skin them (kinematic).

Each plane's normal (across the outside bone, or across the region bone) and
offset (``OFFSETS`` along the bone, on both sides of the joint) is chosen by
the skinning weights: the candidate that loses the fewest region vertices plus
keeps the fewest outside-bone vertices in the piece that survives. A plane
through the right clavicle's head across the spine would slice the chest and
the shoulders off; across the clavicle it sits at the armpit. A plane across
the hip joint has both legs on its region side; moved below the crotch, the
other leg falls away.

Snapping (``SNAP``) moves vertices within 0.3 mean edge lengths of a plane onto
it, along the plane normal (``V`` of a retained vertex may differ from the
character's by that much; ``source`` still names it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

#: plane positions tried, as fractions of the bone length from the joint: > 0 away from
#: the region (into the outside bone), < 0 into the region bone; ties go to the earlier
OFFSETS = (0.0, 0.125, -0.125, 0.25, -0.25, 0.5, 0.75, 1.0)
#: vertices closer to a plane than this fraction of the mean edge length are snapped onto it
#: (no short ring edges or slivers at the cut: the ROI tets keep dihedrals of a few degrees)
SNAP = 0.3


@dataclass(frozen=True, eq=False)
class RegionSurface:
    """A closed region surface.

    V : (n, 3) float64 vertices; F : (k, 3) int64 outward triangles.
    W : (n, b) float64 skinning weights (rows sum to 1; new vertices interpolated
        along the cut edge).
    source : (n,) int64 index of the character vertex each vertex is, or -1 for
        vertices made by a cut.
    cap : (n,) bool, vertices on a cap (the cut rings included).
    """
    V: np.ndarray
    F: np.ndarray
    W: np.ndarray
    source: np.ndarray
    cap: np.ndarray


@dataclass(frozen=True)
class CutPlane:
    """Keep the side ``(x - origin) . normal >= 0``; ``outside`` (b,) bool marks
    the bones whose flesh the far side holds; ``bone``, ``joint``: for messages."""
    origin: np.ndarray
    normal: np.ndarray
    outside: np.ndarray
    bone: str
    joint: str


@dataclass
class _Surface:
    """Mutable working copy during cutting."""
    V: np.ndarray
    F: np.ndarray
    W: np.ndarray
    source: np.ndarray
    cap: np.ndarray


def subtree(parents: np.ndarray, root: int) -> np.ndarray:
    """(b,) bool: ``root`` and all its descendants."""
    parents = np.asarray(parents)
    inside = np.zeros(len(parents), bool)
    inside[root] = True
    changed = True  # grow down the tree; no parent-before-child order is assumed
    while changed:
        grow = (parents >= 0) & ~inside & inside[np.maximum(parents, 0)]
        changed = bool(grow.any())
        inside |= grow
    return inside


def cut_planes(skeleton, region: np.ndarray) -> list[tuple]:
    """Cut axes where the region bones meet outside bones.

    Returns a list of ``(joint, span, normals, outside, bone, other)``: planes
    through ``joint + a * span`` (``a`` in ``OFFSETS``) with a unit normal from
    ``normals`` (k, 3), each pointing into the region: across the outside bone
    and across the region bone (a clavicle leaves the spine sideways, so a plane
    across the spine there would slice the chest; a foot leaves the shin forward,
    so a plane across the foot would keep the heel). ``span`` runs along the
    outside child (or, for a cut below a region bone, from its head toward its
    parent, the bone's length); ``outside`` (b,) marks the bones beyond the cut.
    """
    parents = np.asarray(skeleton.parents)
    heads = np.asarray(skeleton.heads, np.float64)
    tails = np.asarray(skeleton.tails, np.float64)
    names = list(skeleton.names)
    unit = lambda v: v / np.linalg.norm(v) if np.linalg.norm(v) > 0 else None  # noqa: E731

    def normals(*cands):
        out = []
        for n in cands:
            if n is not None and all(abs(n @ m) < np.cos(np.radians(15)) for m in out):
                out.append(n)
        return np.array(out)

    out = []
    for b in np.flatnonzero(region):
        for c in np.flatnonzero(parents == b):
            if region[c]:
                continue
            d = tails[c] - heads[c]
            if np.linalg.norm(d) == 0:
                d = heads[c] - heads[b]
            outside = subtree(parents, c) & ~region
            nb = unit(tails[b] - heads[b])
            out.append((heads[c], d, normals(-unit(d), None if nb is None else -nb), outside, names[b], names[c]))
        p = parents[b]
        if p >= 0 and not region[p]:
            d = tails[b] - heads[b]
            outside = ~subtree(parents, b) & ~region
            out.append((heads[b], -d, normals(unit(d), unit(tails[p] - heads[p])), outside, names[b], names[p]))
    return out


def _unique_edges(E: np.ndarray, n: int) -> np.ndarray:
    """Unique rows of sorted vertex pairs ``E (e, 2)`` (1-D keys: much faster than axis=0)."""
    key = np.unique(E[:, 0] * n + E[:, 1])
    return np.column_stack([key // n, key % n])


def _edge_lookup(E: np.ndarray, n: int) -> sp.csr_matrix:
    """Sparse (n, n) map from a sorted vertex pair to 1 + its row in ``E``."""
    return sp.csr_matrix((np.arange(1, len(E) + 1), (E[:, 0], E[:, 1])), shape=(n, n))


def split(s: _Surface, origin, normal, h: float) -> tuple[_Surface, np.ndarray]:
    """Split every triangle crossing the plane; returns the new surface and the
    signed distances of its vertices (exactly 0 on the plane)."""
    V = s.V.copy()
    d = (V - origin) @ normal
    near = np.abs(d) < SNAP * h
    V[near] -= d[near, None] * normal        # snap: no sliver triangles at the cut
    d[near] = 0.0
    sg = np.sign(d).astype(np.int64)
    F = s.F
    E = np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    E = E[sg[E[:, 0]] * sg[E[:, 1]] < 0]
    E = _unique_edges(E, len(V))
    n = len(V)
    t = (d[E[:, 0]] / (d[E[:, 0]] - d[E[:, 1]]))[:, None]
    Vn = np.vstack([V, (1 - t) * V[E[:, 0]] + t * V[E[:, 1]]])
    Vn[n:] -= ((Vn[n:] - origin) @ normal)[:, None] * normal
    W = np.vstack([s.W, (1 - t) * s.W[E[:, 0]] + t * s.W[E[:, 1]]])
    lookup = _edge_lookup(E, n)

    def mid(a, b):
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return n + np.asarray(lookup[lo, hi]).ravel() - 1

    S = sg[F]
    cross = S[:, [0, 1, 2]] * S[:, [1, 2, 0]] < 0          # edge (k, k+1) crosses
    nc = cross.sum(axis=1)
    faces = [F[nc == 0]]
    # one crossing edge: the opposite vertex is on the plane -> two triangles
    one = np.flatnonzero(nc == 1)
    if len(one):
        k = np.argmax(cross[one], axis=1)                    # crossing edge (k, k+1)
        r = (k[:, None] + np.array([2, 0, 1])) % 3           # rotate: plane vertex first
        T = F[one[:, None], r]
        m = mid(T[:, 1], T[:, 2])
        faces += [np.column_stack([T[:, 0], T[:, 1], m]), np.column_stack([T[:, 0], m, T[:, 2]])]
    # two crossing edges: the vertex shared by them is alone on its side -> three triangles
    two = np.flatnonzero(nc == 2)
    if len(two):
        c2 = cross[two]
        # vertex k is alone iff edges (k-1, k) and (k, k+1) both cross
        alone = c2[:, [2, 0, 1]] & c2
        lone = np.argmax(alone, axis=1)
        r = (lone[:, None] + np.arange(3)) % 3
        T = F[two[:, None], r]
        mab, mac = mid(T[:, 0], T[:, 1]), mid(T[:, 0], T[:, 2])
        faces += [np.column_stack([T[:, 0], mab, mac]), np.column_stack([mab, T[:, 1], T[:, 2]]),
                  np.column_stack([mab, T[:, 2], mac])]
    ne = len(E)
    out = _Surface(Vn, np.vstack(faces), W, np.r_[s.source, np.full(ne, -1)], np.r_[s.cap, np.zeros(ne, bool)])
    return out, np.r_[d, np.zeros(ne)]


def face_components(F: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(k,) component label of each face in ``mask`` (edge-connected through
    masked faces only), -1 elsewhere."""
    idx = np.flatnonzero(mask)
    lab = np.full(len(F), -1)
    if len(idx) == 0:
        return lab
    Fm = F[idx]
    E = np.sort(Fm[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    fid = np.repeat(np.arange(len(idx)), 3)
    _, inv = np.unique(E[:, 0] * (int(F.max()) + 1) + E[:, 1], return_inverse=True)
    inc = sp.csr_matrix((np.ones(len(fid)), (fid, inv.ravel())))
    adj = inc @ inc.T
    _, labels = connected_components(adj, directed=False)
    lab[idx] = labels
    return lab


def _cut(s: _Surface, plane: CutPlane, in_region: np.ndarray, h: float,
         cap: bool = True) -> tuple[_Surface, np.ndarray, np.ndarray]:
    """Split at ``plane``, drop the far pieces that hold more outside-bone than
    region weight, cap the holes (if ``cap``). Returns the surface, which of its
    vertices are region vertices (carried along) and which lie on the plane."""
    t, d = split(s, plane.origin, plane.normal, h)
    centroid_d = d[t.F].sum(axis=1)
    lab = face_components(t.F, centroid_d < 0)
    w_out = t.W[:, plane.outside].sum(axis=1)
    # far pieces: drop those holding more weight on the outside bones than on all others
    far = lab >= 0
    pairs = np.unique(np.repeat(lab[far], 3) * len(t.V) + t.F[far].ravel())   # (piece, vertex) once
    piece, vert = pairs // len(t.V), pairs % len(t.V)
    out_w = np.bincount(piece, weights=w_out[vert], minlength=lab.max() + 1)
    all_w = np.bincount(piece, minlength=lab.max() + 1)
    dropped = np.flatnonzero(out_w > all_w - out_w)
    if len(dropped) == 0:
        return s, in_region, np.zeros(len(s.V), bool)
    t.F = t.F[~np.isin(lab, dropped)]
    on_plane = d == 0
    if cap:
        t = _capped(t, plane, h)
        on_plane = np.r_[on_plane, np.ones(len(t.V) - len(on_plane), bool)]
    return t, np.r_[in_region, np.zeros(len(t.V) - len(in_region), bool)], on_plane


def _cap_lattice(poly, h: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Quality triangulation of a cap polygon: its ring vertices plus a hexagonal
    lattice of interior points spaced like the mesh (``h``, at least the ring's
    mean edge length), Delaunay, kept inside.

    Ear clipping alone makes long slivers across a cap, and ``-Y`` forbids TetGen
    to split them: near-zero dihedral angles. Ring points collinear with their
    neighbours (a cut through existing vertices) are left out of the Delaunay
    step and put back by splitting the boundary triangle they lie on.

    Returns ``(ring (r, 2), interior points (p, 2), triangles (t, 3))`` with the
    triangles indexing ``[ring; points]``, or None when the triangulation does
    not conform to the ring (the caller then falls back to ear clipping).
    """
    import shapely
    from scipy.spatial import Delaunay
    loops = [np.asarray(poly.exterior.coords)[:-1]] + [np.asarray(r.coords)[:-1] for r in poly.interiors]
    ring = np.vstack(loops)
    start = np.cumsum([0] + [len(lp) for lp in loops])
    nxt = np.concatenate([np.roll(np.arange(a, b), -1) for a, b in zip(start[:-1], start[1:])])
    prv = np.concatenate([np.roll(np.arange(a, b), 1) for a, b in zip(start[:-1], start[1:])])
    h = max(h, float(np.linalg.norm(ring[nxt] - ring, axis=1).mean()))
    u, v = ring - ring[prv], ring[nxt] - ring
    sin = np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    straight = sin < 1e-6
    x0, y0, x1, y1 = poly.bounds
    gx, gy = np.meshgrid(np.arange(x0, x1 + h, h), np.arange(y0, y1 + h, h * np.sqrt(3) / 2))
    gx = gx + (np.arange(gx.shape[0]) % 2)[:, None] * h / 2
    inner = poly.buffer(-0.7 * h)
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    pts = pts[shapely.contains_xy(inner, pts[:, 0], pts[:, 1])] if not inner.is_empty else pts[:0]
    kept = np.flatnonzero(~straight)
    allp = np.vstack([ring, pts])
    use = np.r_[kept, len(ring) + np.arange(len(pts))]
    if len(kept) < 3:
        return None
    tri = use[Delaunay(allp[use]).simplices]
    c = allp[tri].mean(axis=1)
    tri = tri[shapely.contains_xy(poly, c[:, 0], c[:, 1])]
    if len(tri) == 0:
        return None
    # put each run of straight ring points back into the triangle on its boundary edge
    nk = np.full(len(ring), -1)                   # next kept vertex along the ring
    for i in kept:
        j = nxt[i]
        while straight[j]:
            j = nxt[j]
        nk[i] = j
    E = np.sort(tri[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = {tuple(e): k // 3 for k, e in enumerate(E)}
    drop, extra = [], []
    for a in kept:
        if not straight[nxt[a]]:
            continue
        b = nk[a]
        k = owner.get((min(a, b), max(a, b)))
        if k is None:
            return None
        x = next(w for w in tri[k] if w != a and w != b)
        chain = [a]
        j = nxt[a]
        while j != b:
            chain.append(j)
            j = nxt[j]
        chain.append(b)
        drop.append(k)
        extra += [[chain[m], chain[m + 1], x] for m in range(len(chain) - 1)]
    if drop:
        tri = np.vstack([np.delete(tri, drop, axis=0), np.asarray(extra)])
    a = allp[tri]
    e1, e2 = a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    if not np.isclose(area.sum(), poly.area, rtol=1e-9, atol=0) or area.min() <= 1e-9 * h * h:
        return None
    # conforming: every ring edge is a triangle edge used once, every other edge twice
    E = np.sort(tri[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    u, cnt = np.unique(E, axis=0, return_counts=True)
    ring_e = np.sort(np.column_stack([np.arange(len(ring)), nxt]), axis=1)
    if np.any(cnt > 2) or (cnt == 1).sum() != len(ring) or \
            not np.array_equal(np.unique(ring_e, axis=0), u[cnt == 1]):
        return None
    return ring, pts, tri


def _capped(s: _Surface, plane: CutPlane, h: float) -> _Surface:
    """Close the open loops on ``plane`` with flat triangulated caps (outward = -normal).
    Interior cap points get ring weights by inverse squared distance."""
    from scipy.spatial import cKDTree
    from trimesh import geometry
    from trimesh import transformations as tf
    from trimesh.creation import triangulate_polygon
    from trimesh.path.polygons import edges_to_polygons
    E = np.sort(s.F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key, counts = np.unique(E[:, 0] * len(s.V) + E[:, 1], return_counts=True)
    open_e = np.column_stack([key[counts == 1] // len(s.V), key[counts == 1] % len(s.V)])
    if len(open_e) == 0:
        return s
    to_2d = geometry.plane_transform(origin=plane.origin, normal=-plane.normal)
    to_3d = np.linalg.inv(to_2d)
    P2 = tf.transform_points(s.V, to_2d)[:, :2]
    ring = np.unique(open_e)
    tree = cKDTree(P2[ring])
    tol = 1e-9 * max(1.0, float(np.abs(P2[ring]).max()))
    V, W, F = [s.V], [s.W], [s.F]
    n = len(s.V)
    for poly in edges_to_polygons(open_e, P2):
        lat = _cap_lattice(poly, h)
        if lat is None:
            vn, fn = triangulate_polygon(poly, engine="earcut", force_vertices=True)
            dist, j = tree.query(np.asarray(vn)[:, :2])
            if dist.max() > tol:
                raise ValueError(f"capping the cut at {plane.joint} inserted vertices; "
                                 "try another region threshold")
            f = ring[j][fn]
        else:
            coords, pts, tri = lat
            dist, j = tree.query(coords)
            if dist.max() > tol:
                raise ValueError(f"capping the cut at {plane.joint} lost the cut ring; "
                                 "try another region threshold")
            idx = ring[j]
            X3 = tf.transform_points(np.column_stack([pts, np.zeros(len(pts))]), to_3d)
            d2 = ((pts[:, None, :] - coords[None]) ** 2).sum(axis=2) + 1e-30
            w = 1.0 / d2                           # inverse squared distance to the ring vertices
            Wp = (w @ s.W[idx]) / w.sum(axis=1, keepdims=True)
            f = np.r_[idx, n + np.arange(len(pts))][tri]
            V.append(X3)
            W.append(Wp)
            n += len(pts)
        f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
        Vall = np.vstack(V)
        nrm = np.cross(Vall[f[:, 1]] - Vall[f[:, 0]], Vall[f[:, 2]] - Vall[f[:, 0]]) @ plane.normal
        f[nrm > 0] = f[nrm > 0][:, [0, 2, 1]]              # cap faces point away from the region
        F.append(f)
    added = n - len(s.V)
    cap = np.r_[s.cap, np.ones(added, bool)]
    cap[ring] = True
    return _Surface(np.vstack(V), np.vstack(F), np.vstack(W), np.r_[s.source, np.full(added, -1)], cap)


def _compact(s: _Surface) -> _Surface:
    used = np.unique(s.F)
    remap = np.full(len(s.V), -1)
    remap[used] = np.arange(len(used))
    return _Surface(s.V[used], remap[s.F], s.W[used], s.source[used], s.cap[used])


def _largest_region_component(s: _Surface, region: np.ndarray) -> _Surface:
    lab = face_components(s.F, np.ones(len(s.F), bool))
    score = np.bincount(lab, weights=region[s.F].sum(axis=1), minlength=lab.max() + 1)
    s.F = s.F[lab == np.argmax(score)]
    return s


def region_surface(character, bones: tuple[str, ...] = (), threshold: float = 0.5) -> RegionSurface:
    """Cut the region of ``bones`` out of the character's surface and cap it.

    Parameters
    ----------
    character : has ``V (n, 3)``, ``F (k, 3)``, ``W (n, b)`` and a ``skeleton``
        (``names``, ``parents``, ``heads``, ``tails``).
    bones : region bone names; empty = the whole surface, uncut.
    threshold : a vertex is in the region if its summed weight on ``bones`` is >= this.

    Returns
    -------
    RegionSurface, closed (watertight) and outward oriented.
    """
    import trimesh
    from tetmesh.bones import bone_indices
    sk = character.skeleton
    V = np.asarray(character.V, np.float64)
    F = np.asarray(character.F, np.int64)
    W = np.asarray(character.W, np.float64)
    if len(bones) == 0:
        return RegionSurface(V.copy(), F.copy(), W.copy(), np.arange(len(V)), np.zeros(len(V), bool))
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold={threshold} must be in (0, 1]")
    region = np.zeros(len(sk.names), bool)
    region[bone_indices(sk.names, bones)] = True
    in_region = W[:, region].sum(axis=1) >= threshold
    if not in_region.any():
        raise ValueError(f"no vertex has weight >= {threshold} on bones {list(bones)}; "
                         "lower [region] threshold or name other bones")
    h = float(np.linalg.norm(V[F[:, 0]] - V[F[:, 1]], axis=1).mean())
    s = _Surface(V, F, W, np.arange(len(V)), np.zeros(len(V), bool))
    for joint, span, normals, outside, bone, other in cut_planes(sk, region):
        best = None
        for normal, a in ((n, a) for n in normals for a in OFFSETS):  # score uncapped, cap the best
            plane = CutPlane(joint + a * span, normal, outside, bone, other)
            t, reg, on_plane = _cut(_Surface(s.V, s.F, s.W, s.source, s.cap), plane, in_region, h, cap=False)
            # what survives is the piece holding most region vertices (as at the end)
            lab = face_components(t.F, np.ones(len(t.F), bool))
            score = np.bincount(lab, weights=reg[t.F].sum(axis=1), minlength=lab.max() + 1)
            kept = np.zeros(len(t.V), bool)
            kept[t.F[lab == np.argmax(score)]] = True
            lost = int((in_region & ~kept[:len(in_region)]).sum())
            stray = int((kept & ~on_plane & (t.W[:, outside].sum(axis=1) >= threshold)).sum())
            if best is None or lost + stray < best[0]:
                best = (lost + stray, plane)
            if best[0] == 0:
                break
        s, in_region, _ = _cut(s, best[1], in_region, h)
    s = _compact(_largest_region_component(s, in_region))
    m = trimesh.Trimesh(s.V, s.F, process=False)
    if not m.is_watertight or not m.is_winding_consistent:
        raise ValueError(f"the region cut for bones {list(bones)} is not closed; "
                         "the planes cross each other inside the region: change [region] bones")
    if m.volume < 0:
        s.F = s.F[:, [0, 2, 1]]
    W = s.W / s.W.sum(axis=1, keepdims=True)
    return RegionSurface(s.V, s.F, W, s.source.astype(np.int64), s.cap)
