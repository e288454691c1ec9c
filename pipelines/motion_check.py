"""Motion frames checked before any solve: kinematic steps and skinned interpenetration.

A motion the dynamics stage simulates must be one the region can perform:

- no kinematic node moves more than ``[dynamics] max_frame_step`` in one frame
  (a jump, such as a clip's reference T-pose played as frame 0, is refused by
  frame number before minutes of sub-stepping find it);
- the skinned contact parts interpenetrate at most ``[poses] max_skin_penetration``,
  the rule the random training poses follow. The bone pins follow the skin, so
  no contact solve can separate a deeper overlap. Frames that go deeper are
  corrected by the smallest extra rotation of each contact pair's moving side
  (the first side's top bones: the shoulder for an arm) about its joint, away
  from the other side, ramped in and out over ``RAMP_SECONDS`` so the correction
  adds no jerk (a frame the ramp leaves inside is turned further, about its own axis);
  a frame no rotation within the joint limits separates is refused.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pipelines.motion import Motion
from pipelines.retarget import euler_xyz_angles
from tetmesh.rig import clamp_to_limits, euler_xyz, forward_kinematics, posed_joints, rodrigues

RAMP_SECONDS = 0.1        # half-width of the correction's ramp
MAX_ANGLE = np.pi / 3     # largest correction tried (rad)
GRID = 64                 # angles tried from 0 to MAX_ANGLE
REPAIRS = 4               # rounds that turn frames the ramp left inside further


class MotionCheckError(ValueError):
    """A motion the scene's region cannot perform as given; names the frames and the fix."""


@dataclass(frozen=True)
class Correction:
    """What ``separated`` changed: corrected frames, their largest extra rotation (rad) and
    the deepest skinned interpenetration (m) before and after."""
    frames: tuple
    max_angle: float
    before: float
    after: float

    def to_dict(self) -> dict:
        return {"frames": list(self.frames), "max_angle_deg": float(np.degrees(self.max_angle)),
                "penetration_before_m": self.before, "penetration_after_m": self.after}


def frame_steps(model, motion: Motion) -> np.ndarray:
    """(F - 1,) largest displacement (m) of a kinematic node from each frame to the next."""
    kin = np.flatnonzero(model.kinematic)
    if len(motion.theta) < 2 or not len(kin):
        return np.zeros(max(len(motion.theta) - 1, 0))
    x = model.skin(motion.theta)[:, kin] + np.asarray(motion.root_translation)[:, None]
    return np.linalg.norm(np.diff(x, axis=0), axis=2).max(axis=1)


def check_steps(model, scene, motion: Motion) -> None:
    """MotionCheckError when a kinematic node jumps more than ``[dynamics] max_frame_step``."""
    if len(motion.theta) < 2:
        raise MotionCheckError(f"motion {motion.name!r} has {len(motion.theta)} frame(s); the dynamics "
                               "need at least two: raise [dynamics] seconds or use a longer clip")
    step, limit = frame_steps(model, motion), scene.dynamics.max_frame_step
    bad = np.flatnonzero(step > limit)
    if len(bad):
        worst = bad[np.argmax(step[bad])]
        frames = ", ".join(str(f + 1) for f in bad[:8]) + (" ..." if len(bad) > 8 else "")
        raise MotionCheckError(
            f"motion {motion.name!r}: kinematic nodes jump up to {step[worst]:.3g} m in one frame "
            f"(frame {worst + 1}; frames over the {limit:g} m limit: {frames}); resample it at a higher "
            "[dynamics] fps, start it after the jump, or raise [dynamics] max_frame_step")


