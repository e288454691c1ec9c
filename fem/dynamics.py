"""Backward-Euler dynamics as an incremental potential, plus symplectic Euler for comparison.

One step of size h minimises (the same Newton as the quasistatic solve)::

    E(x) = 1/(2 h^2) |x - x~|_M^2 + Psi(x) + contact(x),   x~ = x_n + h v_n + h^2 g

then ``v_{n+1} = (x_{n+1} - x_n) / h``. Kinematic nodes (bone-pinned and cap)
are fixed dofs placed on the animation, interpolated linearly inside a frame.
A frame is split into sub-steps when its kinematic motion exceeds
``motion_fraction`` of the mean edge length, and split further (doubling)
when Newton fails (never for a round-off stall, which a smaller step does not cure);
past ``max_substeps`` the frame is reported by number.
On the linear oscillator backward Euler scales the energy by exactly
1 / (1 + w^2 h^2) per step and is stable for every h; symplectic Euler needs
w h < 2 (NOTES section 2).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from fem.contact import PenetrationError, SelfContact, solve_with_contact
from fem.newton import NewtonError, NewtonSettings, RoundoffStall, newton
from fem.potentials import Sum, lumped_masses


class MotionError(RuntimeError):
    """A frame of the motion that does not converge even at the finest sub-step."""

    def __init__(self, message: str, frame: int):
        super().__init__(message)
        self.frame = frame


def _check_dt(dt, name="time step"):
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"{name} must be a finite number > 0 (seconds), got {dt}; "
                         "use 1 / fps of the motion")


def lumped_mass(X: np.ndarray, T: np.ndarray, density: float) -> np.ndarray:
    """(n,) lumped nodal masses (kg): a quarter of each tet's mass on each corner.

    Parameters
    ----------
    X : (n, 3) float64 rest positions (m).
    T : (m, 4) int tets.
    density : float, kg/m^3, > 0.
    """
    if not (math.isfinite(density) and density > 0):
        raise ValueError(f"density must be a finite number > 0 (kg/m^3; flesh ~1000), got {density}")
    return lumped_masses(X, T, density)


def highest_frequency(potential, mass: np.ndarray, x: np.ndarray, fixed_nodes=()) -> float:
    """omega_max (rad/s): the largest natural frequency of ``potential`` linearised at x, with
    the ``fixed_nodes`` held and lumped ``mass`` (n,) — the step limit of explicit integrators
    is omega_max h = 2. Dense generalised eigenproblem: small meshes only (a few thousand dofs).

    x : (n, 3) or (3n,) float64; fixed_nodes : node ids held fixed.
    """
    import scipy.linalg as sla
    x = np.asarray(x, np.float64).reshape(-1, 3)
    free = np.setdiff1d(np.arange(len(x)), np.asarray(fixed_nodes, np.int64))
    dof = (3 * free[:, None] + np.arange(3)).ravel()
    K = potential.hessian(x.ravel()).toarray()[np.ix_(dof, dof)]
    M = np.diag(np.repeat(np.asarray(mass, np.float64)[free], 3))
    return float(np.sqrt(sla.eigh(K, M, eigvals_only=True).max()))


class Inertia:
    """Inertial term of backward Euler, ``1/(2 h^2) sum_i m_i |x_i - x~_i|^2``.

    Parameters
    ----------
    mass : (n,) float64 nodal masses (kg), >= 0.
    x_tilde : (3n,) float64 predictor x_n + h v_n + h^2 g.
    h : float, time step (s), > 0.
    """

    anchors = True          # the mass term removes the rigid null space
    force_scale = 0.0

    def __init__(self, mass: np.ndarray, x_tilde: np.ndarray, h: float):
        _check_dt(h)
        self.m3 = np.repeat(np.asarray(mass, dtype=np.float64), 3)
        self.x_tilde = np.asarray(x_tilde, dtype=np.float64).ravel()
        if self.x_tilde.shape != self.m3.shape:
            raise ValueError(f"x_tilde must be (3n,) = {self.m3.shape}, got {self.x_tilde.shape}")
        self.h = float(h)
        n = len(self.m3)
        self._H = sp.csr_matrix((self.m3 / self.h ** 2, np.arange(n), np.arange(n + 1)), shape=(n, n))

    def energy(self, x) -> float:
        r = np.asarray(x) - self.x_tilde
        return float(0.5 * (self.m3 * r * r).sum() / self.h ** 2)

    def gradient(self, x) -> np.ndarray:
        return self.m3 * (np.asarray(x) - self.x_tilde) / self.h ** 2

    def hessian(self, x) -> sp.csr_matrix:
        return self._H.copy()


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


@dataclass(frozen=True)
class DynamicsSettings:
    """Backward-Euler controls.

    dt : frame interval (s), 1 / fps.
    gravity : (3,) m/s^2.
    motion_fraction : sub-step when a step's kinematic motion exceeds this x mean edge length.
    max_substeps : finest split of one frame before it is reported as failing.
    newton : NewtonSettings of each step.
    """
    dt: float
    gravity: tuple = (0.0, 0.0, 0.0)
    motion_fraction: float = 2.0
    max_substeps: int = 64
    newton: NewtonSettings = field(default_factory=lambda: NewtonSettings(tol=1e-5, max_iters=40))

    def __post_init__(self):
        _check_dt(self.dt, "dt")
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ValueError(f"gravity must be 3 finite numbers (m/s^2), got {self.gravity}")
        if not self.motion_fraction > 0:
            raise ValueError(f"motion_fraction must be > 0, got {self.motion_fraction}")
        if self.max_substeps < 1:
            raise ValueError(f"max_substeps must be >= 1, got {self.max_substeps}")


@dataclass(frozen=True)
class FrameStats:
    """One frame: Newton iterations (all sub-steps), sub-steps used, contact pairs and deepest
    penetration (m) at the frame's end, wall seconds, seconds inside contact, converged."""
    frame: int
    newton_iterations: int
    substeps: int
    contact_pairs: int
    max_penetration: float
    seconds: float
    contact_seconds: float
    converged: bool = True


