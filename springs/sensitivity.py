"""Exact derivatives of the spring trajectory with respect to (ks, kd).

Forward sensitivities through the interval recurrence: the state at t_{n+1} is
``x1 = p1 + f11 (x0 − p0) + f12 (v0 − ṗ0)`` (and similarly v1), so

    d(x1, v1)/dθ = dp/dθ + dF/dθ · (h, ḣ) + F · d(h, ḣ)/dθ,   θ ∈ {ks, kd},

carrying d(x, v)/dθ from interval to interval. The derivatives of the transition
matrix F use dC/dz = S/2 and dS/dz = T/2 with T = (C − S)/z, whose series
(→ 1/3 at z = 0) keeps them exact across critical damping.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from springs.closed_form import (Transition, damped_basis, initial_state,
                                 particular_terms, transition, validated_params)
from springs.cubic import CubicTarget


@dataclass(frozen=True)
class TransitionDerivatives:
    """dF/dks and dF/dkd of the transition matrix (broadcast shape each)."""

    d_ks: Transition
    d_kd: Transition


@dataclass(frozen=True)
class TrajectorySensitivity:
    """Trajectory at the sample times and its parameter derivatives.

    Attributes
    ----------
    x, v : (N, n, 3) float64 positions and velocities.
    dx_dks, dx_dkd, dv_dks, dv_dkd : (N, n, 3) float64
        Exact derivatives w.r.t. each vertex's own ks and kd (vertices are
        independent, so the Jacobian is block diagonal).
    """

    x: np.ndarray
    v: np.ndarray
    dx_dks: np.ndarray
    dx_dkd: np.ndarray
    dv_dks: np.ndarray
    dv_dkd: np.ndarray


def transition_derivatives(ks, kd, w) -> TransitionDerivatives:
    """Exact dF/dks and dF/dkd, with F = ``closed_form.transition(ks, kd, w)``.

    Parameters
    ----------
    ks, kd, w : broadcastable float arrays.
    """
    ks, kd, w = np.broadcast_arrays(*(np.asarray(u, dtype=np.float64) for u in (ks, kd, w)))
    b = damped_basis(ks, kd, w)
    f = transition(ks, kd, w)
    w2, w3 = w * w, w * w * w
    d_ks = Transition(
        f11=-w2 * (0.5 * b.es + 0.25 * kd * w * b.et),
        f12=-0.5 * w3 * b.et,
        f21=-w * b.es + 0.5 * ks * w3 * b.et,
        f22=-0.5 * w2 * b.es + 0.25 * kd * w3 * b.et,
    )
    d_kd = Transition(
        f11=-0.5 * w * f.f11 + 0.25 * kd * w2 * b.es + 0.5 * w * b.es
        + 0.125 * kd * kd * w3 * b.et,
        f12=-0.5 * w * f.f12 + 0.25 * kd * w3 * b.et,
        f21=-0.5 * w * f.f21 - 0.25 * ks * kd * w3 * b.et,
        f22=-0.5 * w * f.f22 + 0.25 * kd * w2 * b.es - 0.5 * w * b.es
        - 0.125 * kd * kd * w3 * b.et,
    )
    return TransitionDerivatives(d_ks=d_ks, d_kd=d_kd)


def trajectory_sensitivity(ks, kd, target: CubicTarget, x0=None, v0=None
                           ) -> TrajectorySensitivity:
    """Trajectory at the samples plus exact d/dks and d/dkd (forward mode).

    Parameters
    ----------
    ks, kd : (n,) float or scalar (ks > 0, kd >= 0).
    target : CubicTarget with N samples.
    x0, v0 : (n, 3) float, optional, independent of (ks, kd); default on the target.

    Returns
    -------
    TrajectorySensitivity with (N, n, 3) arrays.
    """
    ks, kd = validated_params(ks, kd, target.n_vertices)
    x, v = initial_state(target, x0, v0)
    pt = particular_terms(ks, kd, target)
    ksc, kdc = ks[:, None], kd[:, None]
    f = transition(ksc, kdc, target.dt)
    df = transition_derivatives(ksc, kdc, target.dt)
    dt = target.dt
    qq = target.q / dt ** 3
    aa = target.a / dt ** 2
    ks2, ks3 = ksc * ksc, ksc * ksc * ksc
    # Eq. 8 differentiated: dp/dθ at both ends of each interval.
    dq = 6.0 * qq / ks2
    d_ks = (2.0 * aa / ks2 - 12.0 * kdc * qq / ks3,            # p0
            dq,                                                 # pd0
            (6.0 * qq * dt + 2.0 * aa) / ks2 - 12.0 * kdc * qq / ks3,  # p1
            dq)                                                 # pd1
    d_kd = (dq, None, dq, None)
    N = target.n_samples
    shape = (N,) + x.shape
    out = {k: np.empty(shape) for k in ("x", "v", "xs", "xd", "vs", "vd")}
    out["x"][0], out["v"][0] = x, v
    for k in ("xs", "xd", "vs", "vd"):
        out[k][0] = 0.0
    for i in range(N - 1):
        h = out["x"][i] - pt.p0[i]
        hd = out["v"][i] - pt.pd0[i]
        out["x"][i + 1] = pt.p1[i] + f.f11 * h + f.f12 * hd
        out["v"][i + 1] = pt.pd1[i] + f.f21 * h + f.f22 * hd
        for dp, dF, kx, kv in ((d_ks, df.d_ks, "xs", "vs"), (d_kd, df.d_kd, "xd", "vd")):
            dh = out[kx][i] - dp[0][i]
            dhd = out[kv][i] if dp[1] is None else out[kv][i] - dp[1][i]
            dx1 = dp[2][i] + dF.f11 * h + dF.f12 * hd + f.f11 * dh + f.f12 * dhd
            dv1 = dF.f21 * h + dF.f22 * hd + f.f21 * dh + f.f22 * dhd
            if dp[3] is not None:
                dv1 = dv1 + dp[3][i]
            out[kx][i + 1] = dx1
            out[kv][i + 1] = dv1
    return TrajectorySensitivity(x=out["x"], v=out["v"], dx_dks=out["xs"], dx_dkd=out["xd"],
                                 dv_dks=out["vs"], dv_dkd=out["vd"])
