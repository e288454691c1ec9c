"""Bone proxies: capsules along bone segments, sized by the local flesh thickness.

Each bone segment is split into ``pieces`` sub-segments; a piece's radius is
``radius_scale`` x the smallest distance from the piece to the surface, so the
proxy tapers with the limb and stays inside the flesh (``radius_scale < 1``).
Pieces outside the surface (a bone poking out of a region cut) are dropped.
Interior nodes inside a capsule are pinned to its bone; with a core depth, so are the
interior nodes deeper than it below the flesh surface (``core_nodes``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tetmesh.mesh import TetMesh


@dataclass(frozen=True, eq=False)
class Capsules:
    """c capsules: ``bone (c,) int64`` rig bone index, segment ``a, b (c, 3)``,
    ``radius (c,)``."""
    bone: np.ndarray
    a: np.ndarray
    b: np.ndarray
    radius: np.ndarray


def bone_indices(names, bones) -> np.ndarray:
    """(j,) int64 indices of ``bones`` (names or ints; None/empty = all) in ``names``."""
    names = list(names)
    if bones is None or len(bones) == 0:
        return np.arange(len(names), dtype=np.int64)
    idx = []
    for b in bones:
        if isinstance(b, (int, np.integer)):
            if not 0 <= b < len(names):
                raise ValueError(f"bone index {b} outside [0, {len(names)})")
            idx.append(int(b))
        elif b in names:
            idx.append(names.index(b))
        else:
            raise ValueError(f"bone '{b}' is not in the rig; known bones: {', '.join(names)}")
    return np.asarray(idx, dtype=np.int64)


def segment_distances(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, c) distances from points ``P (n, 3)`` to segments ``a, b (c, 3)``."""
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    t = np.einsum("nij,ij->ni", P[:, None, :] - a[None], d) / np.where(dd > 0, dd, 1.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a[None] + t[..., None] * d[None]
    return np.linalg.norm(P[:, None, :] - closest, axis=2)


def capsules(skeleton, V, F, bones=None, radius_scale: float = 0.4, pieces: int = 4,
             samples: int = 4) -> Capsules:
    """Capsule proxies of ``bones`` inside the closed surface ``(V, F)``.

    Parameters
    ----------
    skeleton : has ``names`` (b,), ``heads`` (b, 3), ``tails`` (b, 3).
    V : (n, 3) float surface vertices (a mesh's first nodes or a region surface).
    F : (k, 3) int surface faces.
    bones : bone names or indices (None/empty = every bone).
    radius_scale : fraction (0, 1) of the local flesh thickness.
    pieces : capsules per bone; samples : distance samples per piece.

    Returns
    -------
    Capsules; bones entirely outside the surface get none.
    """
    import trimesh
    if not 0.0 < radius_scale < 1.0:
        raise ValueError(f"radius_scale={radius_scale} must be in (0, 1) so capsules stay in the flesh")
    idx = bone_indices(skeleton.names, bones)
    heads = np.asarray(skeleton.heads, np.float64)[idx]
    tails = np.asarray(skeleton.tails, np.float64)[idx]
    s = np.linspace(0.0, 1.0, pieces + 1)
    A = heads[:, None] + s[None, :-1, None] * (tails - heads)[:, None]       # (j, pieces, 3)
    B = heads[:, None] + s[None, 1:, None] * (tails - heads)[:, None]
    u = np.linspace(0.0, 1.0, samples)
    S = A[:, :, None] + u[None, None, :, None] * (B - A)[:, :, None]         # (j, pieces, samples, 3)
    mesh = trimesh.Trimesh(np.asarray(V, np.float64), np.asarray(F, np.int64), process=False)
    sd = trimesh.proximity.signed_distance(mesh, S.reshape(-1, 3)).reshape(S.shape[:3])  # > 0 inside
    inside = sd > 0
    thick = np.where(inside, sd, np.inf).min(axis=2)                       # (j, pieces)
    keep = np.isfinite(thick)
    bone = np.broadcast_to(idx[:, None], keep.shape)[keep]
    return Capsules(bone.astype(np.int64), A[keep], B[keep], radius_scale * thick[keep])


def pinned_nodes(mesh: TetMesh, caps: Capsules, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Interior nodes inside any capsule, and the bone each is pinned to.

    Returns
    -------
    nodes : (p,) int64 node indices (all >= ``mesh.n_surface``), sorted.
    bone : (p,) int64 rig bone index of the capsule the node is deepest in
        (smallest distance / radius).
    """
    nodes, bone = [], []
    if len(caps.bone) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    for lo in range(mesh.n_surface, mesh.n_nodes, chunk):
        P = mesh.X[lo:lo + chunk]
        rel = segment_distances(P, caps.a, caps.b) / caps.radius[None]
        best = rel.argmin(axis=1)
        hit = rel[np.arange(len(P)), best] < 1.0
        nodes.append(lo + np.flatnonzero(hit))
        bone.append(caps.bone[best[hit]])
    return np.concatenate(nodes).astype(np.int64), np.concatenate(bone).astype(np.int64)


def core_nodes(mesh: TetMesh, flesh_faces: np.ndarray, depth: float) -> np.ndarray:
    """(q,) int64 interior nodes farther than ``depth`` (m) from the flesh surface, sorted.

    ``flesh_faces`` (k, 3): the surface triangles that are flesh (a region's caps left out,
    so a node beside a cut is as deep as the flesh over it says, not as near as the cut)."""
    import trimesh
    if not (np.isfinite(depth) and depth > 0):
        raise ValueError(f"core depth {depth} must be > 0 m")
    F = np.asarray(flesh_faces, np.int64).reshape(-1, 3)
    if len(F) == 0:
        raise ValueError("no flesh faces: every surface triangle is a cap")
    flesh = trimesh.Trimesh(mesh.X[:mesh.n_surface], F, process=False)
    _, dist, _ = trimesh.proximity.closest_point(flesh, mesh.X[mesh.n_surface:])
    return (mesh.n_surface + np.flatnonzero(dist > depth)).astype(np.int64)
