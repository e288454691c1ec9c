"""Pictures a person would rather look at than read: shaded surfaces and a
cut-away of the tet mesh, drawn with matplotlib (no screen needed).

Surfaces are projected orthographically and painted back to front with
Lambert shading, which is faster and more predictable than mplot3d for
10^4-10^5 triangles.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402

from tetmesh.mesh import boundary_faces  # noqa: E402


def view_basis(up: np.ndarray, azimuth_deg: float = 0.0) -> np.ndarray:
    """(3, 3) rows: screen-right, screen-up, towards-viewer, for a camera
    looking horizontally at the object with ``up`` vertical."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    ref = np.array([0.0, 1.0, 0.0]) if abs(up[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
    fwd = ref - up * (ref @ up)
    fwd /= np.linalg.norm(fwd)
    a = np.radians(azimuth_deg)
    right0 = np.cross(up, fwd)
    fwd = np.cos(a) * fwd + np.sin(a) * right0
    right = np.cross(up, fwd)
    return np.stack([right, up, fwd])


def draw_surface(ax, V: np.ndarray, F: np.ndarray, colors: np.ndarray, basis: np.ndarray,
                 light: np.ndarray | None = None) -> None:
    """Paint triangles ``F (k, 3)`` of ``V (n, 3)`` with per-face RGB ``colors
    (k, 3)`` in [0, 1], Lambert-shaded, back to front, on a 2-D axis."""
    P = V @ basis.T                                   # (n, 3) screen coords + depth
    tri = P[F]                                        # (k, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-30
    light = np.array([0.3, 0.5, 1.0]) if light is None else light
    light = light / np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.abs(n @ light)
    order = np.argsort(tri[:, :, 2].mean(axis=1))     # far first
    fc = np.clip(colors[order] * shade[order, None], 0, 1)
    pc = PolyCollection(tri[order, :, :2], facecolors=fc, edgecolors=fc, linewidths=0.2)
    ax.add_collection(pc)
    ax.set_xlim(P[:, 0].min(), P[:, 0].max())
    ax.set_ylim(P[:, 1].min(), P[:, 1].max())
    ax.set_aspect("equal")
    ax.axis("off")


def cutaway(X: np.ndarray, T: np.ndarray, normal: np.ndarray, offset: float | None = None) -> np.ndarray:
    """Boundary faces of the tets whose centroid lies behind the plane
    ``normal · x = offset`` (default: through the centroid): the cut surface
    shows the interior elements."""
    c = X[T].mean(axis=1) @ normal
    if offset is None:
        offset = float(np.median(c))
    return boundary_faces(T[c <= offset])


def section_normal(V: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Normal of the vertical section plane through the body's widest
    horizontal direction (a coronal cut for a standing body)."""
    ext = np.ptp(V, axis=0) * (1.0 - np.abs(up))
    n = np.zeros(3)
    n[[i for i in range(3) if i != int(np.argmax(ext)) and abs(up[i]) < 0.5][0]] = 1.0
    return n if view_basis(up)[2] @ n > 0 else -n


def up_axis(V: np.ndarray) -> np.ndarray:
    """The coordinate axis along which ``V`` is tallest (a standing body)."""
    e = np.zeros(3)
    e[int(np.argmax(np.ptp(V, axis=0)))] = 1.0
    return e


def model_picture(model, path: Path, theta: np.ndarray | None = None) -> Path:
    """Three panels: the skinned region surface in a pose (coloured by
    dominant bone), the rest surface, and a cut-away of the tet mesh with
    kinematic nodes highlighted. Returns ``path``."""
    mesh, W = model.mesh, model.W
    if theta is None:
        from tetmesh.rig import random_poses
        joints = model.scene.poses.joints or tuple(
            n for n, w in zip(model.skeleton.names, W.max(axis=0)) if w > 0.5)[:4]
        theta = random_poses(model.skeleton, 1, joints, 0.8, seed=3)
    xs = model.skin(theta)[0]
    cmap = plt.get_cmap("tab10")
    dom = W[: mesh.n_surface].argmax(axis=1)
    fcol = np.asarray(cmap(dom[mesh.F[:, 0]] % 10))[:, :3]
    up = up_axis(mesh.X) if model.scene.character.source == "anny" else np.array([0.0, 0.0, 1.0])
    basis = view_basis(up, azimuth_deg=20.0)
    fig, axes = plt.subplots(1, 3, figsize=(15, 6), dpi=110)
    draw_surface(axes[0], xs, mesh.F, fcol, basis)
    axes[0].set_title("skinned (LBS), a sample pose\ncolour = dominant bone")
    draw_surface(axes[1], mesh.X, mesh.F, fcol, basis)
    axes[1].set_title(f"rest surface: {mesh.n_surface} vertices\n{len(mesh.F)} triangles")
    cut = cutaway(mesh.X, mesh.T, section_normal(mesh.X, up))
    kin = model.kinematic[cut].mean(axis=1) > 0.5
    ccol = np.where(kin[:, None], [[0.85, 0.25, 0.2]], [[0.75, 0.75, 0.8]])
    draw_surface(axes[2], mesh.X, cut, ccol, basis)
    axes[2].set_title(f"tet mesh cut-away: {mesh.n_tets} tets\nred = kinematic (bone-pinned / cap) nodes")
    fig.suptitle(f"scene '{model.scene.name}'", fontsize=14)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
