"""The anny walk cycle(s): Blender fcurves on the ``default`` rig's bones
(``<anny>/data/mpfb2/walkcycles/*.json``), transferred to the scene rig by world rotations.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipelines.motion import Motion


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
