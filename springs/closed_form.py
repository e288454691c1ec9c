"""Analytic zero-restlength spring driven by the cubic target (paper Eq. 4-13).

Per vertex and axis ``ẍ = ks (x̂ − x) + kd (dx̂/dt − ẋ)`` (Eq. 4). On one interval,
with local time ``w = sΔt``, ``x = e^{−kd w/2} g(w) + p(w)`` (Eq. 7) where p is the
polynomial particular solution (Eq. 8) and the homogeneous part (Eq. 9-11) is
written once for all regimes with the entire functions

    C(z) = cosh √z,   S(z) = sinh √z / √z,   z = (w/2)² (kd² − 4 ks),

real for both signs of z (the underdamped case is α → iα), so
``g = γ1 C(z) + γ2 w S(z)`` with γ1, γ2 from Eq. 12-13. Near z = 0 both are
evaluated by one power series in z, so nothing switches at critical damping.
"""
from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np
from scipy.linalg import expm

from springs.cubic import CubicTarget

# |z| below this uses the series; at |z| = 1 the 13-term series is exact to
# ~1e-23 and the closed forms (cosh, cos, sinh/√z, sin/√z) lose nothing.
SERIES_RADIUS = 1.0
_TERMS = 13
_C_COEF = np.array([1.0 / factorial(2 * k) for k in range(_TERMS)])
_S_COEF = np.array([1.0 / factorial(2 * k + 1) for k in range(_TERMS)])
# T(z) = (C − S)/z = 2 dS/dz: the parameter-derivative series (→ 1/3 at z = 0).
_T_COEF = np.array([2.0 * (k + 1) / factorial(2 * k + 3) for k in range(_TERMS)])


@dataclass(frozen=True)
class DampedBasis:
    """e^{−kd w/2} times C(z), S(z), T(z) = (C − S)/z, broadcast shape.

    ``ec = E C``, ``es = E S``, ``et = E T``; E is the decay of Eq. 7.
    """

    ec: np.ndarray
    es: np.ndarray
    et: np.ndarray


@dataclass(frozen=True)
class Transition:
    """Homogeneous state-transition matrix over local time w, broadcast shape.

    ``[h(w), ḣ(w)] = [[f11, f12], [f21, f22]] [h(0), ḣ(0)]`` for h = x − p.
    """

    f11: np.ndarray
    f12: np.ndarray
    f21: np.ndarray
    f22: np.ndarray


@dataclass(frozen=True)
class ForcedResponse:
    """Zero-state response of ë + kd ė + ks e = −(A0 + A1 τ) over local time w.

    ``e(w) = −i0 A0 − i1 A1`` and ``ė(w) = −f12 A0 − i0 A1`` with
    ``i0 = ∫_0^w f12(u) du``, ``i1 = ∫_0^w f12(u)(w − u) du`` (broadcast shape).
    """

    i0: np.ndarray
    i1: np.ndarray


@dataclass(frozen=True)
class ParticularTerms:
    """Particular solution (Eq. 8) and its rate at both ends of each interval.

    Attributes
    ----------
    p0, pd0 : (..., n, 3) p and dp/dt at the start of each interval.
    p1, pd1 : (..., n, 3) p and dp/dt at the end of each interval.
    """

    p0: np.ndarray
    pd0: np.ndarray
    p1: np.ndarray
    pd1: np.ndarray


@dataclass(frozen=True)
class Trajectory:
    """Spring positions and velocities at given times.

    Attributes
    ----------
    times : (m,) float64
    x : (m, n, 3) float64 positions
    v : (m, n, 3) float64 velocities
    """

    times: np.ndarray
    x: np.ndarray
    v: np.ndarray


def validated_params(ks, kd, n: int) -> tuple[np.ndarray, np.ndarray]:
    """ks, kd as (n,) float64 arrays (scalars broadcast), checked ks > 0, kd >= 0."""
    ks = np.broadcast_to(np.asarray(ks, dtype=np.float64), (n,)) if np.ndim(ks) == 0 \
        else np.asarray(ks, dtype=np.float64)
    kd = np.broadcast_to(np.asarray(kd, dtype=np.float64), (n,)) if np.ndim(kd) == 0 \
        else np.asarray(kd, dtype=np.float64)
    for name, k in (("ks", ks), ("kd", kd)):
        if k.shape != (n,):
            raise ValueError(f"{name} must be a scalar or (n,) = ({n},) per-vertex array, "
                             f"got shape {k.shape}")
        if not np.all(np.isfinite(k)):
            raise ValueError(f"{name} contains non-finite values; pass finite parameters")
    if np.any(ks <= 0.0):
        raise ValueError(f"ks must be > 0 (stiffness per unit mass), got min {ks.min()}; "
                         "fit log ks or clamp to a small positive value")
    if np.any(kd < 0.0):
        raise ValueError(f"kd must be >= 0 (damping per unit mass), got min {kd.min()}; "
                         "fit log kd or clamp at 0")
    return np.ascontiguousarray(ks), np.ascontiguousarray(kd)


