"""Motion transfer between skeletons by joint name: world-space rotation deltas.

For a source joint J mapped to a target bone b, the source's world rotation
relative to its reference pose, ``D_J(t) = G_J(t) G_J(ref)ᵀ``, is brought into
the target's world axes (``C D Cᵀ``) and applied after a fixed rest
correction ``A_b``: the smallest rotation taking b's rest direction onto J's
reference direction (``align_rest``). So the target bone points where the
source bone points, frame by frame, even though the CMU reference is a T-pose
and the MakeHuman rest an A-pose. Target local rotations follow down the
hierarchy (``R_b = Q_parentᵀ Q_b``; unmapped bones keep θ = 0 and ride along)
and become Euler XYZ angles in each bone's rest frame (``tetmesh.rig``).

Axes: BVH is Y-up facing +Z with the character's left at +X; the anny body is
Z-up facing −Y with its left at +X (``tetmesh.character.OBJ_TO_WORLD``), so
``C`` maps (x, y, z)_bvh → (x, −z, y).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.bvh import BvhClip, world_transforms
from pipelines.motion import Motion

BVH_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

CMU_TO_GAME_ENGINE = {
    "Hips": "pelvis", "LowerBack": "spine_01", "Spine": "spine_02", "Spine1": "spine_03",
    "Neck": "neck_01", "Head": "head",
    "LeftShoulder": "clavicle_l", "LeftArm": "upperarm_l", "LeftForeArm": "lowerarm_l", "LeftHand": "hand_l",
    "RightShoulder": "clavicle_r", "RightArm": "upperarm_r", "RightForeArm": "lowerarm_r", "RightHand": "hand_r",
    "LeftUpLeg": "thigh_l", "LeftLeg": "calf_l", "LeftFoot": "foot_l", "LeftToeBase": "ball_l",
    "RightUpLeg": "thigh_r", "RightLeg": "calf_r", "RightFoot": "foot_r", "RightToeBase": "ball_r",
}
# CMU joints with no game_engine counterpart; their rotation still reaches the
# mapped joints below them, because world rotations are transferred.
CMU_IGNORED = ("LHipJoint", "RHipJoint", "Neck1", "LeftFingerBase", "LeftHandIndex1", "LThumb",
               "RightFingerBase", "RightHandIndex1", "RThumb")


class RetargetError(ValueError):
    """A motion that cannot be mapped onto the rig; names the joints and the fix."""


def euler_xyz_angles(R: np.ndarray) -> np.ndarray:
    """(..., 3) angles θ with ``tetmesh.rig.euler_xyz(θ) = R = Rz Ry Rx`` (scipy's intrinsic
    'ZYX' angles, reversed); θy in [−π/2, π/2]."""
    from scipy.spatial.transform import Rotation
    R = np.asarray(R, np.float64)
    zyx = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler("ZYX")
    return zyx[:, ::-1].reshape(R.shape[:-2] + (3,))


def aligning_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking direction ``a`` onto direction ``b`` (a half turn when
    they are opposite)."""
    from scipy.spatial.transform import Rotation
    a = np.asarray(a, np.float64) / np.linalg.norm(a)
    b = np.asarray(b, np.float64) / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = float(np.linalg.norm(v)), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        v = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])   # opposite: any normal axis
        s = float(np.linalg.norm(v))
    # the angle from atan2 keeps full precision for nearly parallel directions (arccos does not)
    return Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()


def check_names(source: tuple, mapping: dict, ignore=()) -> None:
    """Every source joint must be mapped or explicitly ignored (error names the others)."""
    unknown = [n for n in source if n not in mapping and n not in set(ignore)]
    if unknown:
        raise RetargetError(f"motion has joints the mapping does not know: {', '.join(unknown)}; "
                            f"add them to the mapping or pass them in ignore=")


