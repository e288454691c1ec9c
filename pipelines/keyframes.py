"""Keyframed motions: the text format, its parser and writer, and sampling at a frame rate.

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

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.motion import ROOT_TRACK, Motion, MotionError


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