def _horner(coef: np.ndarray, z: np.ndarray) -> np.ndarray:
    out = np.full_like(z, coef[-1])
    for c in coef[-2::-1]:
        out = out * z + c
    return out


def damped_basis(ks, kd, w) -> DampedBasis:
    """E·C(z), E·S(z), E·T(z) with E = e^{−kd w/2}, z = (w/2)²(kd² − 4ks).

    Parameters
    ----------
    ks, kd, w : broadcastable float arrays (ks > 0, kd >= 0, w >= 0).

    Returns
    -------
    DampedBasis with arrays of the broadcast shape.

    Notes
    -----
    Overdamped with |z| >= 1 is evaluated from the two decay rates
    λ_slow = ks/(kd/2 + β), λ_fast = kd/2 + β (β = √(kd² − 4ks)/2) so stiff,
    heavily damped springs neither overflow cosh nor cancel in kd/2 − β.
    """
    ks, kd, w = np.broadcast_arrays(*(np.asarray(u, dtype=np.float64) for u in (ks, kd, w)))
    disc = kd * kd - 4.0 * ks
    z = 0.25 * w * w * disc
    e = np.exp(-0.5 * kd * w)
    small = np.abs(z) < SERIES_RADIUS
    zs = np.where(small, z, 0.0)
    ec = e * _horner(_C_COEF, zs)
    es = e * _horner(_S_COEF, zs)
    et = e * _horner(_T_COEF, zs)
    over = (~small) & (z > 0.0)
    if np.any(over):
        beta = 0.5 * np.sqrt(np.where(over, disc, 1.0))
        r = np.where(over, beta * w, 1.0)
        fast = 0.5 * kd + beta
        slow = np.where(over, ks, 1.0) / fast
        e_slow = np.exp(-slow * w)
        e_fast = np.exp(-fast * w)
        ec = np.where(over, 0.5 * (e_slow + e_fast), ec)
        es = np.where(over, -0.5 * e_slow * np.expm1(-2.0 * r) / r, es)
    under = (~small) & (z < 0.0)
    if np.any(under):
        r = np.sqrt(np.where(under, -z, 1.0))
        ec = np.where(under, e * np.cos(r), ec)
        es = np.where(under, e * np.sin(r) / r, es)
    big = ~small
    if np.any(big):
        et = np.where(big, (ec - es) / np.where(big, z, 1.0), et)
    return DampedBasis(ec=ec, es=es, et=et)


def transition(ks, kd, w) -> Transition:
    """State-transition matrix of ḧ + kd ḣ + ks h = 0 over local time w.

    From g = γ1 C + γ2 w S (Eq. 9-11) with γ1 = h(0), γ2 = ḣ(0) + kd/2 γ1 (Eq. 12-13).
    """
    basis = damped_basis(ks, kd, w)
    ks, kd, w = np.broadcast_arrays(*(np.asarray(u, dtype=np.float64) for u in (ks, kd, w)))
    wes = w * basis.es
    return Transition(f11=basis.ec + 0.5 * kd * wes, f12=wes,
                      f21=-ks * wes, f22=basis.ec - 0.5 * kd * wes)


def forced_response(ks, kd, w) -> ForcedResponse:
    """i0, i1 of ``ForcedResponse`` for broadcastable ks, kd, w (ks > 0, kd >= 0, w >= 0).

    The exponential of the augmented system [e, ė, g, ġ] (g the forcing, ġ its
    constant slope) in time scaled by w: every entry is O(1) in every damping
    regime and no 1/ks appears, unlike the particular solution of Eq. 8, whose
    6 kd q/ks² shift cancels catastrophically when kd² ≫ 4 ks or ks → 0.
    """
    ks, kd, w = np.broadcast_arrays(*(np.asarray(u, dtype=np.float64) for u in (ks, kd, w)))
    M = np.zeros(ks.shape + (4, 4))
    M[..., 0, 1] = 1.0
    M[..., 1, 0] = -ks * w * w
    M[..., 1, 1] = -kd * w
    M[..., 1, 2] = -1.0
    M[..., 2, 3] = 1.0
    E = expm(M.reshape(-1, 4, 4)).reshape(M.shape) if M.size else M
    return ForcedResponse(i0=-E[..., 0, 2] * w * w, i1=-E[..., 0, 3] * w ** 3)


