"""Linear solves for Newton steps: sparse direct (SuperLU) or pyamg SA-CG.

Elasticity needs the six rigid-body modes as the near-nullspace ``B`` of
smoothed aggregation (NOTES §8). ``auto`` picks the direct solver up to
``direct_max_dofs`` unknowns (fast and exact on small systems) and AMG above.
Within one Newton solve ``StepSolver`` keeps the LU factors (direct) or the
AMG hierarchy of an earlier Hessian as the CG preconditioner for later ones
(their sparsity is identical and the values change slowly) and refactors /
rebuilds only when CG slows down: a factorisation or hierarchy setup costs
far more than a few preconditioned CG iterations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyamg
import scipy.sparse as sp
import scipy.sparse.linalg as spla


class LinearSolveError(RuntimeError):
    """A linear solve that failed (singular matrix, non-finite result)."""


@dataclass(frozen=True)
class LinearSolution:
    """dx : (k,) solution; iterations : CG iterations (0 for direct); method : 'direct' | 'amg';
    relative_residual : |A dx - b| / |b|."""
    dx: np.ndarray
    iterations: int
    method: str
    relative_residual: float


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


def method_for(n_dofs: int, requested: str, direct_max_dofs: int) -> str:
    """'direct' or 'amg' for a system of ``n_dofs`` unknowns."""
    if requested not in ("auto", "direct", "amg"):
        raise ValueError(f"linear solver must be 'auto', 'direct' or 'amg', got {requested!r}")
    if requested == "auto":
        return "direct" if n_dofs <= direct_max_dofs else "amg"
    return requested


def factorisation(A: sp.csr_matrix):
    """SuperLU factors of the SPD matrix A (symmetric ordering, no pivoting needed)."""
    try:
        return spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                         options=dict(SymmetricMode=True))
    except RuntimeError as e:
        raise LinearSolveError(
            f"direct factorisation failed ({e}): the stiffness matrix is singular; a rigid mode "
            f"is probably free — fix more nodes (Dirichlet) or add pin springs") from None


def direct_solve(A: sp.csr_matrix, b: np.ndarray, lu=None) -> LinearSolution:
    """Solve the SPD system A dx = b by SuperLU (``lu``: factors of A, computed when None)."""
    lu = factorisation(A) if lu is None else lu
    dx = lu.solve(b)
    if not np.isfinite(dx).all():
        raise LinearSolveError("direct solve returned NaN/inf: the stiffness matrix is singular or "
                               "ill-conditioned; check the Dirichlet set and the material")
    return LinearSolution(dx, 0, "direct", _relres(A, dx, b))


def amg_solve(A: sp.csr_matrix, b: np.ndarray, B: np.ndarray, rtol: float, maxiter: int = 500) -> LinearSolution:
    """Solve A dx = b by smoothed-aggregation AMG-preconditioned CG with near-nullspace B (k, 6)."""
    ml = pyamg.smoothed_aggregation_solver(A, B=B, symmetry="hermitian", max_coarse=300, coarse_solver="splu")
    res: list[float] = []
    dx = ml.solve(b, tol=rtol, accel="cg", maxiter=maxiter, residuals=res)
    if not np.isfinite(dx).all():
        raise LinearSolveError("AMG-CG returned NaN/inf: the stiffness matrix is singular or indefinite")
    return LinearSolution(dx, max(len(res) - 1, 0), "amg", _relres(A, dx, b))


def _relres(A, dx, b) -> float:
    nb = np.linalg.norm(b)
    return float(np.linalg.norm(A @ dx - b) / nb) if nb > 0 else 0.0


class StepSolver:
    """Linear solves of one Newton solve.

    'direct': SuperLU factors of the first Hessian, then CG on later Hessians preconditioned
    by those factors; refactor when CG needs more than ``lagged_max_iterations``.
    'amg': AMG-preconditioned CG with a reused hierarchy (rebuilt when CG needs more than
    ``rebuild_factor`` x the iterations it took right after the last build).

    Parameters
    ----------
    method : 'direct' | 'amg'.
    rebuild_factor : float; lagged_max_iterations : int; maxiter : CG cap.
    """

    def __init__(self, method: str, rebuild_factor: float = 2.0, lagged_max_iterations: int = 12,
                 maxiter: int = 500):
        if method not in ("direct", "amg"):
            raise ValueError(f"method must be 'direct' or 'amg', got {method!r}")
        self.method, self.rebuild_factor, self.maxiter = method, rebuild_factor, maxiter
        self.lagged_max_iterations = lagged_max_iterations
        self._ml = None
        self._lu = None
        self._base_iterations = 0
        self.builds = 0

    def solve(self, A: sp.csr_matrix, b: np.ndarray, B: np.ndarray | None, rtol: float) -> LinearSolution:
        """Solve A dx = b (A SPD (k, k), b (k,)) to relative residual ``rtol`` (exactly for a
        fresh factorisation); B (k, 6) near-nullspace for AMG."""
        if self.method == "direct":
            return self._direct(A, b, rtol)
        if self._ml is not None:
            sol = self._pcg(A, b, rtol)
            if sol is not None and sol.iterations <= self.rebuild_factor * max(self._base_iterations, 5):
                return sol
        self._ml = pyamg.smoothed_aggregation_solver(A, B=B, symmetry="hermitian", max_coarse=300,
                                                     coarse_solver="splu")
        self.builds += 1
        sol = self._pcg(A, b, rtol)
        if sol is None:
            raise LinearSolveError("AMG-preconditioned CG did not converge: the stiffness matrix is "
                                   "singular or indefinite (a free rigid mode?); use linear='direct' to check")
        self._base_iterations = sol.iterations
        return sol

    def _direct(self, A, b, rtol):
        if self._lu is not None:
            lu = self._lu
            M = spla.LinearOperator(A.shape, matvec=lambda v: lu.solve(np.ascontiguousarray(v)), dtype=float)
            sol = self._pcg(A, b, rtol, M, "direct", self.lagged_max_iterations)
            if sol is not None:
                return sol
        self._lu = factorisation(A)
        self.builds += 1
        return direct_solve(A, b, self._lu)

    def _pcg(self, A, b, rtol, M=None, method="amg", maxiter=None):
        count = [0]

        def step(_):
            count[0] += 1

        if M is None:
            M = self._ml.aspreconditioner(cycle="V")
        dx, info = spla.cg(A, b, rtol=rtol, maxiter=maxiter or self.maxiter, M=M, callback=step)
        if info != 0 or not np.isfinite(dx).all():
            return None
        return LinearSolution(dx, count[0], method, _relres(A, dx, b))
