"""Diagonal-space stiffness of isotropic energies Psi = mu/2 (|F|^2 - 3) + h(J).

Irving 2004 / Teran 2005 (NOTES §4): with F = U diag(sigma) V^T, U and V
rotations and the smallest singular value carrying the sign of det F, the
stiffness dP/dF splits into a 3x3 block A_ij = Psi_,ij on the diagonal of
F-hat and three 2x2 blocks [[a, b], [b, a]] on (dF-hat_ij, dF-hat_ji) whose
eigenvalues are

    a + b = (Psi_,i - Psi_,j) / (sigma_i - sigma_j)   (symmetric mode)
    a - b = (Psi_,i + Psi_,j) / (sigma_i + sigma_j)   (antisymmetric/twist mode)

evaluated through these generic difference quotients (any Psi(sigma) works)
with the limit Psi_,ii -/+ Psi_,ij when the denominator vanishes. Clamping the
nine eigenvalues at zero gives the PSD-projected stiffness. The kernels are
numba-compiled loops over elements (one fused pass: SVD, eigen-split,
projection, and the 12x12 element block).
"""
from __future__ import annotations

import math

import numba
import numpy as np

_SQRT_HALF = math.sqrt(0.5)
_QUOTIENT_TOL = 1e-7   # relative gap below which a quotient is replaced by its limit
_PAIRS = ((0, 1), (0, 2), (1, 2))


@numba.njit(cache=True, inline="always")
def _rotation_svd(F, U, s, V, A):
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
def _symmetric_eigen3(B, w, Q):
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
def _quotient(num, den, limit, scale):
    if abs(den) > _QUOTIENT_TOL * scale:
        return num / den
    return limit


@numba.njit(cache=True, inline="always")
def _diagonal_modes(s, mu, h1, h2, project, lam, D, A, B, w, Q, keep_block=False):
    """Nine eigen-modes of the diagonal-space stiffness of Psi = mu/2|s|^2 + h(J).

    Fills lam (9,) with eigenvalues (clamped at 0 when ``project``) and
    D (9, 3, 3) with the orthonormal diagonal-space mode matrices
    (dP-hat = sum_k lam_k <D_k, dF-hat> D_k). A, B, Q (3, 3), w (3,) are scratch.

    ``keep_block``: when the 3x3 block A = Psi_,ij needs no projection (``project`` False, or A
    positive definite by Sylvester's criterion: most elements), skip its eigen-decomposition,
    leave it in ``A`` and return True; modes 0-2 (lam, D) are then not filled and the caller
    uses A on the basis e_i e_i^T directly. Otherwise (and without ``keep_block``) return False."""
    c0 = s[1] * s[2]
    c1 = s[0] * s[2]
    c2 = s[0] * s[1]
    d0 = mu * s[0] + h1 * c0          # Psi_,i
    d1 = mu * s[1] + h1 * c1
    d2 = mu * s[2] + h1 * c2
    A[0, 0] = mu + h2 * c0 * c0       # Psi_,ij
    A[1, 1] = mu + h2 * c1 * c1
    A[2, 2] = mu + h2 * c2 * c2
    A[0, 1] = A[1, 0] = h2 * c0 * c1 + h1 * s[2]
    A[0, 2] = A[2, 0] = h2 * c0 * c2 + h1 * s[1]
    A[1, 2] = A[2, 1] = h2 * c1 * c2 + h1 * s[0]
    coupled = keep_block and (not project or (
        A[0, 0] > 0.0 and A[0, 0] * A[1, 1] - A[0, 1] * A[0, 1] > 0.0
        and A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[1, 2])
        - A[0, 1] * (A[0, 1] * A[2, 2] - A[1, 2] * A[0, 2])
        + A[0, 2] * (A[0, 1] * A[1, 2] - A[1, 1] * A[0, 2]) > 0.0))
    for k in range(9):
        for i in range(3):
            for j in range(3):
                D[k, i, j] = 0.0
    if not coupled:
        for i in range(3):
            for j in range(3):
                B[i, j] = A[i, j]
        _symmetric_eigen3(B, w, Q)
        for k in range(3):
            lam[k] = w[k]
            for i in range(3):
                D[k, i, i] = Q[i, k]
    else:
        for k in range(3):
            lam[k] = 0.0
    for n in range(3):
        i = 0 if n < 2 else 1
        j = 1 if n == 0 else 2
        di = d0 if i == 0 else d1
        dj = d1 if j == 1 else d2
        scale = abs(s[i]) + abs(s[j]) + 1e-300
        mean_ii = 0.5 * (A[i, i] + A[j, j])
        lam[3 + 2 * n] = _quotient(di - dj, s[i] - s[j], mean_ii - A[i, j], scale)   # a + b
        lam[4 + 2 * n] = _quotient(di + dj, s[i] + s[j], mean_ii + A[i, j], scale)   # a - b
        D[3 + 2 * n, i, j] = _SQRT_HALF
        D[3 + 2 * n, j, i] = _SQRT_HALF
        D[4 + 2 * n, i, j] = _SQRT_HALF
        D[4 + 2 * n, j, i] = -_SQRT_HALF
    if project:
        for k in range(9):
            if lam[k] < 0.0:
                lam[k] = 0.0
    return coupled


