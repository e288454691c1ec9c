"""Linear solves for Newton steps: sparse direct (MKL PARDISO, else SuperLU) or pyamg SA-CG.

``mkl`` loads PARDISO and picks MKL's threading layer; ``pardiso`` the factors (Cholesky in
double or mixed precision, LDL^T where a matrix may be indefinite); ``pool`` keeps idle handles
between solves on one mesh (the symbolic analysis is done once); ``factor`` chooses PARDISO or
SuperLU; ``amg`` is SA-CG with the rigid modes as near-nullspace; ``step`` is the policy of one
Newton solve (``StepSolver``: lagged factors as CG preconditioner within a fixed budget).
Without MKL everything falls back to SuperLU; ``direct_backend()`` and ``factorisation(A).name``
say which was used.
"""
from .amg import amg_solve, rigid_modes
from .errors import (LinearSolution, LinearSolveError, NotPositiveDefiniteError, PrecisionError,
                     canonical_csr, relative_residual)
from .factor import SuperLUFactor, direct_solve, factorisation
from .mkl import direct_backend, mkl_pardiso, one_thread
from .pardiso import PardisoFactor
from .pool import PARDISO_POOL, PardisoPool
from .step import StepSolver, method_for

__all__ = ["amg_solve", "rigid_modes", "LinearSolution", "LinearSolveError", "NotPositiveDefiniteError",
           "PrecisionError", "canonical_csr", "relative_residual", "SuperLUFactor", "direct_solve",
           "factorisation", "direct_backend", "mkl_pardiso", "one_thread", "PardisoFactor",
           "PARDISO_POOL", "PardisoPool", "StepSolver", "method_for"]
