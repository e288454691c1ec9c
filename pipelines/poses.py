"""Pose and motion sources: joint-angle sequences θ (F, b, 3) on the scene's rig.

Sources
-------
- random poses within joint limits, seeded (``tetmesh.rig.random_poses``);
- keyframed motions (``motions/<name>.txt``, format in ``pipelines.keyframes``);
- the anny walk cycle(s) (``pipelines.walkcycle``);
- BVH files (``motions/``, ``$FLESHFORGE_MOTIONS``, ``../shared/motions``),
  retargeted by joint name (``pipelines.retarget``);
- ``sweep``: every posed joint swinging through half its range (a motion for
  rigs that have no authored ones, e.g. the procedural bar).

``motion(name, ...)`` finds a motion by name in that order; ``training_poses`` gives the
quasistatic stage's poses.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipelines.keyframes import read_keyframes, sample_keyframes
from pipelines.motion import Motion, MotionError
from pipelines.walkcycle import walkcycle, walkcycle_files

MOTION_DIR = Path(__file__).resolve().parent.parent / "motions"
SHARED_MOTIONS = Path(__file__).resolve().parent.parent.parent / "shared" / "motions"  # ../shared beside the checkout


# --- random ----------------------------------------------------------------

def random_poses(skel, n: int, joints=(), amplitude: float = 1.0, seed: int = 0) -> np.ndarray:
    """(n, b, 3) seeded poses uniform within the joint limits (see ``tetmesh.rig.random_poses``)."""
    from tetmesh.rig import random_poses as rp
    return rp(skel, n, joints=joints, amplitude=amplitude, seed=seed)


def training_poses(scene, skel, accept=None, adjust=None) -> np.ndarray:
    """(P, b, 3) quasistatic training poses: ``random`` seeded poses, then every frame of
    the scene's ``poses.motions`` (clamped into the limits, root translation dropped).

    accept : optional ``(m, b, 3) -> (m,) bool``; random draws it rejects are replaced by
        the next draws of the same seed (the draw sequence is prefix-stable, so the kept
        poses do not depend on how many were drawn). Raises ValueError when fewer than
        one draw in 50 is accepted.
    adjust : optional ``Motion -> Motion`` applied to each motion before its frames are taken
        (the stage separates skinned contact as the dynamics stage does, so the training
        frames are the poses the dynamics simulate); frames ``accept`` rejects after it are
        left out, as rejected random draws are.
    """
    p = scene.poses
    parts = [random_poses(skel, p.random, p.joints, p.amplitude, p.seed)]
    if accept is not None and p.random:
        parts[0] = _accepted(lambda m: random_poses(skel, m, p.joints, p.amplitude, p.seed), p.random, accept)
    for name in p.motions:
        m = motion(name, skel, fps=scene.dynamics.fps, seconds=None, joints=p.joints)
        frames = (adjust(m) if adjust is not None else m).theta
        parts.append(frames[np.asarray(accept(frames), bool)] if accept is not None and len(frames) else frames)
    return np.concatenate(parts, axis=0) if parts else np.zeros((0, skel.n_bones, 3))


def _accepted(draw, n: int, accept, max_ratio: int = 50) -> np.ndarray:
    """The first ``n`` accepted rows of ``draw(m)`` (a prefix-stable draw), growing m; each
    row is tested once."""
    m = n
    verdict = np.zeros(0, bool)
    while True:
        pool = draw(m)
        verdict = np.concatenate([verdict, np.asarray(accept(pool[len(verdict):]), bool)])
        ok = np.flatnonzero(verdict)
        if len(ok) >= n:
            return pool[ok[:n]]
        if m >= max_ratio * n:
            raise ValueError(f"only {len(ok)} of {m} random poses were accepted (need {n}): loosen "
                             "[poses] max_skin_penetration or narrow [poses] joints / amplitude")
        m = min(max_ratio * n, 2 * m if not len(ok) else int(np.ceil(1.2 * m * n / len(ok))))


# --- sweep -----------------------------------------------------------------

def sweep(skel, fps: float, seconds: float, joints=(), frequency: float = 0.5) -> Motion:
    """Each posed joint (default: non-roots) swings about its bone-frame x and z through
    half its range, 90° out of phase, at ``frequency`` Hz from rest."""
    idx = skel.indices(joints) if len(joints) else np.flatnonzero(skel.parents >= 0)
    n = max(1, int(round(seconds * fps)))
    ph = 2 * np.pi * frequency * np.arange(n) / fps
    theta = np.zeros((n, skel.n_bones, 3))
    lo, hi = skel.limits[idx, :, 0], skel.limits[idx, :, 1]
    amp = 0.5 * np.minimum(-lo, hi).clip(min=0)          # stays inside [lo, hi] around 0
    theta[:, idx, 0] = amp[None, :, 0] * np.sin(ph)[:, None]
    theta[:, idx, 2] = amp[None, :, 2] * (1 - np.cos(ph))[:, None] / 2
    return Motion("sweep", theta, float(fps), np.zeros((n, 3)), skel.names)


# --- resolver --------------------------------------------------------------

def motion_dirs() -> list[Path]:
    extra = [Path(p) for p in os.environ.get("FLESHFORGE_MOTIONS", "").split(os.pathsep) if p]
    return [MOTION_DIR, *extra, SHARED_MOTIONS]


def available_motions() -> list[str]:
    names = {"sweep"}
    for d in motion_dirs():
        if d.exists():
            names |= {p.stem for p in d.glob("*.txt")} | {p.stem for p in d.glob("*.bvh")}
    try:
        names |= {p.stem for p in walkcycle_files()}
    except Exception:  # noqa: BLE001 - anny data missing: no walk cycles to offer
        pass
    return sorted(names)


def motion(name: str, skel, fps: float, seconds: float | None = None, joints=(), rig: str | None = None,
           ignore=None) -> Motion:
    """The motion called ``name`` on ``skel`` at ``fps`` for ``seconds`` (None: all of it).

    Looked up as ``sweep``, ``<dir>/<name>.txt`` (keyframes), ``<dir>/<name>.bvh``
    (CMU-named joints, retargeted) for each of ``motion_dirs()``, then an anny
    walk cycle of that name.
    """
    if name == "sweep":
        return sweep(skel, fps, seconds if seconds is not None else 2.0, joints)
    for d in motion_dirs():
        if (d / f"{name}.txt").exists():
            return sample_keyframes(read_keyframes(d / f"{name}.txt"), skel, fps, seconds, name, rig)
        if (d / f"{name}.bvh").exists():
            from pipelines.bvh import read_bvh
            from pipelines.retarget import CMU_IGNORED, retarget_bvh
            return retarget_bvh(read_bvh(d / f"{name}.bvh"), skel, fps=fps, seconds=seconds,
                                ignore=CMU_IGNORED if ignore is None else ignore)
    for p in walkcycle_files():
        if p.stem == name:
            return walkcycle(p, skel, fps, seconds)
    raise MotionError(f"no motion named {name!r}; available: {', '.join(available_motions())} "
                      f"(add motions/{name}.txt or a .bvh to $FLESHFORGE_MOTIONS)")