def particular_terms(ks, kd, target: CubicTarget) -> ParticularTerms:
    """Eq. 8 at both ends of every interval, (N-1, n, 3) each.

    ks, kd : (n,) float64.
    """
    dt = target.dt
    ks = ks[:, None]
    kd = kd[:, None]
    qq = target.q / dt ** 3          # physical-time coefficients of Eq. 1
    aa = target.a / dt ** 2
    bb = target.b / dt
    shift = 6.0 * kd * qq / (ks * ks)
    p0 = target.c - 2.0 * aa / ks + shift
    pd0 = bb - 6.0 * qq / ks
    p1 = (target.q + target.a + target.b + target.c) - (6.0 * qq * dt + 2.0 * aa) / ks + shift
    pd1 = (3.0 * target.q + 2.0 * target.a + target.b) / dt - 6.0 * qq / ks
    return ParticularTerms(p0=p0, pd0=pd0, p1=p1, pd1=pd1)


def initial_state(target: CubicTarget, x0, v0) -> tuple[np.ndarray, np.ndarray]:
    """(x0, v0) as (n, 3) float64; None means 'on the target, moving with it'."""
    n = target.n_vertices
    x0 = target.c[0].copy() if x0 is None else np.array(x0, dtype=np.float64)
    v0 = (target.b[0] / target.dt) if v0 is None else np.array(v0, dtype=np.float64)
    for name, u in (("x0", x0), ("v0", v0)):
        if u.shape != (n, 3):
            raise ValueError(f"{name} must be (n, 3) = ({n}, 3) like one target frame, "
                             f"got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"{name} contains non-finite values; pass a finite state")
    return x0, v0


def simulate(ks, kd, target: CubicTarget, x0=None, v0=None) -> Trajectory:
    """Exact spring trajectory at the sample times (float64 reference).

    Parameters
    ----------
    ks, kd : (n,) float or scalar
        Stiffness and damping per unit mass, ks > 0, kd >= 0.
    target : CubicTarget
        The cubic target (``springs.cubic.cubic_target``), N samples.
    x0, v0 : (n, 3) float, optional
        State at the first sample; default: on the target with its velocity.

    Returns
    -------
    Trajectory
        times (N,), x (N, n, 3), v (N, n, 3); the end state of each interval
        is the start state of the next.
    """
    ks, kd = validated_params(ks, kd, target.n_vertices)
    x, v = initial_state(target, x0, v0)
    dt = target.dt
    f = transition(ks[:, None], kd[:, None], dt)
    g = forced_response(ks[:, None], kd[:, None], dt)
    N = target.n_samples
    xs = np.empty((N,) + x.shape)
    vs = np.empty_like(xs)
    xs[0], vs[0] = x, v
    for i in range(N - 1):
        q, a, b, c = target.q[i], target.a[i], target.b[i], target.c[i]
        A0, A1 = 2.0 * a / dt ** 2, 6.0 * q / dt ** 3          # x̂'' = A0 + A1 τ
        e = xs[i] - c                                          # state relative to the target
        ed = vs[i] - b / dt
        xs[i + 1] = (q + a + b + c) + f.f11 * e + f.f12 * ed - g.i0 * A0 - g.i1 * A1
        vs[i + 1] = ((3.0 * q + 2.0 * a + b) / dt + f.f21 * e + f.f22 * ed
                     - f.f12 * A0 - g.i0 * A1)
    return Trajectory(times=target.times, x=xs, v=vs)


def trajectory_at(ks, kd, target: CubicTarget, t, x0=None, v0=None) -> Trajectory:
    """Exact spring state at arbitrary (sub-frame) times.

    Parameters
    ----------
    ks, kd : (n,) float or scalar
    target : CubicTarget
    t : float or (m,) float
        Times inside the sampled range.
    x0, v0 : (n, 3) float, optional
        State at the first sample (as in ``simulate``).

    Returns
    -------
    Trajectory with times (m,), x (m, n, 3), v (m, n, 3).
    """
    ks, kd = validated_params(ks, kd, target.n_vertices)
    start = simulate(ks, kd, target, x0, v0)
    i, s = target.locate(t)
    w = (s * target.dt)[:, None, None]
    ksb, kdb = ks[None, :, None], kd[None, :, None]
    dt = target.dt
    A0, A1 = 2.0 * target.a[i] / dt ** 2, 6.0 * target.q[i] / dt ** 3
    f = transition(ksb, kdb, w)
    g = forced_response(ksb, kdb, w)
    e = start.x[i] - target.c[i]
    ed = start.v[i] - target.b[i] / dt
    x = target.position(t) + f.f11 * e + f.f12 * ed - g.i0 * A0 - g.i1 * A1
    v = target.velocity(t) + f.f21 * e + f.f22 * ed - f.f12 * A0 - g.i0 * A1
    return Trajectory(times=np.atleast_1d(np.asarray(t, dtype=np.float64)), x=x, v=v)
