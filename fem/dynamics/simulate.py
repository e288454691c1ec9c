"""Backward Euler (or BDF2) over kinematic frames: the sub-step policy, per-frame stats, the trajectory."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from fem.contact import PenetrationError, SelfContact
from fem.newton import NewtonError, NewtonSettings, RoundoffStall

from .inertia import check_dt
from .step import backward_euler_step


class MotionError(RuntimeError):
    """A frame of the motion that does not converge even at the finest sub-step."""

    def __init__(self, message: str, frame: int):
        super().__init__(message)
        self.frame = frame


INTEGRATORS = ("backward_euler", "bdf2")


@dataclass(frozen=True)
class DynamicsSettings:
    """Backward-Euler controls.

    dt : frame interval (s), 1 / fps.
    gravity : (3,) m/s^2.
    motion_fraction : sub-step when a step's kinematic motion exceeds this x mean edge length.
    max_substeps : finest split of one frame before it is reported as failing.
    newton : NewtonSettings of each step.
    predictor : warm start besides the inertial predictor x_n + h v_n + h^2 g, from the guide
        motion (``simulate``'s ``guess_frames``, e.g. the skinned positions) where one is given:
        'inertial' tries x_n + (guide step); 'guided' tries x_n + (guide step) + h (v_n - v_guide),
        the dynamic displacement carried on with its own velocity (v_guide: the guide's velocity
        over the step before), so a step starts where the skin goes plus where the flesh was
        heading relative to it. Either competes with the inertial predictor by energy.
    guess_paths : with whole-surface contact, each warm start is first tried along its own path
        from the step's start (the free flesh moving with the bones), its free vertices clamped
        where CCD says they would come within d_hat; otherwise a start is reached only through
        the kinematic move with the flesh left behind, which drives the bones' surface into the
        flesh in a fast motion and forces sub-steps or the penalty phase.
    integrator : 'backward_euler' (first order) or 'bdf2' (second order, the same cost a step:
        ``backward_euler_step``'s ``prev``); BDF2 takes a backward-Euler step where the step
        before it had another length (the first step, a frame split into more sub-steps).
    """
    dt: float
    gravity: tuple = (0.0, 0.0, 0.0)
    motion_fraction: float = 2.0
    max_substeps: int = 64
    newton: NewtonSettings = field(default_factory=lambda: NewtonSettings(tol=1e-5, max_iters=40))
    predictor: str = "inertial"
    guess_paths: bool = False
    integrator: str = "backward_euler"

    @classmethod
    def preset(cls, name: str, dt: float, **overrides) -> "DynamicsSettings":
        """Named settings: 'main' (inertial predictor, a fresh PARDISO analysis per Hessian
        pattern: the solver before issue 17) or 'fast' (guided predictor, guess paths, analyses
        kept across contact patterns); the same Newton tolerance. ``overrides`` replace fields."""
        if name not in PRESETS:
            raise ValueError(f"unknown dynamics preset {name!r}; choose one of {', '.join(PRESETS)}")
        newton, predictor, paths = PRESETS[name]
        return cls(dt=dt, **{"newton": newton, "predictor": predictor, "guess_paths": paths, **overrides})

    def __post_init__(self):
        check_dt(self.dt, "dt")
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ValueError(f"gravity must be 3 finite numbers (m/s^2), got {self.gravity}")
        if not self.motion_fraction > 0:
            raise ValueError(f"motion_fraction must be > 0, got {self.motion_fraction}")
        if self.max_substeps < 1:
            raise ValueError(f"max_substeps must be >= 1, got {self.max_substeps}")
        if self.predictor not in ("inertial", "guided"):
            raise ValueError(f"predictor must be 'inertial' or 'guided', got {self.predictor!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")


# name -> (NewtonSettings, predictor, guess_paths); see DynamicsSettings.preset
PRESETS = {
    "main": (NewtonSettings(tol=1e-5, max_iters=40), "inertial", False),
    "fast": (NewtonSettings(tol=1e-5, max_iters=40, keep_analysis=True), "guided", True),
}


@dataclass(frozen=True)
class FrameStats:
    """One frame: Newton iterations (all sub-steps), sub-steps used, contact pairs and deepest
    penetration (m) at the frame's end, wall seconds, seconds inside contact, converged, and the
    edge-edge pairs among the contact pairs."""
    frame: int
    newton_iterations: int
    substeps: int
    contact_pairs: int
    max_penetration: float
    seconds: float
    contact_seconds: float
    converged: bool = True
    contact_ee_pairs: int = 0


@dataclass(frozen=True, eq=False)
class Trajectory:
    """positions, velocities : (F, n, 3) float64 per frame; stats : one FrameStats per frame
    (frame 0 is the start state, its stats describe it); previous : with BDF2, (x (n, 3),
    v (n, 3), h) before the last step and its length (the next run continues from it:
    ``simulate``'s ``previous``); None for backward Euler or when no step was taken."""
    positions: np.ndarray
    velocities: np.ndarray
    stats: tuple
    previous: tuple | None = None

    def stat(self, name: str) -> np.ndarray:
        """(F,) array of one FrameStats field."""
        return np.array([getattr(s, name) for s in self.stats])


def simulate(internal, mass: np.ndarray, x0: np.ndarray, kinematic_nodes: np.ndarray,
             kinematic_frames: np.ndarray, settings: DynamicsSettings,
             contact: SelfContact | None = None, v0: np.ndarray | None = None,
             mean_edge: float | None = None, on_frame=None,
             guess_frames: np.ndarray | None = None, guess_v0: np.ndarray | None = None,
             previous: tuple | None = None) -> Trajectory:
    """Backward-Euler (or BDF2, ``settings.integrator``) sequence driven by kinematic frames.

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
    guess_v0 : (n, 3) float64, optional: the guide's velocity before frame 0 (the 'guided'
        predictor's first step; without it that step uses the guide's displacement alone).
    previous : optional (x (n, 3), v (n, 3), h): the state one step before (x0, v0) and that
        step's length (``Trajectory.previous`` of the run before): BDF2 goes on from it, so a
        motion simulated in pieces equals one run.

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
    if guess_v0 is not None:
        guess_v0 = np.asarray(guess_v0, dtype=np.float64).reshape(n, 3)
    kin_dofs = (3 * kin[:, None] + np.arange(3)).ravel()
    g = np.asarray(settings.gravity, dtype=np.float64)
    x = x0.ravel().copy()
    x[kin_dofs] = frames[0].ravel()
    v = np.zeros(3 * n) if v0 is None else np.asarray(v0, dtype=np.float64).ravel().copy()
    X_out, V_out = [x.reshape(n, 3).copy()], [v.reshape(n, 3).copy()]
    stats = [frame_stats(0, 0, 0, contact, x, 0.0, 0.0)]
    bdf2 = settings.integrator == "bdf2"
    prev = None
    if previous is not None:
        xp, vp, hp = previous
        prev = (np.asarray(xp, np.float64).ravel(), np.asarray(vp, np.float64).ravel(), float(hp))
        if prev[0].shape != (3 * n,) or prev[1].shape != (3 * n,):
            raise ValueError(f"previous must hold (n, 3) = ({n}, 3) positions and velocities")
    for f in range(1, len(frames)):
        t0 = time.perf_counter()
        motion = np.linalg.norm(frames[f] - frames[f - 1], axis=1).max(initial=0.0)
        sub = 1
        if mean_edge is not None and motion > 0:
            sub = int(np.clip(math.ceil(motion / (settings.motion_fraction * mean_edge)), 1, settings.max_substeps))
        while True:
            try:
                xs, vs, ps, iters, csec = x, v, prev, 0, 0.0
                h = settings.dt / sub
                for k in range(1, sub + 1):
                    target = (frames[f - 1] + (k / sub) * (frames[f] - frames[f - 1])).ravel()
                    shift = _guess_shift(settings, guess_frames, guess_v0, f, k, sub, vs)
                    before = ps[:2] if bdf2 and ps is not None and math.isclose(ps[2], h, rel_tol=1e-12) else None
                    xn, vn, it, cs = backward_euler_step(internal, mass, xs, vs, kin_dofs, target, h, g,
                                                         contact, settings.newton, shift, settings.guess_paths,
                                                         before)
                    ps, xs, vs = (xs, vs, h), xn, vn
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
        x, v, prev = xs, vs, ps
        X_out.append(x.reshape(n, 3).copy())
        V_out.append(v.reshape(n, 3).copy())
        stats.append(frame_stats(f, iters, sub, contact, x, time.perf_counter() - t0, csec))
        if on_frame is not None:
            on_frame(stats[-1])
    last = None if prev is None or not bdf2 else (prev[0].reshape(n, 3).copy(), prev[1].reshape(n, 3).copy(), prev[2])
    return Trajectory(np.array(X_out), np.array(V_out), tuple(stats), last)


def _guess_shift(settings, guide, guide_v0, f, k, sub, v):
    """(3n,) warm-start displacement of sub-step k of frame f from the guide motion (F, n, 3),
    or None without one (``DynamicsSettings.predictor``)."""
    if guide is None:
        return None
    step = (guide[f] - guide[f - 1]) / sub
    if settings.predictor == "inertial":
        return step.ravel()
    if k > 1:
        v_guide = step * sub / settings.dt          # the guide moves linearly within a frame
    elif f > 1:
        v_guide = (guide[f - 1] - guide[f - 2]) / settings.dt
    elif guide_v0 is not None:
        v_guide = guide_v0
    else:
        return step.ravel()
    h = settings.dt / sub
    return (step + h * (v.reshape(-1, 3) - v_guide)).ravel()


def frame_stats(f, iters, sub, contact, x, seconds, csec):
    if contact is None:
        return FrameStats(f, iters, sub, 0, 0.0, seconds, csec)
    t = time.perf_counter()
    st = contact.stats(x)
    csec += time.perf_counter() - t
    return FrameStats(f, iters, sub, st.pairs, st.max_penetration, seconds + time.perf_counter() - t, csec,
                      contact_ee_pairs=st.ee_pairs)
