"""BVH motion files: hierarchy, channels, and forward kinematics in the file's own frame.

A small reader (checked against ``bvhio`` on the shipped CMU clips): joint
names, parents, offsets and channel lists from ``HIERARCHY``; one row of
channel values per frame from ``MOTION``. Rotation channels are Euler angles
in degrees, applied in the order listed (``Zrotation Yrotation Xrotation``
means ``R = Rz Ry Rx``); a joint's world transform is its parent's times
``T(offset [+ position channels]) R``.

>>> clip = read_bvh("/work/shared/motions/cmu_13_30_jumping_jacks.bvh")  # doctest: +SKIP
>>> clip.n_frames, len(clip.names), clip.frame_time
(900, 31, 0.0083333)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class BvhError(ValueError):
    """A BVH file that cannot be used; names the line/frame/joint and the fix."""


@dataclass(frozen=True, eq=False)
class BvhClip:
    """A parsed BVH file.

    names : tuple of J joint names, parents first; parents : (J,) int64 (-1 root).
    offsets : (J, 3) float64 rest offset of each joint from its parent.
    end_offsets : (J, 3) float64 offset of the joint's End Site (NaN if none).
    channels : tuple of J tuples of channel names ("Xposition", "Zrotation", ...).
    motion : (F, C) float64 channel values per frame, C = total channels.
    frame_time : seconds per frame.
    """
    names: tuple
    parents: np.ndarray
    offsets: np.ndarray
    end_offsets: np.ndarray
    channels: tuple
    motion: np.ndarray
    frame_time: float
    path: str = ""

    @property
    def n_frames(self) -> int:
        return len(self.motion)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def channel_index(self) -> np.ndarray:
        """(J,) int64 first column of each joint's channels in ``motion``."""
        return np.cumsum([0] + [len(c) for c in self.channels])[:-1]


def read_bvh(path) -> BvhClip:
    """Parse a BVH file; NaN/unparsable values are errors naming the frame and joint."""
    path = Path(path)
    if not path.exists():
        raise BvhError(f"no BVH file {path}")
    lines = path.read_text().splitlines()
    names, parents, offsets, channels, ends = [], [], [], [], []
    stack: list[int] = []
    i, in_end = 0, False
    while i < len(lines):
        tok = lines[i].split()
        i += 1
        if not tok or tok[0] == "HIERARCHY":
            continue
        head = tok[0].upper()
        if head in ("ROOT", "JOINT"):
            if len(tok) < 2:
                raise BvhError(f"{path}:{i}: {tok[0]} without a name")
            parents.append(stack[-1] if stack else -1)
            names.append(" ".join(tok[1:]))
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            ends.append([np.nan] * 3)
        elif head == "END":
            in_end = True
        elif head == "{":
            if in_end:
                stack.append(-2)
            else:
                stack.append(len(names) - 1)
        elif head == "}":
            if not stack:
                raise BvhError(f"{path}:{i}: unbalanced '}}'")
            stack.pop()
        elif head == "OFFSET":
            v = [float(x) for x in tok[1:4]]
            if in_end:
                ends[stack[-2] if len(stack) > 1 else -1] = v
                in_end = False
            else:
                offsets[-1] = v
        elif head == "CHANNELS":
            n = int(tok[1])
            channels[-1] = tuple(tok[2:2 + n])
            if len(channels[-1]) != n:
                raise BvhError(f"{path}:{i}: CHANNELS {n} lists {len(channels[-1])} names")
        elif head == "MOTION":
            break
        else:
            raise BvhError(f"{path}:{i}: unexpected token {tok[0]!r} in HIERARCHY")
    if not names:
        raise BvhError(f"{path}: no ROOT joint in HIERARCHY")
    meta = {}
    while i < len(lines) and len(meta) < 2:
        tok = lines[i].split(":")
        i += 1
        if len(tok) == 2 and tok[0].strip().lower() in ("frames", "frame time"):
            meta[tok[0].strip().lower()] = tok[1].strip()
    if set(meta) != {"frames", "frame time"}:
        raise BvhError(f"{path}: MOTION needs 'Frames:' and 'Frame Time:' lines")
    n_frames, frame_time = int(meta["frames"]), float(meta["frame time"])
    C = sum(len(c) for c in channels)
    rows = [ln for ln in lines[i:] if ln.strip()]
    if len(rows) < n_frames:
        raise BvhError(f"{path}: header says {n_frames} frames, file has {len(rows)}")
    try:
        motion = np.array([r.split() for r in rows[:n_frames]], dtype=np.float64)
    except ValueError:
        bad = next(k for k, r in enumerate(rows[:n_frames]) if len(r.split()) != C
                   or not all(_isfloat(x) for x in r.split()))
        raise BvhError(f"{path}: frame {bad + 1} has {len(rows[bad].split())} values or a non-number, "
                       f"expected {C} numbers") from None
    if motion.shape != (n_frames, C):
        raise BvhError(f"{path}: frames have {motion.shape[1] if motion.ndim == 2 else '?'} values, "
                       f"the hierarchy declares {C} channels")
    clip = BvhClip(tuple(names), np.array(parents, np.int64), np.array(offsets, np.float64),
                   np.array(ends, np.float64), tuple(channels), motion, frame_time, str(path))
    check_finite(clip)
    return clip


def _isfloat(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def check_finite(clip: BvhClip) -> None:
    """Raise ``BvhError`` naming the first frame and joint with a NaN/inf channel."""
    bad = ~np.isfinite(clip.motion)
    if bad.any():
        f, c = np.argwhere(bad)[0]
        start = clip.channel_index()
        j = int(np.searchsorted(start, c, side="right") - 1)
        raise BvhError(f"{clip.path}: NaN/inf angle at frame {f + 1}, joint {clip.names[j]!r} "
                       f"(channel {clip.channels[j][c - start[j]]}); fix or drop the frame")


def axis_rotations(axis: str, deg: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations about "X", "Y" or "Z" by ``deg`` degrees."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i, j = {"X": (1, 2), "Y": (2, 0), "Z": (0, 1)}[axis]
    k = 3 - i - j
    R[..., k, k] = 1.0
    R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
    return R


def local_transforms(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local rotation (F, J, 3, 3) and translation (F, J, 3) of every joint."""
    F, J = clip.n_frames, len(clip.names)
    R = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
    t = np.broadcast_to(clip.offsets, (F, J, 3)).copy()
    start = clip.channel_index()
    for j, chans in enumerate(clip.channels):   # loop over joints; frames vectorised
        for k, ch in enumerate(chans):
            v = clip.motion[:, start[j] + k]
            kind, axis = ch[1:], ch[0].upper()
            if kind == "rotation":
                R[:, j] = R[:, j] @ axis_rotations(axis, v)
            elif kind == "position":
                t[:, j, "XYZ".index(axis)] = v + (0.0 if j == 0 else clip.offsets[j, "XYZ".index(axis)])
            else:
                raise BvhError(f"{clip.path}: joint {clip.names[j]!r} has unknown channel {ch!r}")
    return R, t


def world_transforms(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """World rotation (F, J, 3, 3) and joint position (F, J, 3), in the file's frame and units."""
    R, t = local_transforms(clip)
    GR, Gt = np.empty_like(R), np.empty_like(t)
    for j, p in enumerate(clip.parents):
        if p < 0:
            GR[:, j], Gt[:, j] = R[:, j], t[:, j]
        else:
            GR[:, j] = GR[:, p] @ R[:, j]
            Gt[:, j] = Gt[:, p] + np.einsum("fij,fj->fi", GR[:, p], t[:, j])
    return GR, Gt
