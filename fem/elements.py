"""Linear (P1) tetrahedra: rest shapes, volumes and basis-function gradients.

For a tet with rest corners X0..X3 and deformed corners x0..x3 the
deformation gradient is F = Ds Dm^{-1} (Ds, Dm: edge matrices
[x1-x0, x2-x0, x3-x0]); equivalently F = sum_a x_a ⊗ G_a with G_a the constant
gradient of the P1 basis function of corner a. Everything here is computed
once per mesh and reused by every energy, gradient and Hessian evaluation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


class DegenerateElementError(ValueError):
    """A rest element with (near) zero or negative volume."""


@dataclass(frozen=True, eq=False)
class Elements:
    """Precomputed rest-shape data of a tet mesh.

    Attributes
    ----------
    T : (m, 4) int64 tets.
    volumes : (m,) float64 rest volumes (> 0).
    Dm_inv : (m, 3, 3) float64 inverse rest edge matrices.
    gradients : (m, 4, 3) float64 P1 basis gradients G_a (rows sum to zero).
    n_nodes : int
    """
    T: np.ndarray
    volumes: np.ndarray
    Dm_inv: np.ndarray
    gradients: np.ndarray
    n_nodes: int

    @property
    def n_tets(self) -> int:
        return len(self.T)


def rest_elements(X: np.ndarray, T: np.ndarray, min_relative_volume: float = 1e-10) -> Elements:
    """Rest-shape data for tets ``T`` on rest nodes ``X``.

    Parameters
    ----------
    X : (n, 3) float64 rest positions.
    T : (m, 4) int tets, positively oriented.
    min_relative_volume : float
        An element is degenerate when its volume is below this fraction of
        (mean edge length)^3 / 6.

    Raises
    ------
    DegenerateElementError
        zero-volume or inverted rest element (names the first few).
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    T = np.ascontiguousarray(T, dtype=np.int64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"X must be (n, 3) float, got {X.shape}")
    if T.ndim != 2 or T.shape[1] != 4:
        raise ValueError(f"T must be (m, 4) int, got {T.shape}")
    if len(T) == 0:
        raise ValueError("T is empty: a mesh needs at least one tet")
    if T.min() < 0 or T.max() >= len(X):
        raise ValueError(f"T indexes nodes outside [0, {len(X)}): fix the connectivity")
    if not np.isfinite(X).all():
        raise ValueError("X contains NaN/inf rest positions")
    Dm = np.transpose(X[T[:, 1:]] - X[T[:, :1]], (0, 2, 1))  # columns are edges
    volumes = np.linalg.det(Dm) / 6.0
    edge = np.linalg.norm(Dm, axis=1).mean()
    bad = np.flatnonzero(volumes <= min_relative_volume * edge**3 / 6.0)
    if bad.size:
        raise DegenerateElementError(
            f"{bad.size} rest tet(s) have zero or negative volume (first: {bad[:5].tolist()}, "
            f"volumes {volumes[bad[:5]].tolist()}); remove slivers or fix the orientation "
            f"(swap two corners) before building the FEM model")
    Dm_inv = np.linalg.inv(Dm)
    # G_a for a = 1..3 are the rows of Dm^{-1}; G_0 = -(G_1 + G_2 + G_3).
    G = np.empty((len(T), 4, 3))
    G[:, 1:] = Dm_inv
    G[:, 0] = -Dm_inv.sum(axis=1)
    return Elements(T=T, volumes=volumes, Dm_inv=Dm_inv, gradients=G, n_nodes=len(X))


def deformation_gradients(elements: Elements, x: np.ndarray) -> np.ndarray:
    """(m, 3, 3) deformation gradients F = sum_a x_a ⊗ G_a for positions ``x`` (n, 3) or (3n,)."""
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
    return _deformation_gradients(x, elements.T, elements.gradients)


def nodal_forces(elements: Elements, P: np.ndarray) -> np.ndarray:
    """(m, 4, 3) element gradient blocks V P G_a^T of the energy sum V Psi(F), given P (m, 3, 3)."""
    return elements.volumes[:, None, None] * np.einsum("maj,mij->mai", elements.gradients, P, optimize=False)


def assembled_forces(elements: Elements, P: np.ndarray) -> np.ndarray:
    """(3n,) gradient sum_e V_e P_e G_a^T scattered to the nodes, given P (m, 3, 3)."""
    return _assembled_forces(np.ascontiguousarray(P), elements.T, elements.gradients,
                             elements.volumes, elements.n_nodes).ravel()


@numba.njit(cache=True)
def _deformation_gradients(x, T, G):
    m = T.shape[0]
    F = np.zeros((m, 3, 3))
    for e in range(m):
        for a in range(4):
            n = T[e, a]
            for i in range(3):
                xi = x[n, i]
                for j in range(3):
                    F[e, i, j] += xi * G[e, a, j]
    return F


@numba.njit(cache=True)
def _assembled_forces(P, T, G, vol, n_nodes):
    f = np.zeros((n_nodes, 3))
    for e in range(T.shape[0]):
        for a in range(4):
            n = T[e, a]
            for i in range(3):
                f[n, i] += vol[e] * (P[e, i, 0] * G[e, a, 0] + P[e, i, 1] * G[e, a, 1] + P[e, i, 2] * G[e, a, 2])
    return f