@numba.njit(cache=True, inline="always")
def _chunks(m):
    """Work split for prange: scratch buffers are allocated once per chunk, not per element."""
    n = max(1, min(m, 64))
    return n, (m + n - 1) // n


@numba.njit(cache=True, inline="always")
def _element_block(e, F, G, vol, mu, h1, h2, project, U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P):
    """Upper triangle of element ``e``'s (12, 12) Hessian into ``He`` (the rest are scratch):
    He = vol_e sum_k lam_k g_k g_k^T over the nine diagonal-space modes (clamped if ``project``).

    Where the 3x3 scaling block A needs no projection (``_diagonal_modes(keep_block=True)``),
    its three modes are replaced by A on the basis e_i e_i^T: He += vol_e sum_ij A_ij p_i p_j^T
    with p_i = G (u_i v_i^T)^T (rows of ``P``): no eigen-decomposition."""
    _rotation_svd(F[e], U, s, V, A)
    coupled = _diagonal_modes(s, mu, h1[e], h2[e], project, lam, D, A, B, w, Qe, True)
    for a in range(4):
        for c in range(3):
            GV[a, c] = G[e, a, 0] * V[0, c] + G[e, a, 1] * V[1, c] + G[e, a, 2] * V[2, c]
    for r in range(12):
        for q in range(12):
            He[r, q] = 0.0
    if coupled:
        # p_i[3a + j] = (G V)[a, i] U[j, i]: the gradient of <u_i v_i^T, F> w.r.t. the nodes
        for i in range(3):
            for a in range(4):
                for j in range(3):
                    P[i, 3 * a + j] = GV[a, i] * U[j, i]
        for i in range(3):
            for q in range(12):   # g = vol sum_j A_ij p_j
                g[q] = vol[e] * (A[i, 0] * P[0, q] + A[i, 1] * P[1, q] + A[i, 2] * P[2, q])
            for r in range(12):
                pr = P[i, r]
                for q in range(r, 12):
                    He[r, q] += pr * g[q]
    for k in range(9):
        if lam[k] == 0.0:
            continue
        # g = G Q^T with Q = U D V^T:  g[a, i] = sum_c GV[a, c] M[c, i],  M = D^T U^T
        for c in range(3):
            for i in range(3):
                M[c, i] = D[k, 0, c] * U[i, 0] + D[k, 1, c] * U[i, 1] + D[k, 2, c] * U[i, 2]
        for a in range(4):
            for i in range(3):
                g[3 * a + i] = GV[a, 0] * M[0, i] + GV[a, 1] * M[1, i] + GV[a, 2] * M[2, i]
        wk = vol[e] * lam[k]
        for r in range(12):
            wr = wk * g[r]
            for q in range(r, 12):
                He[r, q] += wr * g[q]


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
    n, size = _chunks(m)
    for c in numba.prange(n):
        A = np.empty((3, 3))
        for e in range(c * size, min(m, (c + 1) * size)):
            _rotation_svd(F[e], U[e], S[e], V[e], A)
    return U, S, V


@numba.njit(cache=True, parallel=True)
def stiffness_tensors(F, mu, h1, h2, project):
    """(m, 3, 3, 3, 3) dP/dF (C[e, i, j, k, l] = dP_ij/dF_kl), PSD-projected when ``project``.

    ``h1``, ``h2`` : (m,) h'(J), h''(J) of the volumetric term at each element.
    """
    m = F.shape[0]
    C = np.zeros((m, 3, 3, 3, 3))
    for e in numba.prange(m):
        U = np.empty((3, 3))
        V = np.empty((3, 3))
        s = np.empty(3)
        A = np.empty((3, 3))
        B = np.empty((3, 3))
        Qe = np.empty((3, 3))
        w = np.empty(3)
        _rotation_svd(F[e], U, s, V, A)
        lam = np.empty(9)
        D = np.empty((9, 3, 3))
        _diagonal_modes(s, mu, h1[e], h2[e], project, lam, D, A, B, w, Qe)
        for k in range(9):
            Qk = U @ D[k] @ V.T
            for i in range(3):
                for j in range(3):
                    for p in range(3):
                        for q in range(3):
                            C[e, i, j, p, q] += lam[k] * Qk[i, j] * Qk[p, q]
    return C


