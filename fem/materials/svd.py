"""Small dense decompositions inside numba element loops: the rotation SVD of a 3x3 F (signed
singular values, det U = det V = +1) and the Jacobi eigen-decomposition of a symmetric 3x3."""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def rotation_svd3(F, U, s, V, A):
    """One-sided Jacobi SVD of one 3x3 F into rotations U, V (det +1) and
    signed singular values s (|s0| >= |s1| >= |s2|, s2 < 0 iff det F < 0).
    ``A`` is a (3, 3) scratch buffer (no allocation in the element loop)."""
    for i in range(3):
        for j in range(3):
            A[i, j] = F[i, j]
            V[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(20):
        rotated = False
        for pair in range(3):
            p = 0 if pair < 2 else 1
            q = 1 if pair == 0 else 2
            alpha = A[0, p] ** 2 + A[1, p] ** 2 + A[2, p] ** 2
            beta = A[0, q] ** 2 + A[1, q] ** 2 + A[2, q] ** 2
            gamma = A[0, p] * A[0, q] + A[1, p] * A[1, q] + A[2, p] * A[2, q]
            if gamma == 0.0 or abs(gamma) <= 1e-15 * math.sqrt(alpha * beta):
                continue
            rotated = True
            zeta = (beta - alpha) / (2.0 * gamma)
            t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
            c = 1.0 / math.sqrt(1.0 + t * t)
            sn = c * t
            for i in range(3):
                ap = A[i, p]
                aq = A[i, q]
                A[i, p] = c * ap - sn * aq
                A[i, q] = sn * ap + c * aq
                vp = V[i, p]
                vq = V[i, q]
                V[i, p] = c * vp - sn * vq
                V[i, q] = sn * vp + c * vq
        if not rotated:
            break
    # sort columns by norm, descending; swaps keep det V = +1 by negating the other column
    for p, q in ((0, 1), (1, 2), (0, 1)):
        np_ = A[0, p] ** 2 + A[1, p] ** 2 + A[2, p] ** 2
        nq = A[0, q] ** 2 + A[1, q] ** 2 + A[2, q] ** 2
        if nq > np_:
            for i in range(3):
                ap = A[i, p]
                A[i, p] = A[i, q]
                A[i, q] = -ap
                vp = V[i, p]
                V[i, p] = V[i, q]
                V[i, q] = -vp
    n0 = math.sqrt(A[0, 0] ** 2 + A[1, 0] ** 2 + A[2, 0] ** 2)
    if n0 == 0.0:
        for i in range(3):
            for j in range(3):
                U[i, j] = 1.0 if i == j else 0.0
            s[i] = 0.0
        return
    for i in range(3):
        U[i, 0] = A[i, 0] / n0
    d = U[0, 0] * A[0, 1] + U[1, 0] * A[1, 1] + U[2, 0] * A[2, 1]
    for i in range(3):
        U[i, 1] = A[i, 1] - d * U[i, 0]
    l1 = math.sqrt(U[0, 1] ** 2 + U[1, 1] ** 2 + U[2, 1] ** 2)
    if l1 <= 1e-12 * n0:  # rank-1 F: any unit vector orthogonal to u0
        k = 0
        if abs(U[1, 0]) < abs(U[k, 0]):
            k = 1
        if abs(U[2, 0]) < abs(U[k, 0]):
            k = 2
        for i in range(3):
            U[i, 1] = (1.0 if i == k else 0.0) - U[k, 0] * U[i, 0]
        l1 = math.sqrt(U[0, 1] ** 2 + U[1, 1] ** 2 + U[2, 1] ** 2)
    for i in range(3):
        U[i, 1] /= l1
    U[0, 2] = U[1, 0] * U[2, 1] - U[2, 0] * U[1, 1]
    U[1, 2] = U[2, 0] * U[0, 1] - U[0, 0] * U[2, 1]
    U[2, 2] = U[0, 0] * U[1, 1] - U[1, 0] * U[0, 1]
    s[0] = n0
    s[1] = U[0, 1] * A[0, 1] + U[1, 1] * A[1, 1] + U[2, 1] * A[2, 1]
    s[2] = U[0, 2] * A[0, 2] + U[1, 2] * A[1, 2] + U[2, 2] * A[2, 2]


@numba.njit(cache=True, inline="always")
def symmetric_eigen3(B, w, Q):
    """Cyclic Jacobi eigen-decomposition of a symmetric 3x3 B (overwritten): B = Q diag(w) Q^T."""
    for i in range(3):
        for j in range(3):
            Q[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(30):
        off = B[0, 1] ** 2 + B[0, 2] ** 2 + B[1, 2] ** 2
        scale = B[0, 0] ** 2 + B[1, 1] ** 2 + B[2, 2] ** 2
        if off == 0.0 or off <= 1e-32 * scale:
            break
        for pair in range(3):
            p = 0 if pair < 2 else 1
            q = 1 if pair == 0 else 2
            if B[p, q] == 0.0:
                continue
            theta = (B[q, q] - B[p, p]) / (2.0 * B[p, q])
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
            c = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * c
            for k in range(3):  # B <- B J
                bkp = B[k, p]
                bkq = B[k, q]
                B[k, p] = c * bkp - sn * bkq
                B[k, q] = sn * bkp + c * bkq
            for k in range(3):  # B <- J^T B
                bpk = B[p, k]
                bqk = B[q, k]
                B[p, k] = c * bpk - sn * bqk
                B[q, k] = sn * bpk + c * bqk
            for k in range(3):
                qkp = Q[k, p]
                qkq = Q[k, q]
                Q[k, p] = c * qkp - sn * qkq
                Q[k, q] = sn * qkp + c * qkq
    for i in range(3):
        w[i] = B[i, i]


@numba.njit(cache=True, inline="always")
def chunks(m):
    """Work split for prange: scratch buffers are allocated once per chunk, not per element."""
    n = max(1, min(m, 64))
    return n, (m + n - 1) // n


@numba.njit(cache=True, parallel=True)
def rotation_svd(F):
    """Batched rotation SVD.

    Parameters
    ----------
    F : (m, 3, 3) float64

    Returns
    -------
    U : (m, 3, 3) rotations, sigma : (m, 3) signed singular values, V : (m, 3, 3) rotations,
    with F = U diag(sigma) V^T.
    """
    m = F.shape[0]
    U = np.empty((m, 3, 3))
    S = np.empty((m, 3))
    V = np.empty((m, 3, 3))
    n, size = chunks(m)
    for c in numba.prange(n):
        A = np.empty((3, 3))
        for e in range(c * size, min(m, (c + 1) * size)):
            rotation_svd3(F[e], U[e], S[e], V[e], A)
    return U, S, V
