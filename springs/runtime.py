"""The per-frame runtime update: advance every spring by one sample interval.

For a fixed Δt the closed form (Eq. 7-13) over one interval is linear in the
four samples the cubic needs (x^{n−1}, x^n, x^{n+1}, x^{n+2}, Eq. 3) and in the
state (x_n, ẋ_n), with per-vertex coefficients that depend only on (ks, kd, Δt).
They are computed once from the float64 reference (``closed_form``: transition
and forced response relative to the target, no 1/ks terms); a frame is
then 10 multiply-adds per vertex and axis on differences to the current
sample, fused in one numba loop, in place.
The first and last intervals take a ghost sample 2x^0 − x^1 (resp.
2x^{N−1} − x^{N−2}), which turns the central difference into Eq. 3's one-sided one.
"""
from __future__ import annotations

import numpy as np
import numba

from springs.closed_form import Trajectory, forced_response, transition, validated_params
from springs.cubic import cubic_target, validated_dt, validated_samples


def window_to_cubic() -> np.ndarray:
    """(4, 4) matrix: rows q, a, b, c of the interval between the middle two of
    four samples (x^{n−1}, x^n, x^{n+1}, x^{n+2}), columns per sample (Eq. 3)."""
    basis = np.eye(4)[:, :, None] * np.ones(3)          # 4 samples x 4 one-hot "vertices"
    t = cubic_target(basis, 1.0)
    return np.stack([t.q[1, :, 0], t.a[1, :, 0], t.b[1, :, 0], t.c[1, :, 0]])


def step_coefficients(ks, kd, dt) -> np.ndarray:
    """Per-vertex coefficients of one interval, (n, 10) float64.

    Relative to the window's current sample ``w1 = x^n`` (the update is
    translation invariant, so w1's own coefficient is implied), with
    ``d_j = w_j − w1`` for the window w0..w3 = x^{n−1}, x^n, x^{n+1}, x^{n+2}:

        x1 = w1 + K0 d0 + K1 d2 + K2 d3 + K3 (x0 − w1) + K4 v0
        v1 =      K5 d0 + K6 d2 + K7 d3 + K8 (x0 − w1) + K9 v0

    Differences are small, so rounding scales with the motion per frame, not
    with the absolute positions.
    """
    dt = validated_dt(dt)
    ks, kd = validated_params(ks, kd, int(np.size(ks)))
    n = ks.shape[0]
    M = window_to_cubic()                                          # rows q, a, b, c
    Mq, Ma, Mb = (M[r][[0, 2, 3]][None, :] for r in range(3))     # on d0, d2, d3
    f = transition(ks[:, None], kd[:, None], dt)                  # (n, 1) each
    g = forced_response(ks[:, None], kd[:, None], dt)
    # x1 - w1 = (q+a+b) + f11 e + f12 (v0 - b/dt) - i0 A0 - i1 A1, target accel A0 + A1 t
    A0, A1 = 2.0 * Ma / dt ** 2, 6.0 * Mq / dt ** 3
    kx = (Mq + Ma + Mb) - f.f12 * Mb / dt - g.i0 * A0 - g.i1 * A1
    kv = (3.0 * Mq + 2.0 * Ma + Mb) / dt - f.f22 * Mb / dt - f.f12 * A0 - g.i0 * A1
    return np.ascontiguousarray(np.concatenate(
        [kx, f.f11, f.f12, kv, f.f21, f.f22], axis=1))

@numba.njit(cache=True, fastmath=True, boundscheck=False)
def _advance(K, w0, w1, w2, w3, x, v):
    n = x.shape[0]
    for i in range(n):
        for d in range(3):
            c = w1[i, d]
            d0 = w0[i, d] - c
            d2 = w2[i, d] - c
            d3 = w3[i, d] - c
            dx = x[i, d] - c
            vi = v[i, d]
            x[i, d] = c + (K[i, 0] * d0 + K[i, 1] * d2 + K[i, 2] * d3
                           + K[i, 3] * dx + K[i, 4] * vi)
            v[i, d] = (K[i, 5] * d0 + K[i, 6] * d2 + K[i, 7] * d3
                       + K[i, 8] * dx + K[i, 9] * vi)


