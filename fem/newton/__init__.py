"""One generic Newton solver for any potential (quasistatic or backward-Euler sums).

``settings`` (NewtonSettings, SolveStats, SolveResult, errors), ``free_dofs`` (mask, rigid-mode
check, Hessian restriction), ``line_search`` (Armijo backtracking), ``solve`` (the loop).

Each iteration: assemble gradient and (PSD-projected) Hessian, solve on the free
dofs, check the step is a descent direction (else fall back to steepest
descent), cap the step by ``potential.max_step`` (contact CCD), backtrack
until the Armijo condition holds, and stop on the force-scaled residual

    r = max_i |g_i| over free dofs / f_scale,   f_scale = potential.force_scale

(for elasticity f_scale = (mu + lam) h^2: r is a strain-like number). A solve
that does not converge raises ``NewtonError`` (carrying the result) or, with
``raise_on_failure=False``, returns ``stats.converged = False``.
"""
from .free_dofs import Restriction, check_rigid_modes, free_mask
from .line_search import LineSearch, line_search
from .settings import NewtonError, NewtonSettings, RigidModeError, RoundoffStall, SolveResult, SolveStats
from .solve import STAGNATION_ITERS, newton

__all__ = ["newton", "NewtonSettings", "SolveStats", "SolveResult", "NewtonError", "RoundoffStall",
           "RigidModeError", "Restriction", "check_rigid_modes", "free_mask", "LineSearch", "line_search",
           "STAGNATION_ITERS"]
