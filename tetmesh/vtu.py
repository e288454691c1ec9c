"""The tet mesh with per-node fields as a VTK ``.vtu`` file (open it in ParaView)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tetmesh.mesh import TetMesh


def point_data(mesh: TetMesh, point_fields: dict) -> dict[str, np.ndarray]:
    """Validated VTK point arrays: (n,) or (n, c) each; bools become uint8."""
    out = {}
    for name, a in point_fields.items():
        a = np.asarray(a)
        if a.ndim not in (1, 2) or len(a) != mesh.n_nodes:
            raise ValueError(f"point field '{name}' must be (n_nodes={mesh.n_nodes},) or "
                             f"(n_nodes, c), got {a.shape}")
        if a.dtype == bool:
            a = a.astype(np.uint8)
        elif a.dtype.kind not in "iuf":
            raise ValueError(f"point field '{name}' must be numeric or bool, got {a.dtype}")
        out[str(name)] = np.ascontiguousarray(a)
    return out


def skinning_fields(W: np.ndarray, names, *, kinematic=None, pinned_bone=None, top: int = 8) -> dict:
    """The usual fields: ``weights`` (n, b) as one array, ``dominant_bone`` id,
    ``w_<bone>`` for the ``top`` bones with the largest weight anywhere, and the
    ``kinematic`` flag / ``pinned_bone`` id (-1 = free) when given."""
    W = np.asarray(W, dtype=np.float64)
    f = {"weights": W, "dominant_bone": W.argmax(axis=1).astype(np.int32)}
    for j in np.argsort(-W.max(axis=0))[:top]:
        f[f"w_{names[j]}"] = W[:, j]
    if kinematic is not None:
        f["kinematic"] = np.asarray(kinematic, bool)
    if pinned_bone is not None:
        f["pinned_bone"] = np.asarray(pinned_bone, np.int32)
        f["pinned"] = np.asarray(pinned_bone) >= 0
    return f


def write_vtu(path, mesh: TetMesh, point_fields: dict) -> None:
    """Write ``mesh`` and ``point_fields`` {name: (n,) or (n, c) array} to ``path``.

    The file is written under a temporary name and renamed, so a failed write
    leaves nothing behind.
    """
    import meshio
    path = Path(path)
    data = point_data(mesh, point_fields)
    m = meshio.Mesh(mesh.X, [("tetra", mesh.T)], point_data=data)
    tmp = path.with_name(path.name + ".tmp.vtu")
    try:
        meshio.write(tmp, m, file_format="vtu")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
