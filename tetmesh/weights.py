"""Skinning weights into the volume: a harmonic extension per bone (NOTES §5).

Each bone's weight solves the P1 Laplace equation on the tet mesh with the
surface weights as Dirichlet data (Cong et al. 2015). Constants are harmonic,
so the sum stays 1; P1 Laplacians of real meshes are not M-matrices, so small
negative weights appear and are clamped, then rows are renormalised. The
interior block is factored once and every bone is a right-hand side.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tetmesh.mesh import TetMesh

#: interior sizes above which "auto" uses pyamg instead of SuperLU
AMG_THRESHOLD = 300_000


@dataclass(frozen=True)
class WeightStats:
    """min_weight_raw: smallest interior weight before clamping; min_weight: after;
    max_sum_err: max |sum_b w - 1| over all nodes after renormalising; seconds:
    assembly + solve wall time; solver: 'splu' or 'amg'."""
    min_weight_raw: float
    min_weight: float
    max_sum_err: float
    seconds: float
    solver: str


def laplacian(mesh: TetMesh) -> sp.csr_matrix:
    """(n, n) P1 stiffness matrix K_ij = ∫ ∇φ_i·∇φ_j (scikit-fem, 1-point quadrature: exact for P1)."""
    from skfem import Basis, BilinearForm, ElementTetP1, MeshTet
    from skfem.helpers import dot, grad

    @BilinearForm
    def laplace(u, v, _):
        return dot(grad(u), grad(v))

    m = MeshTet(np.ascontiguousarray(mesh.X.T), np.ascontiguousarray(mesh.T.T), validate=False, sort_t=False)
    basis = Basis(m, ElementTetP1(), intorder=1)
    return laplace.assemble(basis).tocsr()


def harmonic_extension(mesh: TetMesh, U_surface: np.ndarray, solver: str = "auto",
                       K: sp.csr_matrix | None = None) -> tuple[np.ndarray, str]:
    """Discrete harmonic extension of surface values into the volume.

    Parameters
    ----------
    mesh : TetMesh; its first ``n_surface`` nodes carry the Dirichlet data.
    U_surface : (n_surface, c) float values on the surface nodes.
    solver : 'auto', 'splu' (factor once, all columns) or 'amg' (pyamg SA + CG per column).
    K : optional precomputed ``laplacian(mesh)``.

    Returns
    -------
    U : (n_nodes, c) float64, ``U[:n_surface] == U_surface``; and the solver used.
    """
    U_surface = np.asarray(U_surface, dtype=np.float64)
    squeeze = U_surface.ndim == 1
    U_surface = U_surface.reshape(len(U_surface), -1)
    ns, n = mesh.n_surface, mesh.n_nodes
    if len(U_surface) != ns:
        raise ValueError(f"U_surface has {len(U_surface)} rows, the mesh has {ns} surface nodes")
    if solver not in ("auto", "splu", "amg"):
        raise ValueError(f"solver must be 'auto', 'splu' or 'amg', got {solver!r}")
    if solver == "auto":
        solver = "amg" if n - ns > AMG_THRESHOLD else "splu"
    U = np.zeros((n, U_surface.shape[1]))
    U[:ns] = U_surface
    if n > ns:
        K = laplacian(mesh) if K is None else K
        A = K[ns:, ns:].tocsc()
        rhs = -(K[ns:, :ns] @ U_surface)
        live = np.flatnonzero(np.abs(U_surface).max(axis=0) > 0)  # zero data: zero harmonic
        if len(live):
            U[ns:, live] = _solve(A, rhs[:, live], solver)
    return (U[:, 0] if squeeze else U), solver


def _solve(A: sp.csc_matrix, B: np.ndarray, solver: str) -> np.ndarray:
    if solver == "splu":
        # K_II is SPD: a symmetric ordering, symmetric mode and no pivoting (not needed
        # for SPD) keep the fill well below COLAMD's
        lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
        return lu.solve(B)
    import pyamg
    ml = pyamg.smoothed_aggregation_solver(A.tocsr(), symmetry="symmetric")
    return np.column_stack([ml.solve(B[:, j], tol=1e-10, accel="cg", maxiter=500)
                            for j in range(B.shape[1])])


def propagate_weights(mesh: TetMesh, W_surface: np.ndarray, solver: str = "auto"
                      ) -> tuple[np.ndarray, WeightStats]:
    """Skinning weights at every node from the surface weights (NOTES §5).

    Parameters
    ----------
    mesh : TetMesh; the first ``n_surface`` nodes are the surface vertices.
    W_surface : (n_surface, b) nonnegative weights, rows summing to ~1.
    solver : see ``harmonic_extension``.

    Returns
    -------
    W : (n_nodes, b) float64, >= 0, rows sum to 1; stats : WeightStats.
    """
    t0 = time.perf_counter()
    W_surface = np.asarray(W_surface, dtype=np.float64)
    if W_surface.ndim != 2 or len(W_surface) != mesh.n_surface:
        raise ValueError(f"W_surface must be (n_surface={mesh.n_surface}, b), got {W_surface.shape}")
    if not np.all(np.isfinite(W_surface)) or W_surface.min() < 0:
        raise ValueError("W_surface must be finite and >= 0; clamp or fix the surface weights")
    s = W_surface.sum(axis=1)
    if s.min() <= 0:
        raise ValueError(f"{int((s <= 0).sum())} surface vertices have no weight on any bone; "
                         "assign them (e.g. nearest weighted vertex) before propagating")
    W, used = harmonic_extension(mesh, W_surface / s[:, None], solver)
    raw = float(W.min())
    W = np.maximum(W, 0.0)
    W /= W.sum(axis=1, keepdims=True)
    err = float(np.abs(W.sum(axis=1) - 1.0).max())
    return W, WeightStats(raw, float(W.min()), err, time.perf_counter() - t0, used)
