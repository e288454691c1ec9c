"""Fused per-vertex fit loss, exact gradient and Gauss-Newton Hessian (numba).

The same recurrence as ``closed_form.simulate`` and
``sensitivity.trajectory_sensitivity`` (Eq. 7-13 and their (ks, kd)
derivatives), run per vertex and axis in one compiled loop that accumulates
``L = Σ_n w_n r_n²``, ``g = 2 Σ w r J`` and ``H = 2 Σ w J Jᵀ`` in
θ = (log ks, log kd) without storing trajectories. The transition matrix and
its derivatives come from the float64 reference (one (n,) evaluation).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from springs.closed_form import transition
from springs.cubic import CubicTarget
from springs.sensitivity import transition_derivatives


@numba.njit(cache=True, fastmath=False, boundscheck=False)
def _kernel(idx, qq, aa, bb, cc, dt, ks, kd, F, Fs, Fd, x0, v0, xD, w, with_grad,
            loss, grad, hess):
    N1 = qq.shape[2]
    dt2 = dt * dt
    dt3 = dt2 * dt
    for j in range(idx.shape[0]):
        i = idx[j]
        k = ks[j]
        c = kd[j]
        inv = 1.0 / k
        inv2 = inv * inv
        inv3 = inv2 * inv
        f11, f12, f21, f22 = F[j, 0], F[j, 1], F[j, 2], F[j, 3]
        s11, s12, s21, s22 = Fs[j, 0], Fs[j, 1], Fs[j, 2], Fs[j, 3]
        d11, d12, d21, d22 = Fd[j, 0], Fd[j, 1], Fd[j, 2], Fd[j, 3]
        L = 0.0
        g0 = 0.0
        g1 = 0.0
        h00 = 0.0
        h01 = 0.0
        h11 = 0.0
        for d in range(3):
            x = x0[i, d]
            v = v0[i, d]
            xs = 0.0
            vs = 0.0
            xk = 0.0
            vk = 0.0
            r = x - xD[i, d, 0]
            L += w[0] * r * r
            for t in range(N1):
                Q = qq[i, d, t]
                A = aa[i, d, t]
                B = bb[i, d, t]
                C = cc[i, d, t]
                shift = 6.0 * c * Q * inv2                       # Eq. 8
                p0 = C - 2.0 * A * inv + shift
                pd0 = B - 6.0 * Q * inv
                p1 = Q * dt3 + A * dt2 + B * dt + C - (6.0 * Q * dt + 2.0 * A) * inv + shift
                pd1 = 3.0 * Q * dt2 + 2.0 * A * dt + B - 6.0 * Q * inv
                h = x - p0
                hd = v - pd0
                xn = p1 + f11 * h + f12 * hd
                vn = pd1 + f21 * h + f22 * hd
                if with_grad:
                    dq = 6.0 * Q * inv2
                    e2 = 12.0 * c * Q * inv3
                    dh = xs - (2.0 * A * inv2 - e2)
                    dhd = vs - dq
                    xs_n = ((6.0 * Q * dt + 2.0 * A) * inv2 - e2 + s11 * h + s12 * hd
                            + f11 * dh + f12 * dhd)
                    vs_n = dq + s21 * h + s22 * hd + f21 * dh + f22 * dhd
                    dh = xk - dq
                    xk_n = dq + d11 * h + d12 * hd + f11 * dh + f12 * vk
                    vk_n = d21 * h + d22 * hd + f21 * dh + f22 * vk
                    xs, vs, xk, vk = xs_n, vs_n, xk_n, vk_n
                x, v = xn, vn
                wt = w[t + 1]
                r = x - xD[i, d, t + 1]
                L += wt * r * r
                if with_grad:
                    j0 = xs * k                                  # d x / d log ks
                    j1 = xk * c                                  # d x / d log kd
                    g0 += wt * r * j0
                    g1 += wt * r * j1
                    h00 += wt * j0 * j0
                    h01 += wt * j0 * j1
                    h11 += wt * j1 * j1
        loss[j] = L
        if with_grad:
            grad[j, 0] = 2.0 * g0
            grad[j, 1] = 2.0 * g1
            hess[j, 0, 0] = 2.0 * h00
            hess[j, 0, 1] = 2.0 * h01
            hess[j, 1, 0] = 2.0 * h01
            hess[j, 1, 1] = 2.0 * h11


@dataclass(frozen=True)
class PackedSequence:
    """A fit's data laid out vertex-major for the kernel (time innermost).

    qq, aa, bb, cc : (n, 3, N-1) physical-time cubic coefficients (Eq. 1);
    x_D : (n, 3, N); x0, v0 : (n, 3); dt : float.
    """

    qq: np.ndarray
    aa: np.ndarray
    bb: np.ndarray
    cc: np.ndarray
    x_D: np.ndarray
    x0: np.ndarray
    v0: np.ndarray
    dt: float


def packed_sequence(target: CubicTarget, x_D, x0, v0) -> PackedSequence:
    """Pack a target (N-1, n, 3 coefficients), x_D (N, n, 3), x0, v0 (n, 3)."""
    dt = target.dt

    def vm(a):
        return np.ascontiguousarray(np.transpose(a, (1, 2, 0)))

    return PackedSequence(qq=vm(target.q / dt ** 3), aa=vm(target.a / dt ** 2),
                          bb=vm(target.b / dt), cc=vm(target.c), x_D=vm(x_D),
                          x0=np.ascontiguousarray(x0, dtype=np.float64),
                          v0=np.ascontiguousarray(v0, dtype=np.float64), dt=dt)


def _stack(t) -> np.ndarray:
    return np.ascontiguousarray(np.stack([t.f11, t.f12, t.f21, t.f22], axis=1))


def fused_loss_terms(seq: PackedSequence, weights, ks, kd, idx, with_grad=True):
    """Loss (m,), gradient (m, 2) and GN Hessian (m, 2, 2) in log params for vertices idx.

    Parameters
    ----------
    seq : PackedSequence; weights : (N,) frame weights;
    ks, kd : (m,) positive parameters of the vertices ``idx`` (m,) int64;
    with_grad : False skips derivatives (gradient and Hessian are then zeros).
    """
    dt = seq.dt
    m = idx.shape[0]
    F = _stack(transition(ks, kd, dt))
    if with_grad:
        dF = transition_derivatives(ks, kd, dt)
        Fs, Fd = _stack(dF.d_ks), _stack(dF.d_kd)
    else:
        Fs = Fd = F
    loss = np.empty(m)
    grad = np.zeros((m, 2))
    hess = np.zeros((m, 2, 2))
    _kernel(np.ascontiguousarray(idx, dtype=np.int64), seq.qq, seq.aa, seq.bb, seq.cc, dt,
            np.ascontiguousarray(ks, dtype=np.float64), np.ascontiguousarray(kd, dtype=np.float64),
            F, Fs, Fd, seq.x0, seq.v0, seq.x_D, np.ascontiguousarray(weights, dtype=np.float64),
            with_grad, loss, grad, hess)
    return loss, grad, hess