@numba.njit(cache=True)
def _block_scratch():
    """Scratch buffers of ``_element_block`` (allocated once per thread chunk, not per element):
    U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P."""
    return (np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty((3, 3)),
            np.empty((3, 3)), np.empty(3), np.empty(9), np.empty((9, 3, 3)), np.empty((4, 3)),
            np.empty((3, 3)), np.empty(12), np.empty((12, 12)), np.empty((3, 12)))


@numba.njit(cache=True, parallel=True)
def element_hessians(F, G, vol, mu, h1, h2, project):
    """(m, 12, 12) element Hessian blocks vol * B^T (dP/dF) B of P1 tets, node-major dofs.

    Parameters
    ----------
    F : (m, 3, 3) deformation gradients.
    G : (m, 4, 3) P1 basis gradients.
    vol : (m,) rest volumes.
    mu : float, h1, h2 : (m,) h'(J), h''(J).
    project : bool, clamp the nine diagonal-space eigenvalues at zero (PSD).
    """
    m = F.shape[0]
    H = np.empty((m, 12, 12))
    n, size = _chunks(m)
    for chunk in numba.prange(n):
        U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P = _block_scratch()
        for e in range(chunk * size, min(m, (chunk + 1) * size)):
            _element_block(e, F, G, vol, mu, h1, h2, project, U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P)
            for r in range(12):
                for q in range(r, 12):
                    H[e, r, q] = He[r, q]
                    H[e, q, r] = He[r, q]
    return H


@numba.njit(cache=True)
def assemble_hessian(F, G, vol, mu, h1, h2, project, T, indptr, block_slot, nnz):
    """(nnz,) CSR data of the assembled Hessian: element blocks computed and scattered in one
    serial pass in element order (no (m, 12, 12) buffer; the fastest path on one thread).

    ``block_slot[e, a, b]`` is the data index of entry (3 T[e, a], 3 T[e, b]); the 3x3 block of
    rows 3 T[e, a] + r starts at indptr[3 T[e, a] + r] + (block_slot - indptr[3 T[e, a]]).
    """
    data = np.zeros(nnz)
    U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P = _block_scratch()
    for e in range(F.shape[0]):
        _element_block(e, F, G, vol, mu, h1, h2, project, U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P)
        _scatter_block(e, He, T, indptr, block_slot, data)
    return data


@numba.njit(cache=True, parallel=True)
def assemble_hessian_threads(F, G, vol, mu, h1, h2, project, T, indptr, block_slot, nnz, n_parts):
    """``assemble_hessian`` on ``n_parts`` threads: each takes a contiguous range of elements,
    fused (compute + scatter) into its own (nnz,) accumulator, and the parts are summed at the
    end (n_parts x nnz memory, no (m, 12, 12) buffer, no write conflicts)."""
    m = F.shape[0]
    size = (m + n_parts - 1) // n_parts
    acc = np.zeros((n_parts, nnz))
    for p in numba.prange(n_parts):
        U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P = _block_scratch()
        for e in range(p * size, min(m, (p + 1) * size)):
            _element_block(e, F, G, vol, mu, h1, h2, project, U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P)
            _scatter_block(e, He, T, indptr, block_slot, acc[p])
    data = acc[0].copy()
    for p in range(1, n_parts):
        data += acc[p]
    return data


@numba.njit(cache=True, inline="always")
def _scatter_block(e, He, T, indptr, block_slot, data):
    """Add element ``e``'s symmetric (12, 12) block (upper triangle in ``He``) into CSR ``data``."""
    for r in range(12):
        for q in range(r):
            He[r, q] = He[q, r]
    for a in range(4):
        ra = 3 * T[e, a]
        for b in range(4):
            k0 = block_slot[e, a, b] - indptr[ra]
            for r in range(3):
                start = indptr[ra + r] + k0
                for q in range(3):
                    data[start + q] += He[3 * a + r, 3 * b + q]
