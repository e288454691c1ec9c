"""The Newton loop: iterate, solve on the free dofs, fall back to steepest descent, step."""
from __future__ import annotations

import time

import numpy as np

from ..linear import LinearSolveError, StepSolver, method_for, rigid_modes
from .free_dofs import Restriction, check_rigid_modes, free_mask
from .line_search import line_search
from .settings import NewtonError, NewtonSettings, RoundoffStall, SolveResult, SolveStats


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
    free = free_mask(fixed, len(x))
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
        check_rigid_modes(potential, x.reshape(-1, 3), free)
    solver = StepSolver(method_for(int(free.sum()), settings.linear, settings.direct_max_dofs),
                        precision=settings.precision, superset=settings.keep_analysis,
                        lagged_iterations=settings.lagged_iterations)
    restricted = Restriction(free)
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
            ls = line_search(potential, x, dx, free, E, g_f, slope, alpha, settings)
            alpha, E_new, g_new, steps = ls.alpha, ls.energy, ls.gradient, ls.steps
            stats.gradient_accepts += ls.gradient_accept
            if ls.failure:
                stats.iterations += 1
                stats.line_search_steps.append(steps)
                return finish(False, ls.failure, RoundoffStall if ls.roundoff else NewtonError)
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
