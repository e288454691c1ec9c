"""One generic Newton solver for any potential (quasistatic or backward-Euler sums).

Each iteration: assemble gradient and (PSD-projected) Hessian, solve on the free
dofs, check the step is a descent direction (else fall back to steepest
descent), cap the step by ``potential.max_step`` (contact CCD), backtrack
until the Armijo condition holds, and stop on the force-scaled residual

    r = max_i |g_i| over free dofs / f_scale,   f_scale = potential.force_scale

(for elasticity f_scale = (mu + lam) h^2: r is a strain-like number). A solve
that does not converge raises ``NewtonError`` (carrying the result) or, with
``raise_on_failure=False``, returns ``stats.converged = False``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .linear import LinearSolveError, StepSolver, method_for, rigid_modes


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


def _free_mask(fixed, n_dofs):
    if fixed is None:
        return np.ones(n_dofs, dtype=bool)
    fixed = np.asarray(fixed)
    if fixed.dtype != bool or fixed.shape != (n_dofs,):
        raise ValueError(f"fixed must be a (3n,) = ({n_dofs},) bool mask, got {fixed.dtype} {fixed.shape}")
    return ~fixed


def _check_rigid_modes(potential, x, free):
    """Raise RigidModeError when the fixed dofs and pinned nodes leave a rigid motion free.

    Kinematic test, independent of the stress state: some rigid velocity field must be
    nonzero on the held dofs for each of the six rigid modes (rank of their rows = 6)."""
    if getattr(potential, "anchors", False):
        return
    n = len(x)
    held = ~free.copy()
    pins = np.asarray(getattr(potential, "anchor_nodes", np.zeros(0, dtype=np.int64)), dtype=np.int64)
    if pins.size:
        held.reshape(n, 3)[pins] = True
    if not held.any():
        raise RigidModeError(
            "no fixed dofs and no pin springs: the body can translate and rotate freely and the "
            "equilibrium is not unique; fix some nodes (fixed mask) or add PinSprings")
    R = rigid_modes(x)
    R[:, 3:] /= max(np.abs(R[:, 3:]).max(), 1e-300)     # rotations to unit scale
    s = np.linalg.svd(R[held], compute_uv=False)
    if s.size < 6 or s[-1] <= 1e-8 * s[0]:
        free_modes = 6 - int((s > 1e-8 * s[0]).sum())
        raise RigidModeError(
            f"the fixed dofs and pinned nodes leave {free_modes} rigid motion(s) free (e.g. a rotation "
            f"about fixed nodes that are collinear or a single point, or a translation along an "
            f"unfixed axis); fix or pin at least three non-collinear nodes in all axes")


class _Restriction:
    """H[free][:, free] (the Hessian on the free dofs) for a sequence of Hessians.

    The Hessians of one solve share their sparsity pattern: the positions of the free-free
    entries in H.data are found once (fancy indexing of the entry numbers) and later
    restrictions gather the values only, reusing the same index arrays (so the factorisation
    sees an identical pattern). A Hessian with another pattern is restricted afresh."""

    def __init__(self, free):
        self.free = free
        self._key = None

    def __call__(self, H):
        H = H.tocsr()
        if self.free.all():
            return H
        if not H.has_canonical_format:   # duplicates would break the entry numbering
            H = H.copy()
            H.sum_duplicates()
        if not (self._key is not None and np.array_equal(H.indptr, self._key[0])
                and np.array_equal(H.indices, self._key[1])):
            entry = sp.csr_matrix((np.arange(1, H.nnz + 1, dtype=np.float64), H.indices, H.indptr),
                                  shape=H.shape)[self.free][:, self.free]
            entry.sort_indices()    # canonical once, so nothing sorts the shared index arrays later
            self._pos = entry.data.astype(np.int64) - 1
            self._pattern = (entry.indices, entry.indptr, entry.shape)
            self._key = (H.indptr.copy(), H.indices.copy())
        indices, indptr, shape = self._pattern
        Hf = sp.csr_matrix((H.data[self._pos], indices, indptr), shape=shape)
        Hf.has_canonical_format = True     # sorted once above: spare every later O(nnz) check
        return Hf


# iterations without halving the residual, all within the energy noise, that mean round-off
STAGNATION_ITERS = 5


def _at_roundoff_floor(stats, settings) -> bool:
    """True when the last STAGNATION_ITERS iterations neither halved the best residual before
    them nor changed the energy by more than its noise: Newton wanders on the round-off floor."""
    k = STAGNATION_ITERS
    res, E = stats.residuals, np.asarray(stats.energies)
    if len(res) <= k:
        return False
    noise = max(settings.energy_noise, 64 * np.finfo(float).eps) * np.abs(E[-k - 1:]).max()
    return min(res[-k:]) > 0.5 * min(res[:-k]) and float(np.abs(np.diff(E[-k - 1:])).max()) <= noise


def _solve_step(solver, H_ff, rhs, x, free, settings, r, stats, definite=True, lagged=False):
    # forcing term ~ residual keeps the quadratic tail of inexact Newton
    rtol = float(np.clip(0.1 * r, 1e-10, settings.amg_rtol))
    B = rigid_modes(x)[free] if solver.method == "amg" else None
    sol = solver.solve(H_ff, rhs, B, rtol, definite, lagged)
    stats.linear_iterations.append(sol.iterations)
    stats.linear_solver = sol.method if stats.linear_solver in ("", sol.method) else "mixed"
    return sol.dx


def newton(potential, x0, fixed=None, settings: NewtonSettings = NewtonSettings()) -> SolveResult:
    """Minimise ``potential`` from ``x0`` keeping the ``fixed`` dofs at their x0 values.

    Parameters
    ----------
    potential : a Potential (energy / gradient / hessian of x (3n,), optional max_step).
    x0 : (3n,) float64 start (warm start: the previous pose's solution); fixed dofs hold
        their Dirichlet targets.
    fixed : (3n,) bool mask or None.
    settings : NewtonSettings.

    Returns
    -------
    SolveResult with x (3n,) and stats. Raises NewtonError on failure unless
    ``settings.raise_on_failure`` is False; RigidModeError when rigid modes are free.
    """
    t0 = time.perf_counter()
    x = np.array(x0, dtype=np.float64).ravel()
    if not np.isfinite(x).all():
        raise ValueError("x0 contains NaN/inf: fix the start state (or the Dirichlet targets in it)")
    free = _free_mask(fixed, len(x))
    stats = SolveStats()
    fscale = settings.force_scale or float(getattr(potential, "force_scale", 0.0) or 0.0)

    def finish(converged, message, error=NewtonError):
        stats.converged, stats.message = converged, message
        stats.seconds = time.perf_counter() - t0
        result = SolveResult(x=x, stats=stats)
        if not converged and settings.raise_on_failure:
            raise error(f"Newton did not converge: {message} (after {stats.iterations} "
                        f"iterations, residual {stats.residuals[-1] if stats.residuals else float('nan'):.3g})",
                        result)
        return result

    E = potential.energy(x)
    if not np.isfinite(E):
        return finish(False, "energy at the start state is not finite (inverted elements with a "
                             "model that does not allow them? use InvertibleNeoHookean)")
    g = potential.gradient(x)
    if not free.any():
        stats.residuals.append(0.0)
        return finish(True, "no free dofs")
    if fscale <= 0:
        fscale = max(float(np.abs(g[free]).max()), 1e-300)
    stats.force_scale = fscale
    if settings.check_rigid_modes:
        _check_rigid_modes(potential, x.reshape(-1, 3), free)
    solver = StepSolver(method_for(int(free.sum()), settings.linear, settings.direct_max_dofs),
                        precision=settings.precision)
    restricted = _Restriction(free)
    exact_allowed = settings.exact_below > 0 and bool(getattr(potential, "has_exact_hessian", False))
    last_exact = False
    try:  # the factors go back to the pool however the solve ends
        while True:
            r = float(np.abs(g[free]).max()) / fscale
            stats.residuals.append(r)
            stats.energies.append(E)
            if not np.isfinite(r):
                return finish(False, "residual is NaN/inf")
            if r <= settings.tol:
                return finish(True, "converged")
            if _at_roundoff_floor(stats, settings):
                return finish(False, f"residual stagnates at {r:.3g} with energy changes below round-off: "
                                     f"the tolerance {settings.tol:g} is below this problem's precision",
                              RoundoffStall)
            if stats.iterations >= settings.max_iters:
                return finish(False, f"iteration cap max_iters={settings.max_iters} reached")
            g_f = g[free]
            exact = (exact_allowed and r < settings.exact_below)
            dx_f = None
            if exact:
                H_ff = restricted(potential.hessian(x, project=False))
                try:
                    # consecutive exact steps near convergence: the Hessian barely moves, so the
                    # last step's factors precondition CG to the forcing tolerance in a few iterations
                    dx_f = _solve_step(solver, H_ff, -g_f, x, free, settings, r, stats, definite=False,
                                       lagged=last_exact)
                    slope = float(g_f @ dx_f)
                except LinearSolveError:
                    slope = np.nan
                if np.isfinite(slope) and slope < 0:
                    stats.exact_hessian_steps += 1
                else:  # exact Hessian indefinite here: projected from now on
                    exact_allowed, dx_f = False, None
            last_exact = dx_f is not None
            if dx_f is None:
                H_ff = restricted(potential.hessian(x))
                try:
                    dx_f = _solve_step(solver, H_ff, -g_f, x, free, settings, r, stats)
                except LinearSolveError as e:
                    stats.iterations += 1
                    return finish(False, str(e))
                slope = float(g_f @ dx_f)
            if not (np.isfinite(slope) and slope < 0):
                # not a descent direction (inexact/failed solve): steepest descent, Cauchy-scaled
                stats.descent_fallbacks += 1
                Hg = H_ff @ g_f
                curv = float(g_f @ Hg)
                dx_f = -g_f * (float(g_f @ g_f) / curv if curv > 0 else 1.0 / fscale)
                slope = float(g_f @ dx_f)
            dx = np.zeros_like(x)
            dx[free] = dx_f
            alpha = 1.0
            if hasattr(potential, "max_step"):
                alpha = float(min(1.0, potential.max_step(x, dx)))
                if not alpha > 0:
                    stats.iterations += 1
                    return finish(False, f"max_step returned {alpha}: no safe step along the Newton direction")
            steps = 0
            E_new = potential.energy(x + alpha * dx)
            g_new = None
            if settings.line_search:
                roundoff = 64 * np.finfo(float).eps * max(abs(E), 1e-300)
                noise = max(settings.energy_noise * abs(E), roundoff)
                g_norm = float(np.linalg.norm(g_f))
                while not (E_new <= E + settings.armijo * alpha * slope + roundoff):
                    unresolved = -alpha * slope <= noise and E_new <= E + noise
                    if unresolved:
                        # the energy cannot see this step's gain: let the gradient decide
                        g_new = potential.gradient(x + alpha * dx)
                        if float(np.linalg.norm(g_new[free])) < g_norm:
                            stats.gradient_accepts += 1
                            break
                        g_new = None
                    if steps >= settings.max_backtracks:
                        stats.iterations += 1
                        stats.line_search_steps.append(steps)
                        if unresolved:
                            return finish(False, "line search stalled at round-off: neither the energy "
                                                 "nor the gradient norm resolves the step; the tolerance "
                                                 f"{settings.tol:g} is below this problem's precision",
                                          RoundoffStall)
                        return finish(False, "line search stalled: no decrease along the step "
                                             f"after {steps} backtracks")
                    alpha *= settings.backtrack
                    steps += 1
                    E_new = potential.energy(x + alpha * dx)
            x_new = x + alpha * dx
            if g_new is None:
                g_new = potential.gradient(x_new)
            stats.iterations += 1
            stats.line_search_steps.append(steps)
            if last_exact and float(np.abs(g_new[free]).max()) / fscale > settings.exact_growth * r:
                # an exact step that blew the residual up: undo it, projected from here on
                stats.exact_steps_undone += 1
                stats.step_sizes.append(0.0)
                exact_allowed = last_exact = False
                continue
            x, E, g = x_new, E_new, g_new
            stats.step_sizes.append(alpha)
    finally:
        solver.close()
