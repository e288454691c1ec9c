"""Tet mesh quality: dihedral angles, radius-edge ratio, volumes, inversions.

The radius-edge ratio is circumradius / shortest edge, the measure TetGen's
``-q`` bounds (regular tet: sqrt(6)/4 = 0.612); dihedral angles in degrees
(regular tet: arccos(1/3) = 70.53).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tetmesh.mesh import TetMesh

_PAIRS = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def face_normals(X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(m, 4, 3) unit outward normals of each tet's faces (face i opposite vertex i),
    for positively oriented tets."""
    from tetmesh.mesh import TET_FACES
    P = X[T[:, TET_FACES]]                                # (m, 4, 3, 3)
    n = np.cross(P[:, :, 1] - P[:, :, 0], P[:, :, 2] - P[:, :, 0])
    return n / np.linalg.norm(n, axis=2, keepdims=True)


def dihedral_angles(X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(m, 6) interior dihedral angles (degrees): the angle at the edge shared by
    faces k and l is pi minus the angle between their outward normals."""
    n = face_normals(X, T)
    c = np.einsum("mij,mij->mi", n[:, _PAIRS[:, 0]], n[:, _PAIRS[:, 1]])
    return np.degrees(np.pi - np.arccos(np.clip(c, -1.0, 1.0)))


def radius_edge_ratios(X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(m,) circumradius / shortest edge length."""
    P = X[T]
    a, b, c = (P[:, i] - P[:, 0] for i in (1, 2, 3))
    num = (np.einsum("ij,ij->i", a, a)[:, None] * np.cross(b, c)
           + np.einsum("ij,ij->i", b, b)[:, None] * np.cross(c, a)
           + np.einsum("ij,ij->i", c, c)[:, None] * np.cross(a, b))
    R = np.linalg.norm(num, axis=1) / np.abs(2.0 * np.einsum("ij,ij->i", a, np.cross(b, c)))
    e = np.linalg.norm(P[:, _PAIRS[:, 0]] - P[:, _PAIRS[:, 1]], axis=2)
    return R / e.min(axis=1)


def quality(mesh: TetMesh) -> dict:
    """Summary of the mesh quality.

    Returns
    -------
    dict with ``tets, nodes, surface_nodes, min_dihedral_deg, max_dihedral_deg,
    radius_edge_max, radius_edge_mean, volume_min, volume_max, inverted``
    (tets with volume <= 0), plain Python numbers (JSON-ready).
    """
    vol = mesh.volumes()
    d = dihedral_angles(mesh.X, mesh.T)
    r = radius_edge_ratios(mesh.X, mesh.T)
    return {
        "tets": int(mesh.n_tets),
        "nodes": int(mesh.n_nodes),
        "surface_nodes": int(mesh.n_surface),
        "min_dihedral_deg": float(d.min()),
        "max_dihedral_deg": float(d.max()),
        "radius_edge_max": float(r.max()),
        "radius_edge_mean": float(r.mean()),
        "volume_min": float(vol.min()),
        "volume_max": float(vol.max()),
        "inverted": int((vol <= 0).sum()),
    }


def format_quality(q: dict) -> str:
    """A small two-column table of ``quality()`` numbers (extra keys are listed too)."""
    rows = [("tets", "tets"), ("nodes", "nodes"), ("surface nodes", "surface_nodes"),
            ("dihedral min (deg)", "min_dihedral_deg"), ("dihedral max (deg)", "max_dihedral_deg"),
            ("radius-edge max", "radius_edge_max"), ("radius-edge mean", "radius_edge_mean"),
            ("volume min (m^3)", "volume_min"), ("volume max (m^3)", "volume_max"),
            ("inverted tets", "inverted")]
    known = {k for _, k in rows}
    rows += [(k, k) for k in q if k not in known]
    fmt = lambda v: f"{v:d}" if isinstance(v, (int, np.integer)) else f"{v:.4g}"  # noqa: E731
    w = max(len(label) for label, _ in rows)
    return "\n".join(f"{label:<{w}}  {fmt(q[k]):>12}" for label, k in rows if k in q)


def write_quality(path, q: dict) -> Path:
    """Write ``q`` as JSON to ``path`` (conventionally ``quality.json`` beside the mesh)."""
    from tetmesh.io import atomic_write_text
    return atomic_write_text(Path(path), json.dumps(q, indent=2))
