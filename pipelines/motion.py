"""A motion: a joint-angle sequence θ (F, b, 3) on a rig, with its root translation.

Every motion source (``pipelines.keyframes``, ``pipelines.walkcycle``, ``pipelines.retarget``,
``pipelines.poses.sweep``) returns a ``Motion``; ``pipelines.poses.motion`` finds one by name.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
