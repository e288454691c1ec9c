"""Backtracking (Armijo) line search along a Newton step, with a gradient test where the
energy's rounding noise cannot decide."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .settings import NewtonSettings


@dataclass(frozen=True)
class LineSearch:
    """alpha : accepted step fraction; energy : E(x + alpha dx); gradient : (3n,) at that point
    when the search already evaluated it, else None; steps : backtracks taken;
    gradient_accept : accepted by the gradient norm (the energy could not resolve the gain);
    failure : why no step was accepted ('' when one was); roundoff : the failure is round-off."""
    alpha: float
    energy: float
    gradient: np.ndarray | None
    steps: int
    gradient_accept: bool = False
    failure: str = ""
    roundoff: bool = False


def line_search(potential, x, dx, free, E, g_f, slope, alpha, settings: NewtonSettings) -> LineSearch:
    """Backtrack from ``alpha`` until E(x + alpha dx) <= E + armijo alpha slope.

    Parameters
    ----------
    potential : a Potential; x, dx : (3n,) iterate and step; free : (3n,) bool free dofs.
    E : energy at x; g_f : gradient on the free dofs; slope : g_f . dx_f (< 0).
    alpha : start fraction (1, or the max_step cap); settings : NewtonSettings.
    """
    steps = 0
    E_new = potential.energy(x + alpha * dx)
    if not settings.line_search:
        return LineSearch(alpha, E_new, None, 0)
    roundoff = 64 * np.finfo(float).eps * max(abs(E), 1e-300)
    noise = max(settings.energy_noise * abs(E), roundoff)
    g_norm = float(np.linalg.norm(g_f))
    while not (E_new <= E + settings.armijo * alpha * slope + roundoff):
        unresolved = -alpha * slope <= noise and E_new <= E + noise
        if unresolved:
            # the energy cannot see this step's gain: let the gradient decide
            g_new = potential.gradient(x + alpha * dx)
            if float(np.linalg.norm(g_new[free])) < g_norm:
                return LineSearch(alpha, E_new, g_new, steps, gradient_accept=True)
        if steps >= settings.max_backtracks:
            if unresolved:
                return LineSearch(alpha, E_new, None, steps, roundoff=True, failure=(
                    "line search stalled at round-off: neither the energy nor the gradient norm "
                    f"resolves the step; the tolerance {settings.tol:g} is below this problem's precision"))
            return LineSearch(alpha, E_new, None, steps,
                              failure=f"line search stalled: no decrease along the step after {steps} backtracks")
        alpha *= settings.backtrack
        steps += 1
        E_new = potential.energy(x + alpha * dx)
    return LineSearch(alpha, E_new, None, steps)
