"""What a Newton solve takes and gives: its settings, its per-solve record, its result and errors."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..linear import method_for


class RigidModeError(ValueError):
    """The free dofs include a rigid motion with no stiffness: the solve is singular."""


@dataclass(frozen=True)
class NewtonSettings:
    """Newton and line-search controls.

    tol : force-scaled residual to stop at.
    max_iters : iteration cap.
    armijo : sufficient-decrease constant c in E(x + a dx) <= E(x) + c a g.dx.
    backtrack : step factor per backtrack; max_backtracks : then the step is rejected.
    linear : 'auto' | 'direct' | 'amg'; direct_max_dofs : 'auto' switches to AMG above it.
    amg_rtol : relative CG tolerance cap (tightened with the residual for a quadratic tail).
    line_search : False takes full (max_step-capped) steps.
    raise_on_failure : raise NewtonError (else return with converged False).
    force_scale : overrides potential.force_scale (N) when given.
    check_rigid_modes : verify before iterating that the held dofs remove every rigid mode.
    exact_below : below this residual use the exact (unprojected) Hessian of potentials that
        offer one (``hessian(x, project=False)``; ``has_exact_hessian``). Per-element PSD
        projection alters the Hessian wherever element blocks are indefinite (any compressed
        neo-Hookean element), which turns the tail linear; the exact global Hessian at a stable
        equilibrium is positive definite and restores the quadratic tail. A step from it that is
        not a descent direction falls back to the projected Hessian. 0 disables.
    exact_growth : an exact-Hessian step after which the residual is more than this factor larger
        is undone and the solve goes on with the projected Hessian. Far from the equilibrium
        (a larger ``exact_below``) an indefinite exact Hessian can still give a descent
        direction that slides along a soft mode (the energy falls while the residual grows by
        orders of magnitude, and the projected steps take many iterations to come back).
    energy_noise : relative rounding noise of the energy below which the Armijo test cannot
        decide: a step whose predicted gain and energy change are both below
        ``energy_noise * |E|`` is accepted when it lowers the gradient norm instead.
    keep_analysis : direct solves keep PARDISO's symbolic analysis across Hessians whose sparsity
        pattern lies inside the analysed one (contact pairs leaving), and analyse the union of
        the patterns when a pair arrives, so a contact solve mostly refactors numerically only
        (``fem.linear.PardisoFactor.refactor(superset=True)``).
    lagged_iterations : CG iterations the last factors get as a preconditioner before a direct
        solve refactors (``fem.linear.StepSolver``); None: the backend's default.
    precision : 'mixed' | 'double': direct solves with single-precision Cholesky factors refined
        in double precision (``fem.linear.PardisoFactor``; double-precision factors where
        single precision fails) or double-precision factors throughout.
    """
    tol: float = 1e-6
    max_iters: int = 50
    armijo: float = 1e-4
    backtrack: float = 0.5
    max_backtracks: int = 30
    linear: str = "auto"
    line_search: bool = True
    direct_max_dofs: int = 15000
    amg_rtol: float = 1e-4
    raise_on_failure: bool = True
    force_scale: float | None = None
    check_rigid_modes: bool = True
    exact_below: float = 1e-2
    exact_growth: float = 10.0
    precision: str = "mixed"
    energy_noise: float = 1e-10
    keep_analysis: bool = False
    lagged_iterations: int | None = None

    def __post_init__(self):
        if not self.tol > 0:
            raise ValueError(f"tol must be > 0, got {self.tol}")
        if self.max_iters < 1:
            raise ValueError(f"max_iters must be >= 1, got {self.max_iters}")
        if not 0 < self.armijo < 0.5:
            raise ValueError(f"armijo must be in (0, 0.5), got {self.armijo}")
        if not self.exact_growth >= 1:
            raise ValueError(f"exact_growth must be >= 1, got {self.exact_growth}")
        if not 0 < self.backtrack < 1:
            raise ValueError(f"backtrack must be in (0, 1), got {self.backtrack}")
        method_for(1, self.linear, self.direct_max_dofs)
        if not 0 <= self.energy_noise < 1e-3:
            raise ValueError(f"energy_noise must be in [0, 1e-3), got {self.energy_noise}")
        if self.precision not in ("mixed", "double"):
            raise ValueError(f"precision must be 'mixed' or 'double', got {self.precision!r}")


@dataclass
class SolveStats:
    """Per-solve record. residuals has one entry per evaluated iterate (iterations + 1)."""
    iterations: int = 0
    residuals: list = field(default_factory=list)
    energies: list = field(default_factory=list)
    line_search_steps: list = field(default_factory=list)
    step_sizes: list = field(default_factory=list)
    linear_iterations: list = field(default_factory=list)
    linear_solver: str = ""
    descent_fallbacks: int = 0
    exact_hessian_steps: int = 0
    exact_steps_undone: int = 0
    gradient_accepts: int = 0
    seconds: float = 0.0
    converged: bool = False
    message: str = ""
    force_scale: float = 0.0


@dataclass(frozen=True)
class SolveResult:
    x: np.ndarray
    stats: SolveStats


class NewtonError(RuntimeError):
    """A Newton solve that did not converge; ``.result`` holds the last iterate and its stats."""

    def __init__(self, message: str, result: SolveResult | None = None):
        super().__init__(message)
        self.result = result


class RoundoffStall(NewtonError):
    """The line search stalled where neither energy nor gradient can tell a better point:
    the tolerance is below the problem's round-off (a smaller time step does not help)."""