def local_angles(skel, Q: np.ndarray, mapped: np.ndarray) -> np.ndarray:
    """Euler θ (F, b, 3) that give the world rotations ``Q (F, b, 3, 3)`` on the ``mapped`` bones.

    Unmapped bones get θ = 0 and inherit their parent's rotation.
    """
    F, b = Q.shape[:2]
    theta = np.zeros((F, b, 3))
    Qw = np.empty_like(Q)
    I = np.broadcast_to(np.eye(3), (F, 3, 3))
    for j in range(b):  # topological order, frames vectorised
        p = skel.parents[j]
        Qp = I if p < 0 else Qw[:, p]
        if mapped[j]:
            R = np.swapaxes(Qp, -1, -2) @ Q[:, j]
            B = skel.frames[j]
            theta[:, j] = euler_xyz_angles(B.T @ R @ B)
            Qw[:, j] = Q[:, j]
        else:
            Qw[:, j] = Qp
    return theta


def _source_directions(clip: BvhClip, rot_ref: np.ndarray, pos_ref: np.ndarray, skel, mapping: dict) -> dict:
    """Reference-pose direction (BVH world frame) of each mapped source joint's bone.

    Towards the source joint of the target bone's mapped child that continues it;
    for a leaf, towards the first child joint or the End Site.
    """
    inv = {v: k for k, v in mapping.items()}
    out = {}
    for J, bname in mapping.items():
        if J not in clip.names or bname not in skel.names:
            continue
        j, b = clip.names.index(J), skel.index(bname)
        kids = [c for c in np.flatnonzero(skel.parents == b) if skel.names[c] in inv
                and inv[skel.names[c]] in clip.names]
        if kids:
            # the child that continues the bone: its head most nearly along head -> tail
            axis = skel.tails[b] - skel.heads[b]
            c = max(kids, key=lambda c: _cos(skel.heads[c] - skel.heads[b], axis))
            d = pos_ref[clip.names.index(inv[skel.names[c]])] - pos_ref[j]
        else:
            ch = np.flatnonzero(clip.parents == j)
            d = pos_ref[ch[0]] - pos_ref[j] if len(ch) else None
            if d is None or np.linalg.norm(d) < 1e-9:
                d = None if np.isnan(clip.end_offsets[j]).any() else clip.end_offsets[j] * 1.0
                if d is not None:   # End Site offset is local: rotate it into the world
                    d = rot_ref[j] @ d
        if d is not None and np.linalg.norm(d) > 1e-9:
            out[J] = d
    return out



def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))


def resample_rotations(R: np.ndarray, src_fps: float, fps: float, n: int) -> np.ndarray:
    """(n, J, 3, 3) rotations at ``fps`` from (F, J, 3, 3) at ``src_fps`` (scipy's Slerp, one
    interpolant per joint; times past the last frame hold it)."""
    from scipy.spatial.transform import Rotation, Slerp
    R = np.asarray(R, np.float64)
    F, J = R.shape[:2]
    if F == 1:
        return np.repeat(R, n, axis=0)
    t = np.minimum(np.arange(n) / fps * src_fps, F - 1)
    out = np.empty((n, J, 3, 3))
    for j in range(J):       # per joint of the skeleton (tens), not per frame or vertex
        out[:, j] = Slerp(np.arange(F), Rotation.from_matrix(R[:, j]))(t).as_matrix()
    return out


def resample_positions(p: np.ndarray, src_fps: float, fps: float, n: int) -> np.ndarray:
    """(n, ...) linear resampling of (F, ...) samples at ``src_fps`` to ``fps``."""
    t = np.arange(n) / fps * src_fps
    i0 = np.clip(np.floor(t).astype(int), 0, len(p) - 1)
    i1 = np.clip(i0 + 1, 0, len(p) - 1)
    w = (t - i0).reshape((-1,) + (1,) * (p.ndim - 1))
    return (1 - w) * p[i0] + w * p[i1]


