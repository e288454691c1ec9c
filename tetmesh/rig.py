"""Skeleton and forward kinematics (paper §3.1: poses θ drive the skin).

A pose ``theta (P, b, 3)`` holds, for each of ``b`` bones, Euler XYZ angles in
radians expressed in the bone's rest frame, as in Blender's pose mode with
rotation mode ``XYZ``: the local rotation is ``Rz(θz) Ry(θy) Rx(θx)`` (X
applied first). The bone rest frame ``B`` has its columns ``x, y, z`` with
``y`` along head → tail and ``x``/``z`` set by the bone roll (Blender
convention). The world rotation about the joint is ``B Rxyz(θ) Bᵀ`` and the
skinning transform of a bone is

    G_j = G_parent(j) · T(h_j) · B_j Rxyz(θ_j) B_jᵀ · T(−h_j),

which maps rest world positions to posed world positions (identity at θ = 0).
"""
from __future__ import annotations

import difflib
import re
from dataclasses import dataclass

import numpy as np


def readonly(a, dtype) -> np.ndarray:
    """A C-contiguous, write-protected copy of ``a`` as ``dtype`` (frozen dataclass fields)."""
    a = np.array(a, dtype=dtype, copy=True, order="C")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A bone hierarchy at rest.

    Attributes
    ----------
    names : tuple of b str, parents before children (topological order).
    parents : (b,) int64, parent index of each bone, -1 for roots.
    heads, tails : (b, 3) float64 rest joint positions (world, metres).
    frames : (b, 3, 3) float64 rest bone frames, columns x, y, z; y along
        head → tail, roll about y (Blender convention).
    limits : (b, 3, 2) float64 radians, [lo, hi] bounds of each Euler XYZ
        angle in the bone frame (see ``default_limits``).
    """
    names: tuple
    parents: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    frames: np.ndarray
    limits: np.ndarray

    def __post_init__(self):
        names = tuple(str(n) for n in self.names)
        b = len(names)
        if b == 0:
            raise ValueError("Skeleton needs at least one bone")
        if len(set(names)) != b:
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"Skeleton bone names must be unique; duplicated: {dup}")
        fields = {"parents": ((b,), np.int64), "heads": ((b, 3), np.float64),
                  "tails": ((b, 3), np.float64), "frames": ((b, 3, 3), np.float64),
                  "limits": ((b, 3, 2), np.float64)}
        object.__setattr__(self, "names", names)
        for key, (shape, dtype) in fields.items():
            a = np.asarray(getattr(self, key))
            if a.shape != shape:
                raise ValueError(f"Skeleton.{key} must have shape {shape} for {b} bones, got {a.shape}")
            object.__setattr__(self, key, readonly(a, dtype))
        p = self.parents
        if np.any(p >= np.arange(b)) or np.any(p < -1):
            bad = int(np.flatnonzero((p >= np.arange(b)) | (p < -1))[0])
            raise ValueError(f"Skeleton bones must be in topological order (parent index < bone index, "
                             f"-1 for roots); bone {names[bad]!r} has parent {int(p[bad])}: reorder the bones")
        if not np.all(np.isfinite(self.heads)) or not np.all(np.isfinite(self.tails)):
            raise ValueError("Skeleton heads/tails must be finite")
        if np.any(self.limits[..., 0] > self.limits[..., 1]):
            raise ValueError("Skeleton.limits must satisfy lo <= hi for every bone and axis")

    @property
    def n_bones(self) -> int:
        return len(self.names)

    @property
    def lengths(self) -> np.ndarray:
        """(b,) float64 rest bone lengths |tail − head|."""
        return np.linalg.norm(self.tails - self.heads, axis=1)

    @property
    def roots(self) -> np.ndarray:
        """(r,) int64 indices of the root bones."""
        return np.flatnonzero(self.parents < 0)

    def index(self, name: str) -> int:
        """Index of bone ``name``; a ValueError lists the closest names."""
        try:
            return self.names.index(name)
        except ValueError:
            close = difflib.get_close_matches(str(name), self.names, n=5, cutoff=0.4)
            hint = f"close matches: {', '.join(close)}" if close else \
                f"bones: {', '.join(self.names[:12])}{' …' if self.n_bones > 12 else ''}"
            raise ValueError(f"unknown bone {name!r} ({hint})") from None

    def indices(self, names) -> np.ndarray:
        """(k,) int64 indices of the named bones (each checked as in ``index``)."""
        if isinstance(names, str):
            names = (names,)
        return np.array([self.index(n) for n in names], dtype=np.int64)

    def descendants(self, names) -> np.ndarray:
        """(k,) int64 sorted indices of the named bones and all their descendants."""
        keep = np.zeros(self.n_bones, dtype=bool)
        keep[self.indices(names)] = True
        for j in range(self.n_bones):  # topological order: a parent is decided first
            if self.parents[j] >= 0 and keep[self.parents[j]]:
                keep[j] = True
        return np.flatnonzero(keep)

    def depths(self) -> np.ndarray:
        """(b,) int64 number of ancestors of each bone (roots: 0)."""
        d = np.zeros(self.n_bones, dtype=np.int64)
        for j in range(self.n_bones):
            if self.parents[j] >= 0:
                d[j] = d[self.parents[j]] + 1
        return d


def bone_frames(heads, tails, rolls) -> np.ndarray:
    """Blender rest frames from head, tail and roll.

    The smallest rotation taking world +Y onto the bone direction, then the
    roll about the bone's own y (Blender ``vec_roll_to_mat3``; a bone pointing
    exactly along −Y uses diag(1, −1, −1), as the anny loader does).

    Parameters
    ----------
    heads, tails : (b, 3) float64
    rolls : (b,) float64 radians

    Returns
    -------
    (b, 3, 3) float64 frames, columns x, y, z.
    """
    heads, tails = np.asarray(heads, float), np.asarray(tails, float)
    rolls = np.asarray(rolls, float)
    v = tails - heads
    L = np.linalg.norm(v, axis=1)
    if np.any(L <= 1e-12):
        raise ValueError(f"bones {np.flatnonzero(L <= 1e-12).tolist()} have zero length (head == tail): "
                         "every bone needs a direction")
    y = v / L[:, None]
    ey = np.array([0.0, 1.0, 0.0])
    axis = np.cross(y, ey)          # rotating about -axis by angle maps ey -> y
    s = np.linalg.norm(axis, axis=1)
    c = y @ ey
    angle = np.arctan2(s, c)
    k = np.where(s[:, None] > 1e-12, axis / np.where(s > 1e-12, s, 1.0)[:, None], 0.0)
    R = rodrigues(-angle[:, None] * k)
    degenerate = (s <= 1e-12) & (c < 0)
    R[degenerate] = np.diag([1.0, -1.0, -1.0])
    cr, sr = np.cos(rolls), np.sin(rolls)
    Ry = np.zeros((len(rolls), 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = cr, sr, 1.0, -sr, cr
    return R @ Ry


def rodrigues(rotvec) -> np.ndarray:
    """(…, 3, 3) rotation matrices from (…, 3) rotation vectors (axis × angle)."""
    r = np.asarray(rotvec, float)
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    small = th < 1e-8
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th) / safe)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def euler_xyz(theta) -> np.ndarray:
    """(…, 3, 3) rotations ``Rz(θz) Ry(θy) Rx(θx)`` from (…, 3) Euler XYZ angles (radians)."""
    t = np.asarray(theta, float)
    c, s = np.cos(t), np.sin(t)
    cx, cy, cz = c[..., 0], c[..., 1], c[..., 2]
    sx, sy, sz = s[..., 0], s[..., 1], s[..., 2]
    R = np.empty(t.shape[:-1] + (3, 3))
    R[..., 0, 0] = cz * cy
    R[..., 0, 1] = cz * sy * sx - sz * cx
    R[..., 0, 2] = cz * sy * cx + sz * sx
    R[..., 1, 0] = sz * cy
    R[..., 1, 1] = sz * sy * sx + cz * cx
    R[..., 1, 2] = sz * sy * cx - cz * sx
    R[..., 2, 0] = -sy
    R[..., 2, 1] = cy * sx
    R[..., 2, 2] = cy * cx
    return R


def checked_theta(skel: Skeleton, theta) -> np.ndarray:
    """``theta`` as a (P, b, 3) float64 array; ValueError naming the fix otherwise."""
    t = np.asarray(theta, dtype=np.float64)
    b = skel.n_bones
    if t.ndim != 3 or t.shape[1:] != (b, 3):
        hint = " (a single pose: pass theta[None])" if t.shape == (b, 3) else ""
        raise ValueError(f"theta must be (P, {b}, 3) Euler XYZ radians per bone, got {t.shape}{hint}")
    if not np.all(np.isfinite(t)):
        p, j, _ = np.argwhere(~np.isfinite(t))[0]
        raise ValueError(f"theta has non-finite values (first: pose {p}, bone {skel.names[j]!r}); "
                         "replace NaN/inf angles before posing")
    return t


def local_rotations(skel: Skeleton, theta) -> np.ndarray:
    """World-axis rotation of each bone about its own joint.

    Parameters
    ----------
    skel : Skeleton
    theta : (P, b, 3) float64 Euler XYZ radians in each bone's rest frame.

    Returns
    -------
    (P, b, 3, 3) float64 ``R = B Rxyz(θ) Bᵀ``.
    """
    t = checked_theta(skel, theta)
    B = skel.frames[None]
    return B @ euler_xyz(t) @ np.swapaxes(B, -1, -2)


def forward_kinematics(skel: Skeleton, theta, root_translation=None) -> np.ndarray:
    """Skinning transforms ``G`` (world rest → world posed) of every bone.

    Parameters
    ----------
    skel : Skeleton
    theta : (P, b, 3) float64 Euler XYZ radians (see module docstring).
    root_translation : (P, 3) float64 or None, world translation applied to
        the root bones (and so to everything).

    Returns
    -------
    G : (P, b, 4, 4) float64, ``G_j = G_parent · T(h_j) R_j T(−h_j)``.
    """
    R = local_rotations(skel, theta)
    P, b = R.shape[:2]
    h = skel.heads
    L = np.zeros((P, b, 4, 4))
    L[..., :3, :3] = R
    L[..., :3, 3] = h[None] - np.einsum("pbij,bj->pbi", R, h)
    L[..., 3, 3] = 1.0
    if root_translation is not None:
        tr = np.asarray(root_translation, dtype=np.float64)
        if tr.shape != (P, 3):
            raise ValueError(f"root_translation must be (P, 3) = ({P}, 3) to match theta, got {tr.shape}")
        if not np.all(np.isfinite(tr)):
            raise ValueError("root_translation has non-finite values")
        for r in skel.roots:     # (a scalar index beside a slice would reorder the axes)
            L[:, r, :3, 3] += tr
    G = np.empty_like(L)
    # One batched product per depth level: vectorised over poses and over the
    # bones of a level (parents always sit on the level before).
    depth = skel.depths()
    for d in range(int(depth.max()) + 1):
        level = np.flatnonzero(depth == d)
        if d == 0:
            G[:, level] = L[:, level]
        else:
            G[:, level] = G[:, skel.parents[level]] @ L[:, level]
    return G


def rest_pose(skel: Skeleton) -> np.ndarray:
    """(1, b, 3) float64 zeros: the rest pose."""
    return np.zeros((1, skel.n_bones, 3))


def pose_from_angles(skel: Skeleton, angles: dict) -> np.ndarray:
    """(1, b, 3) pose from ``{bone name: (θx, θy, θz)}`` (others at rest).

    Reads e.g. the ``bone_rotations`` of the asset's ``poses/<rig>_fk/*.json``.
    """
    theta = rest_pose(skel)
    for name, value in angles.items():
        v = np.asarray(value, dtype=np.float64)
        if v.shape != (3,):
            raise ValueError(f"angles[{name!r}] must be 3 Euler XYZ radians, got shape {v.shape}")
        theta[0, skel.index(name)] = v
    return checked_theta(skel, theta)


def posed_joints(skel: Skeleton, G) -> tuple[np.ndarray, np.ndarray]:
    """Posed heads and tails, each (P, b, 3), from transforms ``G (P, b, 4, 4)``."""
    G = np.asarray(G, float)
    A, t = G[..., :3, :3], G[..., :3, 3]
    return (np.einsum("pbij,bj->pbi", A, skel.heads) + t,
            np.einsum("pbij,bj->pbi", A, skel.tails) + t)


def clamp_to_limits(skel: Skeleton, theta) -> np.ndarray:
    """(P, b, 3) ``theta`` clipped into ``skel.limits`` (per bone and axis)."""
    t = checked_theta(skel, theta)
    return np.clip(t, skel.limits[None, :, :, 0], skel.limits[None, :, :, 1])


def within_limits(skel: Skeleton, theta, atol: float = 1e-12) -> np.ndarray:
    """(P,) bool: pose inside the joint limits (to ``atol`` radians)."""
    t = checked_theta(skel, theta)
    lo, hi = skel.limits[None, :, :, 0], skel.limits[None, :, :, 1]
    return np.all((t >= lo - atol) & (t <= hi + atol), axis=(1, 2))


def free_bones(skel: Skeleton) -> np.ndarray:
    """(b,) bool: bones free (±180°) on every axis, the roots and global-orientation bones."""
    return np.all(skel.limits[..., 1] - skel.limits[..., 0] >= 2 * np.pi - 1e-9, axis=1)


def sampled_bones(skel: Skeleton, joints=()) -> np.ndarray:
    """(k,) indices of the bones ``random_poses`` moves: ``joints``, or when empty every bone
    with an anatomical range (all but those free, ±180°, on every axis)."""
    if len(joints):
        return np.asarray(skel.indices(joints))
    return np.flatnonzero(~free_bones(skel))


def deforming_bones(skel: Skeleton, W, min_weight: float = 0.2) -> tuple[str, ...]:
    """Names, in rig order, of the bones whose rotation deforms a surface of skinning weights
    ``W`` (n, b): each bone carrying at least ``min_weight`` of some vertex, and its ancestors,
    without the free bones (a free root's rotation moves everything rigidly)."""
    W = np.asarray(W, np.float64)
    if W.ndim != 2 or W.shape[1] != skel.n_bones:
        raise ValueError(f"W must be (n, {skel.n_bones}) skinning weights, got {W.shape}")
    free, parents = free_bones(skel), np.asarray(skel.parents)
    keep = np.zeros(skel.n_bones, bool)
    for b in np.flatnonzero(W.max(axis=0, initial=0.0) >= min_weight):     # bones, not vertices
        while b >= 0 and not keep[b] and not free[b]:
            keep[b] = True
            b = int(parents[b])
    return tuple(skel.names[b] for b in np.flatnonzero(keep))


def random_poses(skel: Skeleton, n: int, joints=(), amplitude: float = 1.0, seed: int = 0) -> np.ndarray:
    """Seeded random poses, uniform within the (scaled) joint limits.

    Parameters
    ----------
    skel : Skeleton
    n : number of poses.
    joints : names of the bones to move; empty = every bone with an
        anatomical range, i.e. all but those free (±180°) on every axis: the
        roots and global-orientation bones (game_engine's ``pelvis``), whose
        rigid motion teaches the flesh nothing.
    amplitude : in (0, 1], fraction of each limit: θ ~ U(a·lo, a·hi), so the
        rest pose (0, inside every default range) stays the centre of scaling.
    seed : seed of a ``numpy.random.Generator`` (PCG64).

    Returns
    -------
    (n, b, 3) float64, zeros for the bones not named.
    """
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    if not (0.0 < amplitude <= 1.0):
        raise ValueError(f"amplitude must be in (0, 1] (fraction of the joint range), got {amplitude}")
    idx = sampled_bones(skel, joints)
    rng = np.random.default_rng(seed)
    lim = amplitude * skel.limits[idx]
    theta = np.zeros((int(n), skel.n_bones, 3))
    theta[:, idx] = rng.uniform(lim[..., 0], lim[..., 1], size=(int(n), len(idx), 3))
    return theta


# --- anatomical default limits ---------------------------------------------
# The MakeHuman rigs carry no limits (their "rigify" tables are empty), so a
# table by bone-name pattern gives them: degrees, (x, y, z) = (flexion about
# the bone's x, twist about the bone, abduction about z). First match wins, so
# specific names come before their prefixes (forearm before arm). Hinges list
# (extension, flexion) and are oriented by ``_HINGE_FLEXION``: +x moves a
# bone's tail toward its local +z, so flexion takes the sign of z · d for the
# anatomical direction d the distal end moves in (front is −Y, Blender).
_DEG = np.pi / 180.0
LIMIT_TABLE: tuple[tuple[str, tuple], ...] = (
    (r"^(root|hips|pelvis)$", ((-180, 180), (-180, 180), (-180, 180))),
    (r"(lowerarm|forearm)", ((-40, 120), (-80, 80), (-10, 10))),
    (r"(calf|lowerleg|^(left|right)leg$)", ((-10, 140), (-15, 15), (-5, 5))),
    (r"(thumb|index|middle|ring|pinky|finger|metacarpal)", ((-30, 90), (-15, 15), (-25, 25))),
    (r"(toe|ball)", ((-40, 60), (-5, 5), (-10, 10))),
    (r"(upperarm|^(left|right)arm$)", ((-90, 90), (-90, 90), (-90, 90))),
    (r"(clavicle|shoulder)", ((-20, 20), (-20, 20), (-30, 30))),
    (r"(hand|wrist)", ((-70, 70), (-20, 20), (-35, 35))),
    (r"(thigh|upperleg|upleg)", ((-90, 90), (-45, 45), (-60, 60))),
    (r"(hipjoint|pelvis\.)", ((-10, 10), (-10, 10), (-10, 10))),
    (r"(foot|ankle)", ((-45, 45), (-25, 25), (-30, 30))),
    (r"(spine|lowerback|chest)", ((-25, 25), (-20, 20), (-20, 20))),
    (r"neck", ((-40, 40), (-45, 45), (-30, 30))),
    (r"head", ((-40, 40), (-45, 45), (-30, 30))),
    (r"breast", ((-15, 15), (-15, 15), (-15, 15))),
    (r"(jaw|eye|tongue|levator|oris|oculi|orbicularis|risorius|temporalis|special)",
     ((-30, 30), (-30, 30), (-30, 30))),
)
WIDE_LIMITS = ((-180, 180), (-180, 180), (-180, 180))
_HINGE_FLEXION = ((r"(lowerarm|forearm)", (0.0, -1.0, 0.0)),
                  (r"(calf|lowerleg|^(left|right)leg$)", (0.0, 1.0, 0.0)))


def default_limits(names, frames) -> np.ndarray:
    """(b, 3, 2) radians: anatomical limits by bone-name pattern (``LIMIT_TABLE``).

    Unknown names get ``WIDE_LIMITS`` (±180°). Elbows and knees are hinges:
    their x range (extension, flexion) is mirrored when the bone's local z
    points away from the flexion direction, so "flexion" bends the right way
    whatever the rig's roll.
    """
    frames = np.asarray(frames, float)
    out = np.empty((len(names), 3, 2))
    for j, name in enumerate(names):
        low = name.lower()
        lim = next((l for pat, l in LIMIT_TABLE if re.search(pat, low)), WIDE_LIMITS)
        lim = np.array(lim, float) * _DEG
        for pat, d in _HINGE_FLEXION:
            if re.search(pat, low) and frames[j, :, 2] @ np.array(d) < 0:
                lim[0] = -lim[0, ::-1]
        out[j] = lim
    return out