def separated(model, scene, motion: Motion, refuse: bool = True, depths=None) -> tuple[Motion, Correction | None]:
    """``motion`` with every frame's skinned contact parts at most ``[poses]
    max_skin_penetration`` apart-inside, by the smallest ramped rotation of each pair's
    moving side (module docstring); None when no frame needed it. MotionCheckError
    naming the frames no rotation within the joint limits separates; with ``refuse`` False
    those frames are left as they are (the training poses then drop them). ``depths``:
    ``(m, b, 3) -> (m,)`` skinned interpenetration of a batch of poses, each on its own
    (default ``model_physics.skin_penetration``; the dataset stage passes its workers')."""
    from pipelines.model_physics import skin_penetration
    limit = scene.poses.max_skin_penetration
    if not limit or not len(getattr(model, "contact_faces", ())):
        return motion, None
    depths = depths or (lambda th: skin_penetration(model, th))
    theta = np.asarray(motion.theta, np.float64)
    pen = depths(theta)
    bad = np.flatnonzero(pen > limit)
    if not len(bad):
        return motion, None
    skel = model.skeleton
    movers, others = _moving_bones(skel, scene.contact.pairs)
    axes = np.zeros((len(theta), len(movers), 3))     # per frame and bone, in the parent's frame
    angle = np.zeros(len(theta))
    for f in bad:
        axes[f] = _away_axes(model, skel, theta[f], movers, others)
    smallest = _smallest_angles(skel, theta[bad], movers, axes[bad], limit, depths)
    refused = [int(f) for f, a in zip(bad, smallest) if a is None]
    angle[bad] = [a or 0.0 for a in smallest]
    if refused and refuse:
        raise MotionCheckError(
            f"motion {motion.name!r}: skinning drives the contact parts more than {1000 * limit:g} mm "
            f"into each other at frames {refused[:8]} and no rotation of "
            f"{', '.join(skel.names[b] for b in movers)} within the joint limits separates them; "
            "trim the motion, retarget it with a joint map that suits this character, or raise "
            "[poses] max_skin_penetration")
    w = max(1, int(round(RAMP_SECONDS * motion.fps)))
    for _ in range(REPAIRS + 1):
        ramp, src = _ramped(angle, w)
        out = theta.copy()
        on = np.flatnonzero(ramp > 0)
        for f in on:
            out[f] = _rotated(skel, theta[f], movers, axes[src[f]], ramp[f])
        after = depths(out)
        still = np.setdiff1d(np.flatnonzero(after > limit * (1 + 1e-6)), refused)
        if not len(still):
            break
        # a frame turned about a neighbour's axis, or between two passing angles, can stay
        # inside: it takes its own axis, one grid step past the angle the ramp gave it
        for f in still:
            if angle[f] == 0.0:
                axes[f] = _away_axes(model, skel, theta[f], movers, others)
            angle[f] = min(max(angle[f], ramp[f]) + MAX_ANGLE / GRID, MAX_ANGLE)
    if refuse and len(still):
        raise MotionCheckError(f"motion {motion.name!r}: the ramped correction leaves frames {still[:8].tolist()} "
                               f"{1000 * after.max():.3g} mm inside; raise [poses] max_skin_penetration")
    return replace(motion, theta=out), Correction(tuple(int(f) for f in on), float(ramp.max()), float(pen.max()), float(after.max()))


def checked_motion(model, scene, motion: Motion) -> tuple[Motion, Correction | None]:
    """The motion the dynamics may simulate: steps checked, skinned contact separated, steps
    checked again (the module docstring's rules); MotionCheckError otherwise."""
    check_steps(model, scene, motion)
    fixed, corr = separated(model, scene, motion)
    if corr is not None:
        check_steps(model, scene, fixed)
    return fixed, corr


def _moving_bones(skel, pairs) -> tuple[np.ndarray, np.ndarray]:
    """Top bones of the pairs' first sides (those whose parent is not on that side), and the
    bones of their second sides."""
    movers, others = [], []
    for first, second in pairs:
        side = set(skel.indices(first))
        movers += [b for b in sorted(side) if skel.parents[b] not in side]
        others += list(skel.indices(second))
    return np.array(sorted(set(movers)), np.int64), np.array(sorted(set(others)), np.int64)


