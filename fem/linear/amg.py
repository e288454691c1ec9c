"""Smoothed-aggregation AMG-CG with the rigid-body modes as near-nullspace (NOTES §8)."""
from __future__ import annotations

import numpy as np
import pyamg
import scipy.sparse as sp

from .errors import LinearSolution, LinearSolveError, relative_residual


def rigid_modes(x: np.ndarray) -> np.ndarray:
    """(3n, 6) translations and infinitesimal rotations about the centroid of positions x (3n,) or (n, 3)."""
    p = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    p = p - p.mean(axis=0)
    n = len(p)
    B = np.zeros((n, 3, 6))
    B[:, [0, 1, 2], [0, 1, 2]] = 1.0
    # columns 3..5: e_k x p
    B[:, 1, 3], B[:, 2, 3] = -p[:, 2], p[:, 1]
    B[:, 0, 4], B[:, 2, 4] = p[:, 2], -p[:, 0]
    B[:, 0, 5], B[:, 1, 5] = -p[:, 1], p[:, 0]
    return B.reshape(3 * n, 6)


def amg_solve(A: sp.csr_matrix, b: np.ndarray, B: np.ndarray, rtol: float, maxiter: int = 500) -> LinearSolution:
    """Solve A dx = b by smoothed-aggregation AMG-preconditioned CG with near-nullspace B (k, 6)."""
    ml = pyamg.smoothed_aggregation_solver(A, B=B, symmetry="hermitian", max_coarse=300, coarse_solver="splu")
    res: list[float] = []
    dx = ml.solve(b, tol=rtol, accel="cg", maxiter=maxiter, residuals=res)
    if not np.isfinite(dx).all():
        raise LinearSolveError("AMG-CG returned NaN/inf: the stiffness matrix is singular or indefinite")
    return LinearSolution(dx, max(len(res) - 1, 0), "amg", relative_residual(A, dx, b))
