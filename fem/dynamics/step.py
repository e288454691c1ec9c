"""One implicit step, backward Euler or BDF2: minimise inertia + internal (+ barrier) from the
best warm start, after a penalty phase when the step starts interpenetrating."""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from fem.contact import solve_with_contact
from fem.newton import NewtonError, newton
from fem.potentials import Sum

from .inertia import Inertia


class _Timed:
    """Wraps a potential and accumulates the seconds spent in it."""

    def __init__(self, pot):
        self.pot, self.seconds = pot, 0.0
        if hasattr(pot, "max_step"):
            self.max_step = self._timed(pot.max_step)

    @property
    def has_exact_hessian(self) -> bool:
        return bool(getattr(self.pot, "has_exact_hessian", False))

    def _timed(self, f):
        def g(*a, **kw):
            t = time.perf_counter()
            try:
                return f(*a, **kw)
            finally:
                self.seconds += time.perf_counter() - t
        return g

    def energy(self, x):
        return self._timed(self.pot.energy)(x)

    def gradient(self, x):
        return self._timed(self.pot.gradient)(x)

    def hessian(self, x, **kw):
        return self._timed(self.pot.hessian)(x, **kw)


# rounds of per-vertex clamping of a warm start's path: clamping some vertices changes the
# relative motion of their neighbours' pairs, which the next round's CCD sees
CLAMP_ROUNDS = 5


def _clamped_path(contact, x3, dx, kinematic):
    """(n, 3) the path ``dx`` from ``x3`` with its free vertices clamped, round by round, where
    their pairs would come within d_hat, or None when CCD does not clear it in CLAMP_ROUNDS."""
    w = np.ones(len(x3))
    for _ in range(CLAMP_ROUNDS):
        local = dx * w[:, None]
        if contact.surface.max_step(x3, local) >= 1.0:
            return local
        w = np.where(kinematic, 1.0, w * contact.surface.vertex_steps(x3, local, min_distance=contact.settings.dhat))
    return None


def backward_euler_step(internal, mass, x, v, kin_dofs, target, h, g, contact, nsettings, shift=None,
                        guess_paths=False, prev=None):
    """One backward-Euler step from (x, v) (3n,) with kinematic dofs at ``target``, or with
    ``prev`` = (x, v) of the step before (of the same h) one BDF2 step.

    ``shift`` (3n,), optional: a guessed displacement of the whole mesh for this step (e.g.
    the skinning motion), tried as a warm start besides the predictor x~.
    ``guess_paths``: with whole-surface contact, the guesses are first tried straight from x
    (the whole mesh moving at once); the kinematic move is the fallback.
    Backward Euler: x~ = x_n + h v_n + h^2 g, v_{n+1} = (x_{n+1} - x_n) / h. BDF2 is the same
    minimisation with h' = 2h/3 and x~ = (4 x_n - x_{n-1}) / 3 + h' (4 v_n - v_{n-1}) / 3 + h'^2 g,
    v_{n+1} = (3 x_{n+1} - 4 x_n + x_{n-1}) / (2h): second order, and like backward Euler
    stable for every h and damping the highest frequencies.
    Returns x_new, v_new, Newton iterations, seconds spent in contact.
    """
    gg = np.tile(g, len(x) // 3)
    if prev is None:
        hm, x_tilde = h, x + h * v + h * h * gg

        def velocity(x_new):
            return (x_new - x) / h
    else:
        xp, vp = prev
        hm = 2.0 * h / 3.0                  # the minimisation's step
        x_tilde = (4.0 * x - xp) / 3.0 + hm * (4.0 * v - vp) / 3.0 + hm * hm * gg

        def velocity(x_new):
            return (3.0 * x_new - 4.0 * x + xp) / (2.0 * h)
    start = x.copy()
    start[kin_dofs] = target
    fixed = np.zeros(len(x), bool)
    fixed[kin_dofs] = True
    inertial = Sum([Inertia(mass, x_tilde, hm), internal])
    # the mass term makes every step's Hessian positive definite: no rigid-mode check needed
    # (it also misfires when fewer than six dofs are free, e.g. a single free node)
    nsettings = replace(nsettings, check_rigid_modes=False)
    guesses = [np.where(fixed, start, x_tilde)]          # warm start: the predictor ...
    if shift is not None:
        guesses.append(np.where(fixed, start, x + shift))  # ... or the guessed motion
    if contact is None:
        x0 = min(guesses, key=inertial.energy)
        r = newton(inertial, x0, fixed, nsettings)
        return r.x, velocity(r.x), r.stats.iterations, 0.0
    t = time.perf_counter()
    timers = []

    def timed(p):
        timers.append(_Timed(p))
        return timers[-1]

    x3 = x.reshape(-1, 3)
    starts, penetrating = [], False
    if guess_paths and contact.surface.whole:
        # each guess straight from x, the free flesh moving with the bones (the kinematic move
        # alone drives the bones' surface into flesh that has not followed), its free vertices
        # clamped until CCD clears the path; in the order of the guesses' energy without
        # contact, the first clear one. Whole surface only: a clear path from a state free of
        # crossings ends free of them, while a vertex can pass round a named patch's rim
        kin3 = np.zeros(len(x3), bool)
        kin3[kin_dofs // 3] = True
        for gs in sorted(guesses, key=inertial.energy):
            local = _clamped_path(contact, x3, (gs - x).reshape(-1, 3), kin3)
            if local is not None:
                starts.append(x + local.ravel())
                break
    if not starts:
        penetrating = contact.penetrating(start)
        if not penetrating and contact.surface.max_step(x3, (start - x).reshape(-1, 3)) >= 1.0:
            # the kinematic move, then each guess only as far as CCD allows; a CCD-truncated
            # guess can push resting contacts deep into the barrier, so the unmoved state competes
            starts.append(start)
            s3 = start.reshape(-1, 3)
            for gs in guesses:
                dx = (gs - start).reshape(-1, 3)
                # clamp only the vertices of pairs that would come close (a global clamp would also
                # hold back the far-away flesh and leave it badly strained), then verify by CCD
                local = dx * contact.surface.vertex_steps(s3, dx, min_distance=contact.settings.dhat)[:, None]
                if contact.surface.max_step(s3, local) >= 1.0:
                    starts.append(start + local.ravel())
                else:
                    a = contact.surface.max_step(s3, dx, min_distance=contact.settings.dhat)
                    starts.append(start + a * dx.ravel())
    if starts:
        csec = time.perf_counter() - t
        pot = Sum([inertial, timed(contact.barrier)])
        x0 = min(starts, key=pot.energy)
        r = newton(pot, x0, fixed, nsettings)
    elif penetrating:
        csec = time.perf_counter() - t
        x0 = min(guesses, key=inertial.energy)
        r, _ = solve_with_contact(inertial, x0, contact, fixed, nsettings, wrap=timed)
    else:
        raise NewtonError("the kinematic motion of this step collides; sub-step")
    return r.x, velocity(r.x), r.stats.iterations, csec + sum(tm.seconds for tm in timers)
