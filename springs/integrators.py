"""Time-stepping integrators of the spring ODE, for comparison charts only.

Same ODE as the closed form, ``ẍ = ks (x̂ − x) + kd (dx̂/dt − ẋ)`` (Eq. 4) with
the cubic target; fixed step h = Δt / substeps. Known behaviour on the
undamped oscillator (NOTES §2): explicit Euler grows at every h, symplectic
Euler is stable only for ω h < 2, backward Euler damps by 1/(1 + ω²h²) per step,
RK4 is fourth order.
"""
from __future__ import annotations

import numpy as np

from springs.closed_form import Trajectory, initial_state, validated_params
from springs.cubic import CubicTarget

METHODS = ("explicit_euler", "symplectic_euler", "backward_euler", "rk4")


def _target_at(target: CubicTarget, i: int, s: float) -> tuple[np.ndarray, np.ndarray]:
    """x̂ and dx̂/dt at local parameter s of interval i, (n, 3) each."""
    q, a, b, c = target.q[i], target.a[i], target.b[i], target.c[i]
    return ((q * s + a) * s + b) * s + c, ((3.0 * q * s + 2.0 * a) * s + b) / target.dt


def integrate(method: str, ks, kd, target: CubicTarget, substeps: int = 1,
              x0=None, v0=None) -> Trajectory:
    """Integrate with a fixed step, reporting the state at the sample times.

    Parameters
    ----------
    method : one of ``METHODS``.
    ks, kd : (n,) float or scalar.
    target : CubicTarget.
    substeps : int >= 1, steps per sample interval (h = Δt / substeps).
    x0, v0 : (n, 3) float, optional; default on the target.

    Returns
    -------
    Trajectory with times (N,), x and v (N, n, 3).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps}")
    substeps = int(substeps)
    ks, kd = validated_params(ks, kd, target.n_vertices)
    ks, kd = ks[:, None], kd[:, None]
    x, v = initial_state(target, x0, v0)
    h = target.dt / substeps
    N = target.n_samples
    xs = np.empty((N,) + x.shape)
    vs = np.empty_like(xs)
    xs[0], vs[0] = x, v

    def accel(x, v, i, s):
        xt, vt = _target_at(target, i, s)
        return ks * (xt - x) + kd * (vt - v)

    with np.errstate(over="ignore", invalid="ignore"):
        for i in range(N - 1):
            for k in range(substeps):
                s0, s1 = k / substeps, (k + 1) / substeps
                if method == "explicit_euler":
                    x, v = x + h * v, v + h * accel(x, v, i, s0)
                elif method == "symplectic_euler":
                    v = v + h * accel(x, v, i, s0)
                    x = x + h * v
                elif method == "backward_euler":
                    # linear ODE: x1 = x + h v1, v1 = v + h a(x1, v1) solved exactly
                    xt, vt = _target_at(target, i, s1)
                    v = (v + h * (ks * (xt - x) + kd * vt)) / (1.0 + h * kd + h * h * ks)
                    x = x + h * v
                else:
                    sm = 0.5 * (s0 + s1)
                    k1x, k1v = v, accel(x, v, i, s0)
                    k2x, k2v = v + 0.5 * h * k1v, accel(x + 0.5 * h * k1x, v + 0.5 * h * k1v, i, sm)
                    k3x, k3v = v + 0.5 * h * k2v, accel(x + 0.5 * h * k2x, v + 0.5 * h * k2v, i, sm)
                    k4x, k4v = v + h * k3v, accel(x + h * k3x, v + h * k3v, i, s1)
                    x = x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
                    v = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
            xs[i + 1], vs[i + 1] = x, v
    return Trajectory(times=target.times, x=xs, v=vs)
