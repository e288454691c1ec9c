"""A synthetic quasistatic problem: a procedural two-bone bar with a UV layout
and a known nonlinear pose -> displacement map.

Used by the tests and by ``bench/qnn.py`` when no solved dataset exists yet.
The bar is closed (side + two caps) and its UV layout has a seam along the
side and a separate island per cap, so seam averaging is exercised.
The "quasistatic" displacement, in the lower bone's local skinning frame, is
a bulge on the inside of the elbow that grows with the bend (1 - cos), a
twist-driven tangential slide and a bend²-weighted three-lobed wrinkle, all
localised at the elbow: smooth but far from linear in the joint rotations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .data import write_quasistatic
from .skin import SkinRig, euler_matrices, local_frames, skinned_positions, world_displacements

BONES = ("upper", "lower")


@dataclass(frozen=True, eq=False)
class Surface:
    """A closed triangle surface with a UV layout.

    V : (n, 3) float64, F : (k, 3) int64 outward, N : (n, 3) unit rest normals,
    uv : (u, 2) float64, face_uv : (k, 3) int64.
    """
    V: np.ndarray
    F: np.ndarray
    N: np.ndarray
    uv: np.ndarray
    face_uv: np.ndarray


def bar_surface(resolution: int = 24, length: float = 0.4, radius: float = 0.05) -> Surface:
    """Cylinder along +x from 0 to ``length`` with capped ends; ``resolution``
    vertices around, rings spaced to keep the side quads roughly square."""
    m = int(resolution)
    s = max(2, int(round(m * length / (2 * np.pi * radius))))
    x = np.linspace(0.0, length, s + 1)
    phi = 2 * np.pi * np.arange(m) / m
    ring = np.stack([np.cos(phi), np.sin(phi)], 1)
    side = np.concatenate([np.full((s + 1, m, 1), x[:, None, None]),
                           radius * np.broadcast_to(ring, (s + 1, m, 2))], 2).reshape(-1, 3)
    n_side = len(side)
    V = np.concatenate([side, [[0.0, 0.0, 0.0], [length, 0.0, 0.0]]])
    c0, c1 = n_side, n_side + 1
    i, k = np.meshgrid(np.arange(s), np.arange(m), indexing="ij")
    a, b = i * m + k, (i + 1) * m + k
    c, d = (i + 1) * m + (k + 1) % m, i * m + (k + 1) % m
    F_side = np.concatenate([np.stack([a, c, b], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    kk = np.arange(m)
    F0 = np.stack([np.full(m, c0), (kk + 1) % m, kk], 1)
    F1 = np.stack([np.full(m, c1), s * m + kk, s * m + (kk + 1) % m], 1)
    F = np.concatenate([F_side, F0, F1]).astype(np.int64)
    # UV: the side unrolled with a seam column (m + 1 columns), caps as discs
    u = np.linspace(0.02, 0.98, m + 1)
    v = np.linspace(0.02, 0.62, s + 1)
    uv_side = np.stack(np.meshgrid(u, v), -1).reshape(-1, 2)          # (s+1)(m+1)
    col = lambda ii, kk_: ii * (m + 1) + kk_                          # noqa: E731
    fa, fb = col(i, k), col(i + 1, k)
    fc, fd = col(i + 1, k + 1), col(i, k + 1)
    FU_side = np.concatenate([np.stack([fa, fc, fb], -1), np.stack([fa, fd, fc], -1)]).reshape(-1, 3)
    n_uv_side = len(uv_side)
    caps = []
    for centre in ((0.25, 0.81), (0.75, 0.81)):
        caps.append(np.concatenate([np.asarray(centre) + 0.16 * ring, [centre]]))
    uv = np.concatenate([uv_side] + caps)
    o0, o1 = n_uv_side, n_uv_side + m + 1
    FU0 = np.stack([np.full(m, o0 + m), o0 + (kk + 1) % m, o0 + kk], 1)
    FU1 = np.stack([np.full(m, o1 + m), o1 + kk, o1 + (kk + 1) % m], 1)
    face_uv = np.concatenate([FU_side, FU0, FU1]).astype(np.int64)
    N = np.zeros_like(V)
    N[:n_side, 1:] = np.broadcast_to(ring, (s + 1, m, 2)).reshape(-1, 2)
    N[c0], N[c1] = (-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)
    return Surface(V, F, N, uv, face_uv)


def bar_rig(surface: Surface, length: float = 0.4) -> SkinRig:
    """Two bones ('upper' root at x=0, 'lower' at the elbow x=length/2),
    weights blending smoothly over the middle fifth of the bar."""
    t = np.clip((surface.V[:, 0] - 0.4 * length) / (0.2 * length), 0.0, 1.0)
    w1 = t * t * (3 - 2 * t)
    W = np.stack([1 - w1, w1], 1)
    return SkinRig(surface.V, W, np.array([-1, 0]), np.array([[0.0, 0, 0], [length / 2, 0, 0]]))


def bar_poses(P: int, seed: int = 0) -> np.ndarray:
    """Random poses (P, 2, 3): small root rotations, elbow bends up to ±1.2 rad
    about y and z and twists up to ±0.6 rad."""
    rng = np.random.default_rng(seed)
    theta = np.zeros((P, 2, 3))
    theta[:, 0] = rng.uniform(-0.3, 0.3, (P, 3))
    theta[:, 1] = rng.uniform(-1, 1, (P, 3)) * np.array([0.6, 1.2, 1.2])
    return theta


def bar_displacements(surface: Surface, theta: np.ndarray, length: float = 0.4,
                      amplitude: float = 0.02) -> np.ndarray:
    """The known pose -> local displacement map (P, n, 3) float64, metres."""
    R1 = euler_matrices(theta[:, 1])                                  # (P, 3, 3)
    axis = R1[:, :, 0]                                                # lower bone direction
    bend = 1.0 - axis[:, 0]                                           # 1 - cos(bend angle)
    q = axis[:, 1:]                                                   # bend direction (y, z)
    twist = np.arctan2(R1[:, 2, 1] - R1[:, 1, 2], R1[:, 1, 1] + R1[:, 2, 2])
    V, N = surface.V, surface.N
    g = np.exp(-((V[:, 0] - length / 2) / (0.12 * length)) ** 2)      # elbow localisation
    side = np.einsum("nk,pk->pn", N[:, 1:], q)                         # > 0 inside the bend
    phi = np.arctan2(V[:, 2], V[:, 1])
    normal = amplitude * g * (bend[:, None] * (0.5 + 2.0 * side) + 0.5 * bend[:, None] ** 2 * np.cos(3 * phi))
    tangent = np.cross(np.array([1.0, 0, 0]), N)                       # around the bar
    slide = 0.4 * amplitude * g * np.sin(twist)[:, None]
    return normal[..., None] * N + slide[..., None] * tangent


def bar_sensitivity(surface: Surface, theta: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d bar_displacements / d theta[p].ravel() (P, 6, n, 3) float64 by central differences
    of the closed form (step ``h`` rad: truncation and round-off both far below float32)."""
    P = len(theta)
    out = np.empty((P, theta[0].size, len(surface.V), 3))
    for c in range(theta[0].size):
        e = np.zeros(theta[0].size)
        e[c] = h
        e = e.reshape(theta[0].shape)
        out[:, c] = (bar_displacements(surface, theta + e) - bar_displacements(surface, theta - e)) / (2 * h)
    return out


def bar_dataset(path, poses: int = 256, resolution: int = 16, seed: int = 0, scene: str = "bar-synthetic",
                rig: str = "procedural-two-bone", qs_solve_s: float | None = None, sensitivity: bool = False):
    """Write a synthetic dataset of the bar (layout of ``qnn.data``) and return its path;
    ``sensitivity`` adds ``dd_local`` along all six angles (``bar_sensitivity``)."""
    surf = bar_surface(resolution)
    skin = bar_rig(surf)
    theta = bar_poses(poses, seed)
    A = skin.transforms(theta)
    x_skin = skinned_positions(A, surf.V)
    d = bar_displacements(surf, theta)
    R = local_frames(A)
    x_qs = x_skin + world_displacements(R, d)
    sens = dict(dd_local=bar_sensitivity(surf, theta), sens_columns=np.arange(theta[0].size)) if sensitivity else {}
    return write_quasistatic(path, scene=scene, rig=rig, bones=BONES, joints=BONES, theta=theta,
                             x_skin=x_skin, x_qs=x_qs, d_local=d, uv=surf.uv, face_uv=surf.face_uv,
                             F=surf.F, A_rot=R, qs_solve_s=qs_solve_s, **sens)
