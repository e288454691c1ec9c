"""Errors and the result record of the linear solves of Newton steps."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

class LinearSolveError(RuntimeError):
    """A linear solve that failed (singular matrix, non-finite result)."""


class NotPositiveDefiniteError(LinearSolveError):
    """A Cholesky factorisation of a matrix that is not positive definite (an exact Hessian
    away from a stable equilibrium)."""


class PrecisionError(LinearSolveError):
    """Single-precision factors too inaccurate for the matrix: iterative refinement in double
    precision did not reach its tolerance (an ill-conditioned matrix); factor in double."""


@dataclass(frozen=True)
class LinearSolution:
    """dx : (k,) solution; iterations : CG iterations (0 for direct); method : 'direct' | 'amg';
    relative_residual : |A dx - b| / |b|."""
    dx: np.ndarray
    iterations: int
    method: str
    relative_residual: float


SINGULAR = ("the stiffness matrix is singular; a rigid mode is probably free — fix more nodes "
            "(Dirichlet) or add pin springs")


def canonical_csr(A) -> sp.csr_matrix:
    """A as CSR with sorted indices and no duplicates (comparable sparsity patterns)."""
    A = sp.csr_matrix(A)
    if not A.has_canonical_format:
        A = A.copy()
        A.sum_duplicates()
    return A


def relative_residual(A, dx: np.ndarray, b: np.ndarray) -> float:
    """|A dx - b| / |b| (0 for b = 0)."""
    nb = np.linalg.norm(b)
    return float(np.linalg.norm(A @ dx - b) / nb) if nb > 0 else 0.0
