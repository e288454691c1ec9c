"""The tetrahedral mesh every stage shares.

Conventions (stable; later stages lean on them):
- ``X : (n, 3) float64`` rest positions, metres.
- ``T : (m, 4) int64`` tets, positively oriented (det[X1-X0, X2-X0, X3-X0] > 0).
- ``F : (k, 3) int64`` boundary triangles, outward normals.
- the first ``n_surface`` nodes are the surface vertices, in the order of the
  input surface (TetGen ``-Y``), so surface arrays index the mesh directly.

``boundary_faces`` is the one tet-boundary extraction (fem's box mesher, which cannot import
this package, takes the faces on the box's sides instead).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: outward faces of a positively oriented tet (0, 1, 2, 3): face i is opposite vertex i
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def face_keys(F: np.ndarray, n: int) -> np.ndarray:
    """(k,) int64 orientation-free key of each triangle (its sorted vertex triple)."""
    if n >= 2 ** 21:
        raise ValueError(f"{n} nodes exceed the 2^21 a face key can index")
    S = np.sort(F, axis=1).astype(np.int64)
    return (S[:, 0] << 42) | (S[:, 1] << 21) | S[:, 2]


def boundary_faces(T: np.ndarray) -> np.ndarray:
    """(k, 3) faces used by exactly one tet, outward for positively oriented ``T``."""
    faces = T[:, TET_FACES].reshape(-1, 3)
    key = face_keys(faces, int(T.max()) + 1)
    order = np.argsort(key, kind="stable")
    k = key[order]
    lone = np.ones(len(k), bool)
    same = k[1:] == k[:-1]
    lone[1:] &= ~same
    lone[:-1] &= ~same
    return faces[order[lone]]


@dataclass(frozen=True, eq=False)
class TetMesh:
    X: np.ndarray
    T: np.ndarray
    F: np.ndarray
    n_surface: int

    def __post_init__(self):
        X = np.ascontiguousarray(self.X, dtype=np.float64)
        T = np.ascontiguousarray(self.T, dtype=np.int64)
        F = np.ascontiguousarray(self.F, dtype=np.int64)
        if X.ndim != 2 or X.shape[1] != 3:
            raise ValueError(f"X must be (n, 3) float, got {X.shape}")
        if T.ndim != 2 or T.shape[1] != 4:
            raise ValueError(f"T must be (m, 4) int, got {T.shape}")
        if F.ndim != 2 or F.shape[1] != 3:
            raise ValueError(f"F must be (k, 3) int, got {F.shape}")
        if T.size and (T.min() < 0 or T.max() >= len(X)):
            raise ValueError(f"T indexes nodes outside [0, {len(X)})")
        if not 0 <= self.n_surface <= len(X):
            raise ValueError(f"n_surface={self.n_surface} outside [0, {len(X)}]")
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "T", T)
        object.__setattr__(self, "F", F)

    @property
    def n_nodes(self) -> int:
        return len(self.X)

    @property
    def n_tets(self) -> int:
        return len(self.T)

    def volumes(self) -> np.ndarray:
        """(m,) signed tet volumes."""
        e = self.X[self.T[:, 1:]] - self.X[self.T[:, :1]]
        return np.linalg.det(e) / 6.0

    def edges(self) -> np.ndarray:
        """(e, 2) unique undirected edges."""
        pairs = self.T[:, [0, 0, 0, 1, 1, 2, 1, 2, 3, 2, 3, 3]].reshape(-1, 2, 6).transpose(0, 2, 1)
        pairs = np.sort(pairs.reshape(-1, 2), axis=1)
        return np.unique(pairs, axis=0)

    def mean_edge_length(self) -> float:
        e = self.edges()
        return float(np.linalg.norm(self.X[e[:, 0]] - self.X[e[:, 1]], axis=1).mean())

    def save_npz(self, path, **fields) -> None:
        np.savez_compressed(path, X=self.X, T=self.T, F=self.F, n_surface=self.n_surface, **fields)

    @classmethod
    def load_npz(cls, path) -> tuple["TetMesh", dict]:
        with np.load(path) as d:
            mesh = cls(d["X"], d["T"], d["F"], int(d["n_surface"]))
            extra = {k: d[k] for k in d.files if k not in ("X", "T", "F", "n_surface")}
        return mesh, extra