class FrameStepper:
    """Advance all springs by one interval Δt, in place (the runtime fast path).

    Parameters
    ----------
    ks, kd : (n,) float per-vertex parameters (ks > 0, kd >= 0).
    dt : float sample spacing.
    dtype : numpy float dtype of state, samples and coefficients (float64
        default; float32 halves the bytes at ~1e-7 relative rounding).

    Attributes
    ----------
    K : (n, 10) coefficients (see ``step_coefficients``).
    """

    def __init__(self, ks, kd, dt, dtype=np.float64):
        self.dtype = np.dtype(dtype)
        self.dt = validated_dt(dt)
        self.K = step_coefficients(ks, kd, dt).astype(self.dtype)
        self.n = self.K.shape[0]

    def advance(self, x, v, w0, w1, w2, w3) -> None:
        """x, v (n, 3) <- state one interval later; w0..w3 (n, 3) the sample window.

        All arrays must be C-contiguous of the stepper's dtype (no copies made).
        """
        _advance(self.K, w0, w1, w2, w3, x, v)

    def advance_numpy(self, x, v, w0, w1, w2, w3) -> None:
        """Same as ``advance`` with unfused numpy operations (for comparison)."""
        K = self.K
        d0, d2, d3, dx = w0 - w1, w2 - w1, w3 - w1, x - w1
        x1 = w1 + K[:, 0:1] * d0 + K[:, 1:2] * d2 + K[:, 2:3] * d3 \
            + K[:, 3:4] * dx + K[:, 4:5] * v
        v *= K[:, 9:10]
        v += K[:, 5:6] * d0 + K[:, 6:7] * d2 + K[:, 7:8] * d3 + K[:, 8:9] * dx
        x[:] = x1

    def bytes_per_frame(self) -> int:
        """Bytes one ``advance`` must move: read K, 4 samples, x, v; write x, v."""
        item = self.dtype.itemsize
        return self.n * item * (10 + 4 * 3 + 2 * 3 + 2 * 3)


def run(stepper: FrameStepper, x_net, x0=None, v0=None) -> Trajectory:
    """Drive a FrameStepper over a whole sequence (ghost samples at both ends).

    Parameters
    ----------
    x_net : (N, n, 3) float samples; x0, v0 : (n, 3) optional (default: on the target).

    Returns
    -------
    Trajectory with times (N,) from 0, x and v (N, n, 3) of the stepper's dtype.
    """
    xs = validated_samples(x_net)
    N = xs.shape[0]
    ghost_lo = 2.0 * xs[0] - xs[1]
    ghost_hi = 2.0 * xs[-1] - xs[-2]
    pad = np.concatenate([ghost_lo[None], xs, ghost_hi[None]]).astype(stepper.dtype)
    x = np.array(xs[0] if x0 is None else x0, dtype=stepper.dtype)
    v = np.array((xs[1] - xs[0]) / stepper.dt if v0 is None else v0, dtype=stepper.dtype)
    if x.shape != xs.shape[1:] or v.shape != xs.shape[1:]:
        raise ValueError(f"x0, v0 must be (n, 3) = {xs.shape[1:]}, got {x.shape}, {v.shape}")
    out_x = np.empty((N,) + x.shape, stepper.dtype)
    out_v = np.empty_like(out_x)
    out_x[0], out_v[0] = x, v
    for i in range(N - 1):
        stepper.advance(x, v, pad[i], pad[i + 1], pad[i + 2], pad[i + 3])
        out_x[i + 1], out_v[i + 1] = x, v
    return Trajectory(times=stepper.dt * np.arange(N), x=out_x, v=out_v)
