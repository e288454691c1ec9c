"""Direct factorisations: PARDISO when MKL is installed, else SuperLU; one direct solve."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import SINGULAR, LinearSolution, LinearSolveError, canonical_csr, relative_residual
from .mkl import mkl_pardiso
from .pardiso import PardisoFactor
from .pool import PARDISO_POOL


class SuperLUFactor:
    """SuperLU factors of the SPD matrix A (symmetric ordering, no pivoting needed)."""
    name = "superlu"

    def __init__(self, A: sp.spmatrix):
        try:
            self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options=dict(SymmetricMode=True))
        except RuntimeError as e:
            raise LinearSolveError(f"direct factorisation failed ({e}): {SINGULAR}") from None

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x (k,) with A x = b (k,)."""
        return self._lu.solve(b)


def factorisation(A: sp.csr_matrix, reuse=None, spd: bool = False, single: bool = False,
                  superset: bool = False):
    """Factors of the symmetric (k, k) matrix A with ``.solve(b)`` and ``.name``: PARDISO when MKL
    is installed and every diagonal entry is nonzero (PARDISO needs stored diagonals; a zero one
    means a dof with no stiffness, which SuperLU reports as singular), else SuperLU.

    ``spd``: A is expected positive definite: PARDISO's Cholesky (NotPositiveDefiniteError if it
    is not); else LDL^T. ``single`` (with ``spd``): mixed-precision Cholesky (``PardisoFactor``;
    ignored by SuperLU). ``reuse``: earlier factors (of any matrix) to overwrite; a
    ``PardisoFactor`` of the same kind is refactored in place, keeping its symbolic analysis when
    A has the same sparsity pattern (else an idle pooled handle with A's pattern is used).
    ``superset``: also keep an analysis whose pattern contains A's, and grow it to the union
    otherwise (``PardisoFactor.refactor``)."""
    if mkl_pardiso() is not None and A.shape[0] > 0 and np.all(A.diagonal() != 0):
        A = canonical_csr(A)
        single = bool(single and spd)
        if isinstance(reuse, PardisoFactor) and reuse.spd == spd and reuse.single == single:
            return reuse.refactor(A, superset)
        pooled = PARDISO_POOL.take(A, spd, single, superset)
        PARDISO_POOL.give(reuse)              # the other kind's handle waits for its next use
        return pooled.refactor(A, superset) if pooled is not None else PardisoFactor(A, spd=spd, single=single)
    return SuperLUFactor(A)



def direct_solve(A: sp.csr_matrix, b: np.ndarray, lu=None) -> LinearSolution:
    """Solve the SPD system A dx = b by ``factorisation`` (``lu``: factors of A, computed when None)."""
    lu = factorisation(A) if lu is None else lu
    dx = lu.solve(b)
    if not np.isfinite(dx).all():
        raise LinearSolveError("direct solve returned NaN/inf: the stiffness matrix is singular or "
                               "ill-conditioned; check the Dirichlet set and the material")
    return LinearSolution(dx, 0, "direct", relative_residual(A, dx, b))