@dataclass(frozen=True, eq=False)
class Trajectory:
    """positions, velocities : (F, n, 3) float64 per frame; stats : one FrameStats per frame
    (frame 0 is the start state, its stats describe it)."""
    positions: np.ndarray
    velocities: np.ndarray
    stats: tuple

    def stat(self, name: str) -> np.ndarray:
        """(F,) array of one FrameStats field."""
        return np.array([getattr(s, name) for s in self.stats])


def _step(internal, mass, x, v, kin_dofs, target, h, g, contact, nsettings, shift=None):
    """One backward-Euler step from (x, v) (3n,) with kinematic dofs at ``target``.

    ``shift`` (3n,), optional: a guessed displacement of the whole mesh for this step (e.g.
    the skinning motion), tried as a warm start besides the predictor x_n + h v_n + h^2 g.
    Returns x_new, v_new, Newton iterations, seconds spent in contact.
    """
    x_tilde = x + h * v + h * h * np.tile(g, len(x) // 3)
    start = x.copy()
    start[kin_dofs] = target
    fixed = np.zeros(len(x), bool)
    fixed[kin_dofs] = True
    inertial = Sum([Inertia(mass, x_tilde, h), internal])
    # the mass term makes every step's Hessian positive definite: no rigid-mode check needed
    # (it also misfires when fewer than six dofs are free, e.g. a single free node)
    nsettings = replace(nsettings, check_rigid_modes=False)
    guesses = [np.where(fixed, start, x_tilde)]          # warm start: the predictor ...
    if shift is not None:
        guesses.append(np.where(fixed, start, x + shift))  # ... or the guessed motion
    if contact is None:
        x0 = min(guesses, key=inertial.energy)
        r = newton(inertial, x0, fixed, nsettings)
        return r.x, (r.x - x) / h, r.stats.iterations, 0.0
    t = time.perf_counter()
    timers = []

    def timed(p):
        timers.append(_Timed(p))
        return timers[-1]

    if contact.penetrating(start):
        csec = time.perf_counter() - t
        x0 = min(guesses, key=inertial.energy)
        r, _ = solve_with_contact(inertial, x0, contact, fixed, nsettings, wrap=timed)
    else:
        # kinematic move, then each guess only as far as CCD allows; a CCD-truncated guess can
        # push resting contacts deep into the barrier, so the unmoved state competes too
        if contact.surface.max_step(x.reshape(-1, 3), (start - x).reshape(-1, 3)) < 1.0:
            raise NewtonError("the kinematic motion of this step collides; sub-step")
        starts = [start]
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
        csec = time.perf_counter() - t
        pot = Sum([inertial, timed(contact.barrier)])
        x0 = min(starts, key=pot.energy)
        r = newton(pot, x0, fixed, nsettings)
    return r.x, (r.x - x) / h, r.stats.iterations, csec + sum(tm.seconds for tm in timers)


def simulate(internal, mass: np.ndarray, x0: np.ndarray, kinematic_nodes: np.ndarray,
             kinematic_frames: np.ndarray, settings: DynamicsSettings,
             contact: SelfContact | None = None, v0: np.ndarray | None = None,
             mean_edge: float | None = None, on_frame=None,
             guess_frames: np.ndarray | None = None) -> Trajectory:
    """Backward-Euler sequence driven by kinematic frames.

    Parameters
    ----------
    internal : Potential of x (3n,): elasticity (+ pin springs, tractions; not gravity, which
        enters the predictor through ``settings.gravity``).
    mass : (n,) float64 lumped masses (kg), see :func:`lumped_mass`.
    x0 : (n, 3) float64 start positions (may interpenetrate: the first steps then resolve it).
    kinematic_nodes : (p,) int nodes following the animation (may be empty).
    kinematic_frames : (F, p, 3) float64 their positions at frames 0..F-1, spaced ``settings.dt``.
    settings : DynamicsSettings.
    contact : SelfContact or None.
    v0 : (n, 3) start velocities, default zero.
    mean_edge : length scale for automatic sub-stepping (m); without it a frame is split only
        when Newton fails.
    on_frame : optional callable(FrameStats) after each frame (progress, logging).
    guess_frames : (F, n, 3) float64, optional whole-mesh motion (e.g. skinned positions); its
        per-step displacement is tried as a warm start besides the predictor.

    Returns
    -------
    Trajectory with positions (F, n, 3).

    Raises
    ------
    MotionError naming the frame that does not converge at ``max_substeps``.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    n = len(x0)
    if x0.shape != (n, 3) or not np.isfinite(x0).all():
        raise ValueError(f"x0 must be finite (n, 3) positions, got {x0.shape}")
    mass = np.asarray(mass, dtype=np.float64).ravel()
    if mass.shape != (n,) or not (np.isfinite(mass).all() and (mass >= 0).all()):
        raise ValueError(f"mass must be (n,) = ({n},) finite, >= 0 (see lumped_mass)")
    kin = np.asarray(kinematic_nodes, dtype=np.int64).ravel()
    frames = np.asarray(kinematic_frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[1:] != (len(kin), 3) or len(frames) < 1:
        raise ValueError(f"kinematic_frames must be (F, p, 3) with p = {len(kin)} kinematic nodes, got {frames.shape}")
    if not np.isfinite(frames).all():
        f = int(np.argwhere(~np.isfinite(frames))[0, 0])
        raise ValueError(f"kinematic_frames has NaN/inf at frame {f}: fix the animation")
    if (mass[np.setdiff1d(np.arange(n), kin)] <= 0).any():
        raise ValueError("every free node needs mass > 0 (a massless free node makes the step singular)")
    if guess_frames is not None:
        guess_frames = np.asarray(guess_frames, dtype=np.float64)
        if guess_frames.shape != (len(frames), n, 3):
            raise ValueError(f"guess_frames must be (F, n, 3) = {(len(frames), n, 3)}, got {guess_frames.shape}")
    kin_dofs = (3 * kin[:, None] + np.arange(3)).ravel()
    g = np.asarray(settings.gravity, dtype=np.float64)
    x = x0.ravel().copy()
    x[kin_dofs] = frames[0].ravel()
    v = np.zeros(3 * n) if v0 is None else np.asarray(v0, dtype=np.float64).ravel().copy()
    X_out, V_out = [x.reshape(n, 3).copy()], [v.reshape(n, 3).copy()]
    stats = [_frame_stats(0, 0, 0, contact, x, 0.0, 0.0)]
    for f in range(1, len(frames)):
        t0 = time.perf_counter()
        motion = np.linalg.norm(frames[f] - frames[f - 1], axis=1).max(initial=0.0)
        sub = 1
        if mean_edge is not None and motion > 0:
            sub = int(np.clip(math.ceil(motion / (settings.motion_fraction * mean_edge)), 1, settings.max_substeps))
        while True:
            try:
                xs, vs, iters, csec = x, v, 0, 0.0
                h = settings.dt / sub
                for k in range(1, sub + 1):
                    target = (frames[f - 1] + (k / sub) * (frames[f] - frames[f - 1])).ravel()
                    shift = None if guess_frames is None else ((guess_frames[f] - guess_frames[f - 1]) / sub).ravel()
                    xs, vs, it, cs = _step(internal, mass, xs, vs, kin_dofs, target, h, g, contact,
                                           settings.newton, shift)
                    iters, csec = iters + it, csec + cs
                break
            except RoundoffStall as e:
                # round-off does not shrink with the step: splitting would only change the answer
                raise MotionError(f"frame {f}: {e}; loosen NewtonSettings.tol", f) from e
            except (NewtonError, PenetrationError) as e:
                if sub >= settings.max_substeps:
                    raise MotionError(f"frame {f} does not converge even with {sub} sub-steps ({e}); "
                                      f"the kinematic frames jump too far ({motion:.3g} m in one frame): "
                                      "resample the motion at a higher rate or raise max_substeps", f) from e
                sub = min(2 * sub, settings.max_substeps)
        x, v = xs, vs
        X_out.append(x.reshape(n, 3).copy())
        V_out.append(v.reshape(n, 3).copy())
        stats.append(_frame_stats(f, iters, sub, contact, x, time.perf_counter() - t0, csec))
        if on_frame is not None:
            on_frame(stats[-1])
    return Trajectory(np.array(X_out), np.array(V_out), tuple(stats))


def _frame_stats(f, iters, sub, contact, x, seconds, csec):
    if contact is None:
        return FrameStats(f, iters, sub, 0, 0.0, seconds, csec)
    t = time.perf_counter()
    st = contact.stats(x)
    csec += time.perf_counter() - t
    return FrameStats(f, iters, sub, st.pairs, st.max_penetration, seconds + time.perf_counter() - t, csec)


def symplectic_euler(internal, mass: np.ndarray, x0: np.ndarray, v0: np.ndarray, h: float, steps: int,
                     gravity=(0.0, 0.0, 0.0), fixed_nodes: np.ndarray | None = None) -> np.ndarray:
    """Explicit (symplectic) Euler on the same potential: v += h M^-1 (-grad Psi + M g); x += h v.

    Parameters
    ----------
    internal : Potential; mass : (n,); x0, v0 : (n, 3); h : step (s); steps : int.
    fixed_nodes : (p,) int nodes held at their x0 positions.

    Returns
    -------
    (steps + 1, n, 3) positions (non-finite once it has blown up).
    """
    _check_dt(h)
    mass = np.asarray(mass, dtype=np.float64)
    x = np.asarray(x0, dtype=np.float64).ravel().copy()
    v = np.asarray(v0, dtype=np.float64).ravel().copy()
    free = np.ones(len(x), bool)
    if fixed_nodes is not None:
        free[(3 * np.asarray(fixed_nodes, dtype=np.int64)[:, None] + np.arange(3)).ravel()] = False
    minv = np.where(free, 1.0 / np.maximum(np.repeat(mass, 3), 1e-300), 0.0)
    g = np.tile(np.asarray(gravity, dtype=np.float64), len(mass))
    out = [x.reshape(-1, 3).copy()]
    with np.errstate(all="ignore"):
        for _ in range(steps):
            v = v + h * (-minv * internal.gradient(x) + np.where(free, g, 0.0))
            x = x + h * v
            out.append(x.reshape(-1, 3).copy())
    return np.array(out)


def backward_euler(internal, mass: np.ndarray, x0: np.ndarray, v0: np.ndarray, h: float, steps: int,
                   gravity=(0.0, 0.0, 0.0), fixed_nodes: np.ndarray | None = None,
                   settings: NewtonSettings | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Plain backward Euler without kinematics or contact (for checks and comparisons).

    Returns positions and velocities, each (steps + 1, n, 3).
    """
    _check_dt(h)
    n = len(mass)
    x = np.asarray(x0, dtype=np.float64).ravel().copy()
    v = np.asarray(v0, dtype=np.float64).ravel().copy()
    kin = np.zeros(0, np.int64) if fixed_nodes is None else np.asarray(fixed_nodes, np.int64)
    dofs = (3 * kin[:, None] + np.arange(3)).ravel()
    settings = settings or NewtonSettings(tol=1e-10, max_iters=50)
    X, V = [x.reshape(n, 3).copy()], [v.reshape(n, 3).copy()]
    for _ in range(steps):
        x, v, _, _ = _step(internal, mass, x, v, dofs, x[dofs], h, np.asarray(gravity, float), None, settings)
        X.append(x.reshape(n, 3).copy())
        V.append(v.reshape(n, 3).copy())
    return np.array(X), np.array(V)
