"""Pose and motion sources: joint-angle sequences θ (F, b, 3) on the scene's rig.

Sources
-------
- random poses within joint limits, seeded (``tetmesh.rig.random_poses``);
- keyframed motions in the text format below (``motions/<name>.txt``);
- the anny walk cycle(s) (``<anny>/data/mpfb2/walkcycles/*.json``, Blender
  fcurves on the ``default`` rig's bones, mapped to the scene rig by name);
- BVH files (``motions/``, ``$FLESHFORGE_MOTIONS``, ``../shared/motions``),
  retargeted by joint name (``pipelines.retarget``);
- ``sweep``: every posed joint swinging through half its range (a motion for
  rigs that have no authored ones, e.g. the procedural bar).

Keyframe format (``motions/*.txt``; ``#`` starts a comment)::

    rig game_engine          # rig the bone names refer to (checked)
    duration 2.0             # seconds; required
    interpolation cubic      # linear | cubic (C² spline per bone and axis)
    loop true                # periodic: the track returns to its first key at `duration`
    # time[s]  bone  rx ry rz   (degrees, Euler XYZ in the bone's rest frame, tetmesh.rig)
    0.0   upperarm_l   0 0 0
    0.5   upperarm_l   10 0 -75
    # the pseudo-bone @root gives the root translation in metres: time @root tx ty tz
    0.25  @root        0 0 0.05

Every bone has its own key times; bones without keys stay at rest.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MOTION_DIR = Path(__file__).resolve().parent.parent / "motions"
SHARED_MOTIONS = Path(__file__).resolve().parent.parent.parent / "shared" / "motions"  # ../shared beside the checkout
ROOT_TRACK = "@root"


class MotionError(ValueError):
    """A motion source that cannot be used; names the line, joint or frame and the fix."""


@dataclass(frozen=True, eq=False)
class Motion:
    """A joint-angle sequence on a rig.

    theta : (F, b, 3) float64 Euler XYZ radians per bone (``tetmesh.rig``).
    root_translation : (F, 3) float64 metres, world.
    fps : frames per second; bones : the rig's bone names.
    unmapped : source joints/tracks dropped (ignored or unmappable).
    clamped : share of mapped angles clipped into the joint limits.
    """
    name: str
    theta: np.ndarray
    fps: float
    root_translation: np.ndarray
    bones: tuple
    unmapped: tuple = ()
    clamped: float = 0.0

    def __post_init__(self):
        t = np.asarray(self.theta, np.float64)
        if t.ndim != 3 or t.shape[2] != 3 or t.shape[1] != len(self.bones):
            raise MotionError(f"motion {self.name!r}: theta must be (F, {len(self.bones)}, 3), got {t.shape}")
        r = np.asarray(self.root_translation, np.float64)
        if r.shape != (len(t), 3):
            raise MotionError(f"motion {self.name!r}: root_translation must be ({len(t)}, 3), got {r.shape}")
        check_finite(t, self.bones, self.name)
        object.__setattr__(self, "theta", t)
        object.__setattr__(self, "root_translation", r)

    @property
    def n_frames(self) -> int:
        return len(self.theta)

    @property
    def t(self) -> np.ndarray:
        """(F,) seconds."""
        return np.arange(self.n_frames) / self.fps


def check_finite(theta: np.ndarray, bones, name: str) -> None:
    """Raise ``MotionError`` naming the first frame and joint with a NaN/inf angle."""
    bad = ~np.isfinite(theta)
    if bad.any():
        f, j, a = np.argwhere(bad)[0]
        raise MotionError(f"motion {name!r}: NaN/inf angle at frame {f}, joint {bones[j]!r} "
                          f"(axis {'xyz'[a]}); fix the source")


# --- random ----------------------------------------------------------------

def random_poses(skel, n: int, joints=(), amplitude: float = 1.0, seed: int = 0) -> np.ndarray:
    """(n, b, 3) seeded poses uniform within the joint limits (see ``tetmesh.rig.random_poses``)."""
    from tetmesh.rig import random_poses as rp
    return rp(skel, n, joints=joints, amplitude=amplitude, seed=seed)


def training_poses(scene, skel, accept=None) -> np.ndarray:
    """(P, b, 3) quasistatic training poses: ``random`` seeded poses, then every frame of
    the scene's ``poses.motions`` (clamped into the limits, root translation dropped).

    accept : optional ``(m, b, 3) -> (m,) bool``; random draws it rejects are replaced by
        the next draws of the same seed (the draw sequence is prefix-stable, so the kept
        poses do not depend on how many were drawn). Raises ValueError when fewer than
        one draw in 50 is accepted.
    """
    p = scene.poses
    parts = [random_poses(skel, p.random, p.joints, p.amplitude, p.seed)]
    if accept is not None and p.random:
        parts[0] = _accepted(lambda m: random_poses(skel, m, p.joints, p.amplitude, p.seed), p.random, accept)
    for name in p.motions:
        parts.append(motion(name, skel, fps=scene.dynamics.fps, seconds=None, joints=p.joints).theta)
    return np.concatenate(parts, axis=0) if parts else np.zeros((0, skel.n_bones, 3))


def _accepted(draw, n: int, accept, max_ratio: int = 50) -> np.ndarray:
    """The first ``n`` accepted rows of ``draw(m)`` (a prefix-stable draw), growing m."""
    m = n
    while True:
        pool = draw(m)
        ok = np.flatnonzero(np.asarray(accept(pool), bool))
        if len(ok) >= n:
            return pool[ok[:n]]
        if m >= max_ratio * n:
            raise ValueError(f"only {len(ok)} of {m} random poses were accepted (need {n}): loosen "
                             "[poses] max_skin_penetration or narrow [poses] joints / amplitude")
        m = min(max_ratio * n, 2 * m if not len(ok) else int(np.ceil(1.2 * m * n / len(ok))))


# --- keyframes -------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Keyframes:
    """Per-bone keyframe tracks: {bone: (times (k,) s, values (k, 3))}, degrees for
    rotations, metres for ``@root``."""
    duration: float
    tracks: dict
    interpolation: str = "cubic"
    loop: bool = False
    rig: str = ""


def parse_keyframes(text: str, where: str = "<text>") -> Keyframes:
    """Parse the keyframe format (module docstring); errors name the line."""
    head: dict = {}
    rows: dict[str, list] = {}
    for i, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        if tok[0] in ("rig", "duration", "interpolation", "loop"):
            if len(tok) != 2:
                raise MotionError(f"{where}:{i}: '{tok[0]}' takes one value")
            head[tok[0]] = tok[1]
            continue
        if len(tok) != 5:
            raise MotionError(f"{where}:{i}: expected 'time bone rx ry rz', got {line!r}")
        try:
            vals = [float(x) for x in (tok[0], *tok[2:])]
        except ValueError:
            raise MotionError(f"{where}:{i}: non-numeric value in {line!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise MotionError(f"{where}:{i}: NaN/inf in {line!r} (joint {tok[1]!r}, time {tok[0]})")
        rows.setdefault(tok[1], []).append(vals)
    if "duration" not in head:
        raise MotionError(f"{where}: missing 'duration <seconds>' line")
    duration = float(head["duration"])
    interp = head.get("interpolation", "cubic")
    if interp not in ("linear", "cubic"):
        raise MotionError(f"{where}: interpolation must be 'linear' or 'cubic', got {interp!r}")
    loop = head.get("loop", "false").lower()
    if loop not in ("true", "false"):
        raise MotionError(f"{where}: loop must be true or false, got {loop!r}")
    tracks = {}
    for bone, r in rows.items():
        a = np.array(sorted(r, key=lambda v: v[0]))
        if len(np.unique(a[:, 0])) != len(a):
            raise MotionError(f"{where}: bone {bone!r} has two keys at the same time")
        if a[0, 0] < 0 or a[-1, 0] > duration + 1e-12:
            raise MotionError(f"{where}: bone {bone!r} has keys outside [0, duration={duration}]")
        tracks[bone] = (a[:, 0], a[:, 1:])
    return Keyframes(duration, tracks, interp, loop == "true", head.get("rig", ""))


def read_keyframes(path) -> Keyframes:
    path = Path(path)
    return parse_keyframes(path.read_text(), str(path))


def format_keyframes(kf: Keyframes) -> str:
    """The text form of ``kf`` (``parse_keyframes(format_keyframes(kf))`` gives it back)."""
    lines = [f"rig {kf.rig}"] if kf.rig else []
    lines += [f"duration {float(kf.duration)!r}", f"interpolation {kf.interpolation}",
              f"loop {'true' if kf.loop else 'false'}", "# time bone rx ry rz"]
    for bone, (t, v) in kf.tracks.items():
        # repr of a Python float round-trips exactly
        lines += [f"{float(ti)!r} {bone} {float(v0)!r} {float(v1)!r} {float(v2)!r}"
                  for ti, (v0, v1, v2) in zip(t, v)]
    return "\n".join(lines) + "\n"


def _track(t: np.ndarray, v: np.ndarray, ts: np.ndarray, kf: Keyframes) -> np.ndarray:
    """(len(ts), 3) track values at times ``ts``."""
    if kf.loop:
        t, v = np.r_[t, kf.duration + t[0]], np.vstack([v, v[:1]])
        ts = t[0] + np.mod(ts - t[0], kf.duration)
    if len(t) == 1:
        return np.repeat(v, len(ts), axis=0)
    if kf.interpolation == "linear" or len(t) < 3:
        return np.stack([np.interp(ts, t, v[:, a]) for a in range(3)], axis=1)
    from scipy.interpolate import CubicSpline
    spline = CubicSpline(t, v, axis=0, bc_type="periodic" if kf.loop else "natural")
    return spline(np.clip(ts, t[0], t[-1]))


def sample_keyframes(kf: Keyframes, skel, fps: float, seconds: float | None = None, name: str = "keyframes",
                     rig: str | None = None) -> Motion:
    """A ``Motion`` sampled at ``fps`` for ``seconds`` (default the duration)."""
    if kf.rig and rig and kf.rig != rig:
        raise MotionError(f"motion {name!r} is keyed on the '{kf.rig}' rig, the scene uses '{rig}'")
    unknown = [b for b in kf.tracks if b != ROOT_TRACK and b not in skel.names]
    if unknown:
        raise MotionError(f"motion {name!r} has joints the rig lacks: {', '.join(unknown)}; "
                          f"rename them to the rig's bones")
    n = max(1, int(round((seconds if seconds is not None else kf.duration) * fps)))
    ts = np.arange(n) / fps
    theta = np.zeros((n, skel.n_bones, 3))
    root = np.zeros((n, 3))
    for bone, (t, v) in kf.tracks.items():
        vals = _track(t, v, ts, kf)
        if bone == ROOT_TRACK:
            root = vals
        else:
            theta[:, skel.index(bone)] = np.radians(vals)
    return Motion(name, theta, float(fps), root, skel.names)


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


# --- walk cycles -----------------------------------------------------------

# default (MakeHuman) rig bone -> game_engine bone, matched by where they sit
# (default spine05 spans exactly game_engine's pelvis; root has no counterpart: its
# rotation still reaches every mapped bone through the world rotations)
DEFAULT_TO_GAME_ENGINE = {"spine05": "pelvis", "spine04": "spine_01", "spine03": "spine_02",
                          "spine02": "spine_03", "neck01": "neck_01", "head": "head",
                          "clavicle.L": "clavicle_l", "clavicle.R": "clavicle_r",
                          "toe1-1.L": "ball_l", "toe1-1.R": "ball_r"}


def _bezier_track(keys: list, comp: int, ts: np.ndarray) -> np.ndarray:
    """Blender fcurve (Bezier keys with handles) component ``comp`` evaluated at frames ``ts``."""
    fr = np.array([k[0] for k in keys], float)
    val = np.array([k[1]["values"][comp] for k in keys], float)
    if len(fr) == 1:
        return np.full(len(ts), val[0])
    hl = np.array([k[1]["metadata"][comp]["handle_left"] for k in keys], float)
    hr = np.array([k[1]["metadata"][comp]["handle_right"] for k in keys], float)
    ts = np.clip(ts, fr[0], fr[-1])
    s = np.clip(np.searchsorted(fr, ts, side="right") - 1, 0, len(fr) - 2)
    P0 = np.stack([fr[s], val[s]], 1)
    P1, P2 = hr[s], hl[s + 1]
    P3 = np.stack([fr[s + 1], val[s + 1]], 1)
    # clamp handles inside the segment (Blender does), so x(u) is monotonic
    P1[:, 0] = np.clip(P1[:, 0], P0[:, 0], P3[:, 0])
    P2[:, 0] = np.clip(P2[:, 0], P0[:, 0], P3[:, 0])
    u = (ts - P0[:, 0]) / (P3[:, 0] - P0[:, 0])
    lo, hi = np.zeros_like(u), np.ones_like(u)
    for _ in range(40):   # bisection on the monotonic x(u) = t, vectorised over samples
        x = _bez(P0[:, 0], P1[:, 0], P2[:, 0], P3[:, 0], u)
        lo, hi = np.where(x < ts, u, lo), np.where(x < ts, hi, u)
        u = 0.5 * (lo + hi)
    return _bez(P0[:, 1], P1[:, 1], P2[:, 1], P3[:, 1], u)


def _bez(a, b, c, d, u):
    m = 1 - u
    return m**3 * a + 3 * m * m * u * b + 3 * m * u * u * c + u**3 * d


def walkcycle_files() -> list[Path]:
    from tetmesh.character import anny_data_dir
    return sorted((anny_data_dir() / "walkcycles").glob("*.json"))


def walkcycle(path, skel, fps: float, seconds: float | None = None, source_fps: float = 24.0,
              mapping: dict = DEFAULT_TO_GAME_ENGINE) -> Motion:
    """An anny walk cycle on ``skel``: FK on the ``default`` rig, world rotations transferred.

    Bones driven by IK targets (``*_ik``: arms, legs) carry locations for an IK
    solver, not rotations; they and any bone without a counterpart in
    ``mapping`` are listed in ``Motion.unmapped``. Blender's default 24 fps is
    assumed for the key frames; the cycle loops.
    """
    from tetmesh.character import load_anny
    from pipelines.retarget import local_angles
    from tetmesh.rig import clamp_to_limits, euler_xyz
    path = Path(path)
    data = json.loads(path.read_text())["animation_data"]
    src = load_anny("default").skeleton
    n_keys_last = max(int(f) for tr in data.values() for f in tr)
    period = n_keys_last / source_fps
    n = max(1, int(round((seconds if seconds is not None else period) * fps)))
    frames = np.mod(np.arange(n) / fps, period) * source_fps
    # local rotations of the animated default-rig bones, then FK to world deltas
    R_loc = np.broadcast_to(np.eye(3), (n, src.n_bones, 3, 3)).copy()
    unmapped, root_loc = [], np.zeros((n, 3))
    for bone, tr in data.items():
        keys = sorted(((int(f), v["rotation_euler"]) for f, v in tr.items() if "rotation_euler" in v))
        if bone not in src.names or not keys or (bone not in mapping and bone != "root"):
            unmapped.append(bone)
            continue
        ang = np.stack([_bezier_track(keys, c, frames) for c in range(3)], axis=1)
        B = src.frames[src.index(bone)]
        R_loc[:, src.index(bone)] = B @ euler_xyz(ang) @ B.T
        if bone == "root":
            lk = sorted(((int(f), v["location"]) for f, v in tr.items() if "location" in v))
            if lk:
                loc = np.stack([_bezier_track(lk, c, frames) for c in range(3)], axis=1)
                # the cycle walks forward (0.79 m per loop): remove the drift so it loops in place
                first = np.array(lk[0][1]["values"], float)
                drift = np.array(lk[-1][1]["values"], float) - first
                loc = loc - first - (frames / n_keys_last)[:, None] * drift
                root_loc = loc @ B.T        # pose-bone location is in the bone's rest frame
    Q_src = np.empty_like(R_loc)
    for j in range(src.n_bones):
        p = src.parents[j]
        Q_src[:, j] = R_loc[:, j] if p < 0 else Q_src[:, p] @ R_loc[:, j]
    b = skel.n_bones
    Q = np.broadcast_to(np.eye(3), (n, b, 3, 3)).copy()
    mapped = np.zeros(b, bool)
    for s_name, t_name in mapping.items():
        if s_name in data and s_name not in unmapped and t_name in skel.names:
            k = skel.index(t_name)
            Q[:, k] = Q_src[:, src.index(s_name)]
            mapped[k] = True
    theta = local_angles(skel, Q, mapped)
    c = clamp_to_limits(skel, theta)
    clamped = float(np.mean(np.abs(c - theta)[:, mapped] > 1e-9)) if mapped.any() else 0.0
    return Motion(path.stem, c, float(fps), root_loc, skel.names, tuple(sorted(unmapped)), clamped)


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
