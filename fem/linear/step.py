"""The step-solver policy of one Newton solve: which solver, when to refactor or rebuild."""
from __future__ import annotations

import numpy as np
import pyamg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import LinearSolution, LinearSolveError, NotPositiveDefiniteError, PrecisionError, relative_residual
from .factor import direct_solve, factorisation
from .pool import PARDISO_POOL


def method_for(n_dofs: int, requested: str, direct_max_dofs: int) -> str:
    """'direct' or 'amg' for a system of ``n_dofs`` unknowns."""
    if requested not in ("auto", "direct", "amg"):
        raise ValueError(f"linear solver must be 'auto', 'direct' or 'amg', got {requested!r}")
    if requested == "auto":
        return "direct" if n_dofs <= direct_max_dofs else "amg"
    return requested


class StepSolver:
    """Linear solves of one Newton solve.

    'direct': factors (``factorisation``) of the first Hessian, then CG on later Hessians
    preconditioned by those factors, within a fixed budget of ``lagged_iterations`` CG iterations
    (default ``LAGGED_ITERATIONS`` of the factors' backend: about what a numeric refactorisation
    costs in preconditioned solves); past that it refactors, and every later step of the solve
    refactors directly. The budget is a count, never a timing: the iterates do not depend on the
    machine's load.
    'amg': AMG-preconditioned CG with a reused hierarchy (rebuilt when CG needs more than
    ``rebuild_factor`` x the iterations it took right after the last build).

    Parameters
    ----------
    method : 'direct' | 'amg'.
    rebuild_factor : float; lagged_iterations : int or None (the backend's default); maxiter : CG cap.
    precision : 'mixed' (Cholesky factors in single precision, refined in double: see
        ``PardisoFactor``; the solve falls back to double-precision factors for good once a
        single-precision factorisation or refinement fails) | 'double'.
    superset : keep PARDISO's symbolic analysis for Hessians whose pattern lies inside the
        analysed one, growing it to the union otherwise (contact pairs that come and go).
    """
    # lagged-CG budget by backend: a PARDISO numeric refactorisation costs a few of its solves,
    # SuperLU's many more, so SuperLU iterates longer before refactoring
    LAGGED_ITERATIONS = {"pardiso": 5, "superlu": 12}
    RETRY_ITERATIONS = 3     # a caller-requested lagged retry after an overrun
    def __init__(self, method: str, rebuild_factor: float = 2.0, lagged_iterations: int | None = None,
                 maxiter: int = 500, precision: str = "mixed", superset: bool = False):
        if method not in ("direct", "amg"):
            raise ValueError(f"method must be 'direct' or 'amg', got {method!r}")
        if precision not in ("mixed", "double"):
            raise ValueError(f"precision must be 'mixed' or 'double', got {precision!r}")
        self.precision = precision
        self.superset = bool(superset)
        self._single_failed = False
        self.method, self.rebuild_factor, self.maxiter = method, rebuild_factor, maxiter
        self.lagged_iterations = lagged_iterations
        self._ml = None
        self._lu = None
        self._base_iterations = 0
        self.builds = 0
        self._lagged_failed = False
        self._exact_indefinite = False

    def solve(self, A: sp.csr_matrix, b: np.ndarray, B: np.ndarray | None, rtol: float,
              definite: bool = True, lagged: bool = False) -> LinearSolution:
        """Solve A dx = b (A symmetric (k, k), b (k,)) to relative residual ``rtol`` (exactly for a
        fresh factorisation); B (k, 6) near-nullspace for AMG.

        ``definite``: A is positive definite by construction (a PSD-projected Hessian with the
        rigid modes held). Every matrix is factored by Cholesky first, by LDL^T where that
        fails; an exact Hessian (``definite`` False) that Cholesky rejected once goes straight
        to LDL^T for the rest of the solve. An indefinite exact Hessian still gives a usable
        Newton direction often enough (Newton checks descent), and refusing it would trade the
        quadratic tail for a linear one.

        ``lagged``: try CG preconditioned by the current factors even after lagged CG has run
        over budget in this solve (the caller knows A is close to the factored matrix: the
        second of two consecutive exact-Hessian steps)."""
        if self.method == "direct":
            return self._direct(A, b, rtol, definite, lagged)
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

    def lagged_budget(self) -> int:
        """CG iterations lagged factors get before the solver refactors (fixed, stated)."""
        if self.lagged_iterations is not None:
            return int(self.lagged_iterations)
        return self.LAGGED_ITERATIONS[getattr(self._lu, "name", "pardiso")]

    def close(self) -> None:
        """Give the factors back to the pool for the next solve with this pattern (``PARDISO_POOL``)."""
        PARDISO_POOL.give(self._lu)
        self._lu = None

    def _direct(self, A, b, rtol, definite=True, lagged=False):
        lu = self._lu
        budget = self.lagged_budget()
        if lagged and self._lagged_failed:
            budget = min(self.RETRY_ITERATIONS, budget)
        if lu is not None and getattr(lu, "valid", True) and budget >= 1 and (lagged or not self._lagged_failed):
            # single-precision factors precondition unrefined: CG does the refining
            apply = ((lambda v: lu.solve(np.ascontiguousarray(v), refine=False))
                     if getattr(lu, "single", False) else (lambda v: lu.solve(np.ascontiguousarray(v))))
            M = spla.LinearOperator(A.shape, matvec=apply, dtype=float)
            sol = self._pcg(A, b, rtol, M, "direct", budget)
            if sol is not None:
                return sol
            # the Hessians drift further from the factors as Newton proceeds: once lagged CG
            # runs over budget, refactor every later step of this solve instead of trying again
            self._lagged_failed = True
        # PARDISO factors are refactored in place: the Hessians of one Newton solve share their
        # sparsity pattern, so the symbolic analysis of the first one is reused
        self._factor(A, definite)
        self.builds += 1
        try:
            return direct_solve(A, b, self._lu)
        except PrecisionError:           # too ill-conditioned for single precision: double from now on
            self._single_failed = True
            self._factor(A, definite)
            return direct_solve(A, b, self._lu)

    def _factor(self, A, definite):
        """Factor A into self._lu: Cholesky (single precision first under 'mixed'), then LDL^T.

        A projected Hessian (``definite``) that single-precision Cholesky rejects is positive
        definite all the same (round-off of an ill-conditioned matrix): double Cholesky next, and
        single precision is not tried again in this solve. An exact Hessian that Cholesky rejects
        is taken as indefinite: LDL^T, for the rest of the solve too."""
        spd = definite or not self._exact_indefinite
        single = spd and self.precision == "mixed" and not self._single_failed
        kinds = ([(True, True)] if single else []) + ([(True, False)] if spd and (definite or not single) else [])
        for chol, one in kinds:
            try:
                self._lu = factorisation(A, reuse=self._lu, spd=chol, single=one, superset=self.superset)
                return
            except NotPositiveDefiniteError:
                if one and definite:
                    self._single_failed = True
        self._exact_indefinite = self._exact_indefinite or not definite
        self._lu = factorisation(A, reuse=self._lu, spd=False, superset=self.superset)

    def _pcg(self, A, b, rtol, M=None, method="amg", maxiter=None):
        count = [0]

        def step(_):
            count[0] += 1

        if M is None:
            M = self._ml.aspreconditioner(cycle="V")
        dx, info = spla.cg(A, b, rtol=rtol, maxiter=maxiter or self.maxiter, M=M, callback=step)
        if info != 0 or not np.isfinite(dx).all():
            return None
        return LinearSolution(dx, count[0], method, relative_residual(A, dx, b))
