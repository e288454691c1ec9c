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
nine eigenvalues at zero gives the PSD-projected stiffness. The element-block
assembly that uses these modes is ``fem.materials.stiffness``.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .svd import rotation_svd3, symmetric_eigen3

_SQRT_HALF = math.sqrt(0.5)
_QUOTIENT_TOL = 1e-7   # relative gap below which a quotient is replaced by its limit


@numba.njit(cache=True, inline="always")
def _quotient(num, den, limit, scale):
    if abs(den) > _QUOTIENT_TOL * scale:
        return num / den
    return limit


@numba.njit(cache=True, inline="always")
def diagonal_modes(s, mu, h1, h2, project, lam, D, A, B, w, Q, keep_block=False):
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
        symmetric_eigen3(B, w, Q)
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
        rotation_svd3(F[e], U, s, V, A)
        lam = np.empty(9)
        D = np.empty((9, 3, 3))
        diagonal_modes(s, mu, h1[e], h2[e], project, lam, D, A, B, w, Qe)
        for k in range(9):
            Qk = U @ D[k] @ V.T
            for i in range(3):
                for j in range(3):
                    for p in range(3):
                        for q in range(3):
                            C[e, i, j, p, q] += lam[k] * Qk[i, j] * Qk[p, q]
    return C