def retarget_bvh(clip: BvhClip, skel, mapping: dict = CMU_TO_GAME_ENGINE, ignore=CMU_IGNORED,
                 fps: float | None = None, seconds: float | None = None, reference: int = 0,
                 start: int | None = None, align_rest: bool = True, clamp: bool = True):
    """A BVH clip as a ``pipelines.motion.Motion`` on ``skel``.

    Parameters
    ----------
    clip : parsed BVH (``pipelines.bvh.read_bvh``).
    skel : target ``tetmesh.rig.Skeleton`` (Z-up, facing −Y).
    mapping : source joint → target bone; ``ignore``: source joints to drop.
    fps : output frame rate (default the clip's); ``seconds``: keep that much.
    reference : frame whose pose counts as the source rest (a CMU clip's first frame, its
        T-pose reference).
    start : source frame the motion begins at, default ``reference + 1``: the reference
        frame aligns the skeletons and is never played as motion.
    align_rest : correct each bone for the rest-pose difference (A- vs T-pose);
        False transfers raw deltas (the reference frame then maps to θ = 0).
    clamp : clip θ into the rig's joint limits (the clipped share is reported).
    """
    check_names(clip.names, mapping, ignore)
    missing = sorted(v for v in mapping.values() if v not in skel.names)
    if missing:
        raise RetargetError(f"mapping targets bones the rig lacks: {', '.join(missing)}; "
                            f"fix the mapping for the '{skel.n_bones}-bone' rig")
    start = reference + 1 if start is None else int(start)
    if not (0 <= reference < clip.n_frames and 0 <= start < clip.n_frames):
        raise RetargetError(f"reference {reference} and start {start} must be frames of the clip "
                            f"(0..{clip.n_frames - 1}); a clip needs its reference frame and one more")
    GR, Gt = world_transforms(clip)
    fps = float(fps or clip.fps)
    n_all = int(np.floor((clip.n_frames - 1 - start) * fps / clip.fps + 1e-9)) + 1   # frames inside the clip
    n = max(1, n_all if seconds is None else min(int(round(seconds * fps)), n_all))
    C = BVH_TO_ZUP
    D = GR @ np.swapaxes(GR[reference], -1, -2)[None]            # world delta from the reference pose
    D = resample_rotations(D[start:], clip.fps, fps, n)
    D = C @ D @ C.T
    dirs = _source_directions(clip, GR[reference], Gt[reference], skel, mapping)
    b = skel.n_bones
    Q = np.broadcast_to(np.eye(3), (n, b, 3, 3)).copy()
    mapped = np.zeros(b, bool)
    for J, bname in mapping.items():
        if J not in clip.names:
            continue
        k = skel.index(bname)
        A = np.eye(3)
        if align_rest and J in dirs:
            A = aligning_rotation(skel.tails[k] - skel.heads[k], C @ dirs[J])
        Q[:, k] = D[:, clip.names.index(J)] @ A
        mapped[k] = True
    theta = local_angles(skel, Q, mapped)
    clamped = 0.0
    if clamp:
        from tetmesh.rig import clamp_to_limits
        c = clamp_to_limits(skel, theta)
        clamped = float(np.mean(np.abs(c - theta)[:, mapped] > 1e-9))
        theta = c
    root = clip.names[0]
    hips = resample_positions(Gt[start:, 0] - Gt[start, 0], clip.fps, fps, n) @ C.T   # from the first frame
    scale = _height_scale(clip, Gt[reference], skel, mapping.get(root))
    unmapped = tuple(nm for nm in clip.names if nm not in mapping)
    return Motion(name=Path(clip.path).stem if clip.path else "bvh", theta=theta, fps=fps,
                  root_translation=hips * scale, bones=skel.names, unmapped=unmapped, clamped=clamped)


def _height_scale(clip: BvhClip, pos_ref: np.ndarray, skel, root_bone: str | None) -> float:
    """Target hip height over source hip height (both above their lowest joint)."""
    if root_bone is None:
        return 1.0
    src = pos_ref[0, 1] - pos_ref[:, 1].min()
    up = skel.heads[:, 2]
    dst = skel.heads[skel.index(root_bone), 2] - min(up.min(), skel.tails[:, 2].min())
    return float(dst / src) if src > 1e-9 else 1.0