def _parent_rotation(skel, G, b) -> np.ndarray:
    p = skel.parents[b]
    return np.eye(3) if p < 0 else G[p, :3, :3]


def _away_axes(model, skel, theta: np.ndarray, movers, others) -> np.ndarray:
    """(k, 3) rotation axes, in each mover's parent frame, turning the bone away from the
    other side: d × n, with d the posed bone and n from the nearest point of the other
    side's posed bone segments to the bone's tail (the torso's axis to the elbow)."""
    G = forward_kinematics(skel, theta[None])[0]
    heads, tails = posed_joints(skel, G[None])
    heads, tails = heads[0], tails[0]
    axes = np.zeros((len(movers), 3))
    for i, b in enumerate(movers):
        d = tails[b] - heads[b]
        p, q = heads[others], tails[others]
        s = np.clip(np.einsum("kj,kj->k", tails[b] - p, q - p) / np.maximum(
            np.einsum("kj,kj->k", q - p, q - p), 1e-300), 0.0, 1.0)
        near = p + s[:, None] * (q - p)
        n = tails[b] - near[np.argmin(np.linalg.norm(tails[b] - near, axis=1))]
        a = np.cross(d, n)
        if np.linalg.norm(a) > 1e-12:
            axes[i] = _parent_rotation(skel, G, b).T @ (a / np.linalg.norm(a))
    return axes


def _rotated(skel, theta: np.ndarray, movers, axes: np.ndarray, angle: float) -> np.ndarray:
    """(b, 3) ``theta`` with each mover turned by ``angle`` about its axis (parent frame) through
    its joint, clamped into the joint limits; the bones below follow."""
    th = theta.copy()
    for b, a in zip(movers, axes):
        # R_b' = W R_b with W about the axis in the parent frame: B^T R_b' B gives the Euler angles
        B = skel.frames[b]
        R = B @ euler_xyz(th[b][None])[0] @ B.T
        W = rodrigues((angle * a)[None])[0]
        th[b] = euler_xyz_angles(B.T @ (W @ R) @ B)
    return clamp_to_limits(skel, th[None])[0]


def _smallest_angles(skel, thetas, movers, axes, limit, depths) -> list:
    """Per pose of ``thetas (q, b, 3)`` (``axes (q, k, 3)`` its movers' axes): the smallest of
    GRID angles from 0 to MAX_ANGLE from which every larger one leaves at most ``limit``
    skinned interpenetration, None when MAX_ANGLE does not; every pose's grid in one batch of
    ``depths``. The measured depth is not monotone in the angle (a vertex leaves and re-enters
    the contact band), so a bisection may stop at a lone passing angle between failing ones."""
    grid = np.linspace(0.0, MAX_ANGLE, GRID + 1)
    if not len(thetas):
        return []
    batch = np.stack([_rotated(skel, th, movers, ax, a) for th, ax in zip(thetas, axes) for a in grid])
    fails = np.asarray(depths(batch)).reshape(len(thetas), GRID + 1) > limit
    out = []
    for row in fails:
        last = np.flatnonzero(row)
        out.append(0.0 if not len(last) else None if last[-1] == GRID else float(grid[last[-1] + 1]))
    return out


def _ramped(angle: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Upper envelope of ``angle`` under a raised-cosine bump of half-width ``w`` frames
    (>= angle everywhere, so every frame stays separated) and, per frame, the frame whose
    bump sets it (its axis is used)."""
    k = np.arange(-w, w + 1)
    bump = 0.5 * (1 + np.cos(np.pi * k / (w + 1)))
    F = len(angle)
    srcs = np.clip(np.arange(F)[:, None] - k[None], 0, F - 1)
    valid = (np.arange(F)[:, None] - k[None] >= 0) & (np.arange(F)[:, None] - k[None] < F)
    cand = np.where(valid, angle[srcs] * bump[None], 0.0)
    j = np.argmax(cand, axis=1)
    return cand[np.arange(F), j], srcs[np.arange(F), j]
