"""Element Hessian blocks and their CSR assembly from the diagonal-space modes (numba).

One fused pass per element: rotation SVD (``fem.materials.svd``), the nine eigen-modes, clamped
when projecting (``fem.materials.modes``), and the 12x12 block vol B^T (dP/dF) B, scattered
straight into the fixed CSR pattern.
"""
from __future__ import annotations

import numba
import numpy as np

from .modes import diagonal_modes
from .svd import chunks, rotation_svd3


@numba.njit(cache=True, inline="always")
def _element_block(e, F, G, vol, mu, h1, h2, project, U, V, s, A, B, Qe, w, lam, D, GV, M, g, He, P):
    """Upper triangle of element ``e``'s (12, 12) Hessian into ``He`` (the rest are scratch):
    He = vol_e sum_k lam_k g_k g_k^T over the nine diagonal-space modes (clamped if ``project``).

    Where the 3x3 scaling block A needs no projection (``diagonal_modes(keep_block=True)``),
    its three modes are replaced by A on the basis e_i e_i^T: He += vol_e sum_ij A_ij p_i p_j^T
    with p_i = G (u_i v_i^T)^T (rows of ``P``): no eigen-decomposition."""
    rotation_svd3(F[e], U, s, V, A)
    coupled = diagonal_modes(s, mu, h1[e], h2[e], project, lam, D, A, B, w, Qe, True)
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
    n, size = chunks(m)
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
