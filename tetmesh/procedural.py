"""Procedural characters for fast scenes: ``bar`` (an elbow) and ``blob`` (jiggle).

Both are closed, outward, watertight triangle surfaces with a two-bone
skeleton, smooth skinning weights and a UV layout in the unit square, built
in metres along +x.
"""
from __future__ import annotations

import numpy as np

from tetmesh.character import Character
from tetmesh.rig import Skeleton, bone_frames

_DEG = np.pi / 180.0


def smoothstep(s) -> np.ndarray:
    """C¹ ramp 3s² − 2s³ of s clipped to [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _check(length, radius, resolution):
    if not (np.isfinite(length) and length > 0):
        raise ValueError(f"length must be a finite number > 0 (m), got {length}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite number > 0 (m), got {radius}")
    if int(resolution) != resolution or resolution < 6:
        raise ValueError(f"resolution must be an integer >= 6 (vertices around), got {resolution}")


def _zipper(a_idx, a_ang, b_idx, b_ang):
    """Triangles joining two closed rings (angles increasing from 0, ring b after a).

    Walks both rings by angle, always advancing the one whose next vertex
    comes first: a strip of well-shaped triangles even when the counts
    differ. Returns triangles (t, 3) and their corners' unwrapped angles
    (t, 3) in [0, 2π] (the UV seam is at angle 0 = 2π).
    """
    na, nb = len(a_idx), len(b_idx)
    A, B = np.r_[a_ang, 2 * np.pi], np.r_[b_ang, 2 * np.pi]
    i = j = 0
    tris, angs = [], []
    while i < na or j < nb:
        if j >= nb or (i < na and A[i + 1] <= B[j + 1]):
            tris.append((a_idx[i], a_idx[(i + 1) % na], b_idx[j % nb]))
            angs.append((A[i], A[i + 1], B[j]))
            i += 1
        else:
            tris.append((a_idx[i % na], b_idx[(j + 1) % nb], b_idx[j]))
            angs.append((A[i], B[j + 1], B[j]))
            j += 1
    return np.array(tris, dtype=np.int64), np.array(angs)


def _lathe(px, pr, n_max, r_max):
    """A closed surface of revolution about the x axis, with UVs.

    The profile (px, pr) runs from one pole (pr = 0) to the other, x
    increasing along its arclength; interior samples become rings of
    max(6, round(n_max · r / r_max)) vertices starting at angle 0. Rings after
    rings along the profile, so every triangle is outward (normal
    e_θ × profile tangent). UVs: u = angle / 2π (seam at 0 = 1), v = profile
    arclength fraction; pole corners take the mean u of their face.

    Returns V (n, 3), F (k, 3), uv (u, 2), face_uv (k, 3).
    """
    s = np.r_[0.0, np.cumsum(np.hypot(np.diff(px), np.diff(pr)))]
    v_of = s / s[-1]
    rings, verts = [], [np.array([[px[0], 0.0, 0.0]])]
    nxt = 1
    for x, r in zip(px[1:-1], pr[1:-1]):
        cnt = max(6, int(round(n_max * r / r_max)))
        ang = 2 * np.pi * np.arange(cnt) / cnt
        rings.append((np.arange(nxt, nxt + cnt), ang))
        verts.append(np.c_[np.full(cnt, x), r * np.cos(ang), r * np.sin(ang)])
        nxt += cnt
    last = nxt
    verts.append(np.array([[px[-1], 0.0, 0.0]]))
    V = np.vstack(verts)
    ring_v = np.empty(len(V))
    ring_v[0], ring_v[last] = v_of[0], v_of[-1]
    for (idx, _), vv in zip(rings, v_of[1:-1]):
        ring_v[idx] = vv
    tris, angs = [], []
    idx0, ang0 = rings[0]
    A0 = np.r_[ang0, 2 * np.pi]
    tris.append(np.c_[np.zeros(len(idx0), np.int64), np.roll(idx0, -1), idx0])
    angs.append(np.c_[np.full(len(idx0), np.nan), A0[1:], A0[:-1]])
    for (ia, aa), (ib, ab) in zip(rings[:-1], rings[1:]):
        t, g = _zipper(ia, aa, ib, ab)
        tris.append(t)
        angs.append(g)
    idx1, ang1 = rings[-1]
    A1 = np.r_[ang1, 2 * np.pi]
    tris.append(np.c_[idx1, np.roll(idx1, -1), np.full(len(idx1), last)])
    angs.append(np.c_[A1[:-1], A1[1:], np.full(len(idx1), np.nan)])
    F, ang = np.vstack(tris), np.vstack(angs)
    pole = np.isnan(ang)
    ang = np.where(pole, np.nanmean(ang, axis=1, keepdims=True), ang)
    corner_uv = np.stack([ang / (2 * np.pi), ring_v[F]], -1).reshape(-1, 2)
    key = np.c_[F.reshape(-1), np.round(corner_uv[:, 0] * 1e12)]
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return V, F, corner_uv[first], inv.reshape(-1, 3).astype(np.int64)


def _signed_volume(V, F) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _skeleton(names, heads, tails, limits) -> Skeleton:
    heads, tails = np.asarray(heads, float), np.asarray(tails, float)
    return Skeleton(names=tuple(names), parents=np.array([-1, 0]), heads=heads, tails=tails,
                    frames=bone_frames(heads, tails, np.zeros(2)),
                    limits=np.asarray(limits, float) * _DEG)


# Root bones are the global motion (wide); the moving bone bends and twists.
_ROOT_LIMITS = ((-180, 180), (-180, 180), (-180, 180))
_ELBOW_LIMITS = ((-120, 120), (-90, 90), (-120, 120))
_BLOB_LIMITS = ((-45, 45), (-45, 45), (-45, 45))


def bar(length: float = 0.4, radius: float = 0.05, resolution: int = 24) -> Character:
    """A capped cylinder along +x bending at its middle: the fast elbow scene.

    Parameters
    ----------
    length, radius : metres; the cylinder spans x ∈ [0, length].
    resolution : vertices around; rings along x are spaced ≈ 2πr/resolution.

    Returns
    -------
    Character "bar": bones ``upper`` (root, x ∈ [0, L/2]) and ``lower``
    (child, x ∈ [L/2, L]); weights blend across the joint with a C¹
    smoothstep over x ∈ L/2 ± radius. The caps are concentric rings, so the
    whole surface is one surface of revolution with cylindrical UVs
    (u = angle/2π, v = profile arclength fraction: caps then side).
    """
    _check(length, radius, resolution)
    n = int(resolution)
    h = 2 * np.pi * radius / n                 # edge length around: rings are spaced alike
    m = max(1, int(np.ceil(radius / h)))       # cap rings
    nx = max(2, int(np.ceil(length / h)))
    cap = radius * np.arange(m + 1) / m
    xs = np.linspace(0.0, length, nx + 1)
    px = np.r_[np.zeros(m), xs, np.full(m, length)]
    pr = np.r_[cap[:-1], np.full(nx + 1, radius), cap[::-1][1:]]
    V, F, uv, face_uv = _lathe(px, pr, n, radius)
    w_lower = smoothstep((V[:, 0] - (0.5 * length - radius)) / (2 * radius))
    W = np.c_[1.0 - w_lower, w_lower]
    mid = 0.5 * length
    skel = _skeleton(("upper", "lower"), [[0, 0, 0], [mid, 0, 0]], [[mid, 0, 0], [length, 0, 0]],
                     (_ROOT_LIMITS, _ELBOW_LIMITS))
    return Character(name="bar", V=V, F=F, W=W, skeleton=skel, uv=uv, face_uv=face_uv)


def blob(length: float = 0.3, radius: float = 0.08, resolution: int = 24) -> Character:
    """A soft ellipsoidal mass on a bone that a root bone carries: the jiggle scene.

    Parameters
    ----------
    length : metres, the ellipsoid's extent along x (semi-axis length/2).
    radius : metres, its semi-axes along y and z.
    resolution : vertices around the equator; rings are equally spaced in
        profile arclength with the same edge length, down to 6-vertex rings
        at the poles.

    Returns
    -------
    Character "blob": bones ``root`` (x ∈ [−0.45, −0.2]·L, the handle the
    motion drives) and ``mass`` (child, x ∈ [−0.2, 0.4]·L); weights blend from
    root to mass over x ∈ −0.2L ± radius/2; UVs u = angle/2π about x,
    v = profile arclength fraction.
    """
    _check(length, radius, resolution)
    n = int(resolution)
    a_x = 0.5 * length
    phi = np.linspace(np.pi, 0.0, 4001)        # ellipse x = a cos φ, r = R sin φ, x increasing
    ex, er = a_x * np.cos(phi), radius * np.sin(phi)
    arc = np.r_[0.0, np.cumsum(np.hypot(np.diff(ex), np.diff(er)))]
    k = max(4, int(round(arc[-1] / (2 * np.pi * radius / n))))
    at = np.linspace(0.0, arc[-1], k + 1)      # rings equally spaced in arclength
    px, pr = np.interp(at, arc, ex), np.interp(at, arc, er)
    pr[0] = pr[-1] = 0.0
    V, F, uv, face_uv = _lathe(px, pr, n, radius)
    j = -0.2 * length
    w_mass = smoothstep((V[:, 0] - (j - 0.5 * radius)) / radius)
    W = np.c_[1.0 - w_mass, w_mass]
    skel = _skeleton(("root", "mass"), [[-0.45 * length, 0, 0], [j, 0, 0]],
                     [[j, 0, 0], [0.4 * length, 0, 0]], (_ROOT_LIMITS, _BLOB_LIMITS))
    return Character(name="blob", V=V, F=F, W=W, skeleton=skel, uv=uv, face_uv=face_uv)


def from_scene(spec) -> Character:
    """The character a ``tetmesh.scene.CharacterSpec`` names (procedural shape, anny rig or glTF file)."""
    if spec.source == "procedural":
        make = {"bar": bar, "blob": blob}.get(spec.shape)
        if make is None:
            raise ValueError(f"unknown procedural shape {spec.shape!r}: choose 'bar' or 'blob'")
        return make(length=spec.length, radius=spec.radius, resolution=spec.resolution)
    if spec.source == "anny":
        from tetmesh.character import load_anny
        return load_anny(spec.rig)
    if spec.source == "gltf":
        from tetmesh.gltf import read_gltf
        return read_gltf(spec.path)
    raise ValueError(f"unknown character source {spec.source!r}: choose 'procedural', 'anny' or 'gltf'")
