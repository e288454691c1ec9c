"""Neo-Hookean flesh, plain and invertible (NOTES §4).

    Psi(F) = mu/2 (tr F^T F - 3) + h(J),   h(J) = -mu ln J + lam/2 (ln J)^2
    P(F)   = mu F + h'(J) cof F            (cof F = dJ/dF = J F^{-T})

Energy and stress need no SVD. The energy is evaluated from D = F − I so that it
keeps relative precision at small strain, where tr FᵀF − 3 and ln J cancel:

    Psi = mu (|sym D|^2 − (tr D)^2/2) − mu det D + mu (j − log1p j) + lam/2 log1p(j)^2,
    j = J − 1 = tr D + (principal 2x2 minors of D) + det D

(the same function: |F|^2 − 3 = |D|^2 + 2 tr D, and the minors are
((tr D)^2 − tr D^2)/2), so the O(|D|) terms cancel exactly, not in round-off. The plain model has no value for J <= 0: its
energy is +inf there (so a line search backs away) and its stress/stiffness
raise ``InvertedElementError``. The invertible model replaces h below the
compression threshold J_t by its second-order Taylor expansion about J_t
(first-order stress, frozen stiffness), so energy, stress and stiffness are
finite and C^2 through J = 0 and for inverted elements. The stiffness of both
is the diagonal-space form of Irving 2004 / Teran 2005 with the 3x3 and 2x2
blocks projected to PSD (``fem.materials.modes``, ``fem.materials.stiffness``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .stiffness import element_hessians
from .modes import stiffness_tensors


class InvertedElementError(ValueError):
    """The plain neo-Hookean model evaluated on elements with det F <= 0."""


def _check_lame(mu: float, lam: float) -> None:
    if not (math.isfinite(mu) and mu > 0):
        raise ValueError(f"mu must be a finite number > 0 (Pa), got {mu}; "
                         f"use from_youngs(E, nu) with E > 0 and -1 < nu < 0.5")
    if not (math.isfinite(lam) and lam > 0):
        raise ValueError(f"lam must be a finite number > 0 (Pa), got {lam}; "
                         f"use a Poisson ratio 0 < nu < 0.5")


def _lame_from_youngs(E: float, nu: float) -> dict:
    if not (math.isfinite(E) and E > 0):
        raise ValueError(f"Young's modulus E must be > 0, got {E}")
    if not -1.0 < nu < 0.5:
        raise ValueError(f"Poisson ratio nu must be in (-1, 0.5), got {nu}")
    return dict(mu=E / (2.0 * (1.0 + nu)), lam=E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)))


def determinants(F: np.ndarray) -> np.ndarray:
    """(m,) det F for F (m, 3, 3), as the triple product of the columns."""
    return _determinants(np.ascontiguousarray(F, dtype=np.float64))


def cofactors(F: np.ndarray) -> np.ndarray:
    """(m, 3, 3) cof F = dJ/dF: column j is f_{j+1} x f_{j+2} (f_j the columns of F)."""
    return _cofactors(np.ascontiguousarray(F, dtype=np.float64))


# numba loops: numpy's cross on strided (m, 3) column slices is a hot spot of every Newton solve
@numba.njit(cache=True)
def _determinants(F):
    m = F.shape[0]
    J = np.empty(m)
    for e in range(m):
        J[e] = (F[e, 0, 0] * (F[e, 1, 1] * F[e, 2, 2] - F[e, 2, 1] * F[e, 1, 2])
                - F[e, 1, 0] * (F[e, 0, 1] * F[e, 2, 2] - F[e, 2, 1] * F[e, 0, 2])
                + F[e, 2, 0] * (F[e, 0, 1] * F[e, 1, 2] - F[e, 1, 1] * F[e, 0, 2]))
    return J


@numba.njit(cache=True)
def _cofactors(F):
    m = F.shape[0]
    C = np.empty((m, 3, 3))
    for e in range(m):
        for j in range(3):
            a, b = (j + 1) % 3, (j + 2) % 3
            C[e, 0, j] = F[e, 1, a] * F[e, 2, b] - F[e, 2, a] * F[e, 1, b]
            C[e, 1, j] = F[e, 2, a] * F[e, 0, b] - F[e, 0, a] * F[e, 2, b]
            C[e, 2, j] = F[e, 0, a] * F[e, 1, b] - F[e, 1, a] * F[e, 0, b]
    return C


@numba.njit(cache=True)
def _strain_invariants(D):
    """Per D = F − I: s = |sym D|² − (tr D)²/2, j = det(I + D) − 1 = tr D + minors + det D, det D."""
    n = D.shape[0]
    s = np.empty(n)
    j = np.empty(n)
    det = np.empty(n)
    for e in range(n):
        a, b, c = D[e, 0, 0], D[e, 0, 1], D[e, 0, 2]
        d, f, g = D[e, 1, 0], D[e, 1, 1], D[e, 1, 2]
        p, q, r = D[e, 2, 0], D[e, 2, 1], D[e, 2, 2]
        tr = a + f + r
        s[e] = (a * a + f * f + r * r - 0.5 * tr * tr
                + 0.5 * ((b + d) ** 2 + (c + p) ** 2 + (g + q) ** 2))
        det[e] = a * (f * r - g * q) - b * (d * r - g * p) + c * (d * q - f * p)
        j[e] = tr + ((a * f - b * d) + (a * r - c * p) + (f * r - g * q)) + det[e]
    return s, j, det


# j − log1p(j) = sum_{k>=2} (−1)^k j^k / k; 18 terms reach round-off for |j| < 0.1
_SERIES_J = 0.1
_LOG_COEF = np.array([(-1.0) ** k / k for k in range(2, 20)])


def _j_minus_log1p(j: np.ndarray) -> np.ndarray:
    """(m,) j − log1p(j) for j > −1 without cancellation at small j (a series there)."""
    small = np.abs(j) < _SERIES_J
    js = np.where(small, j, 0.0)
    series = np.full_like(js, _LOG_COEF[-1])
    for c in _LOG_COEF[-2::-1]:
        series = series * js + c
    with np.errstate(invalid="ignore", divide="ignore"):
        direct = j - np.log1p(np.where(small, 0.0, j))
    return np.where(small, js * js * series, direct)


def _rest_stable_energy(mu: float, lam: float, j, det) -> np.ndarray:
    """mu (j − det D) − mu ln J + lam/2 ln²J as −mu det D + mu (j − log1p j) + lam/2 log1p(j)²."""
    L = np.log1p(j)
    return -mu * det + mu * _j_minus_log1p(j) + 0.5 * lam * L * L


class _NeoHookeanFamily:
    """Shared triad for Psi = mu/2 (|F|^2 - 3) + h(J); subclasses give h and its derivatives."""

    mu: float
    lam: float

    def volumetric(self, J: np.ndarray, order: int) -> tuple[np.ndarray, ...]:  # pragma: no cover
        raise NotImplementedError

    def volumetric_energy(self, j: np.ndarray, det: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def energy(self, F: np.ndarray) -> np.ndarray:
        """(m,) energy density Psi(F) for F (m, 3, 3), accurate to relative round-off near F = I."""
        D = np.asarray(F, dtype=np.float64) - np.eye(3)
        s, j, det = _strain_invariants(np.ascontiguousarray(D))
        return self.mu * s + self.volumetric_energy(j, det)

    def gradient(self, F: np.ndarray) -> np.ndarray:
        """(m, 3, 3) first Piola-Kirchhoff stress P = dPsi/dF."""
        J = determinants(F)
        (h1,) = self.volumetric(J, 1)
        return self.mu * F + h1[:, None, None] * cofactors(F)

    def hessian(self, F: np.ndarray, project: bool = True) -> np.ndarray:
        """(m, 3, 3, 3, 3) stiffness dP_ij/dF_kl, PSD-projected in diagonal space when ``project``."""
        J = determinants(F)
        h1, h2 = self.volumetric(J, 2)
        return stiffness_tensors(np.ascontiguousarray(F), float(self.mu), h1, h2, project)

    def element_hessians(self, F: np.ndarray, G: np.ndarray, volumes: np.ndarray,
                         project: bool = True) -> np.ndarray:
        """(m, 12, 12) element blocks vol B^T (dP/dF) B for P1 gradients G (m, 4, 3)."""
        J = determinants(F)
        h1, h2 = self.volumetric(J, 2)
        return element_hessians(np.ascontiguousarray(F), G, volumes, float(self.mu), h1, h2, project)

    def stiffness_parameters(self, F: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(mu, h'(J) (m,), h''(J) (m,)): what the diagonal-space stiffness kernels need."""
        h1, h2 = self.volumetric(determinants(F), 2)
        return float(self.mu), np.ascontiguousarray(h1, dtype=np.float64), np.ascontiguousarray(h2, dtype=np.float64)

    @property
    def stiffness_scale(self) -> float:
        """A modulus (Pa) setting the scale of forces: mu + lam."""
        return self.mu + self.lam


@dataclass(frozen=True)
class NeoHookean(_NeoHookeanFamily):
    """Plain neo-Hookean (ln J); undefined for inverted elements (kept to show where it fails).

    Parameters
    ----------
    mu, lam : float, Lame parameters (Pa), both > 0.
    """
    mu: float
    lam: float

    def __post_init__(self):
        _check_lame(self.mu, self.lam)

    @classmethod
    def from_youngs(cls, E: float, nu: float) -> "NeoHookean":
        return cls(**_lame_from_youngs(E, nu))

    def volumetric_energy(self, j, det):
        """mu (j − det D) + h(1 + j), +inf where J = 1 + j <= 0."""
        bad = ~(j > -1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            e = _rest_stable_energy(self.mu, self.lam, np.where(bad, 0.0, j), det)
        return np.where(bad, np.inf, e)

    def volumetric(self, J, order):
        bad = ~(J > 0)
        if order == 0:
            with np.errstate(divide="ignore", invalid="ignore"):
                lnJ = np.log(np.where(bad, 1.0, J))
            h = -self.mu * lnJ + 0.5 * self.lam * lnJ**2
            return (np.where(bad, np.inf, h),)
        if bad.any():
            idx = np.flatnonzero(bad)
            raise InvertedElementError(
                f"plain neo-Hookean is undefined for {idx.size} inverted/collapsed element(s) "
                f"(det F <= 0, first: {idx[:5].tolist()}); use InvertibleNeoHookean for starts "
                f"or poses that invert elements")
        lnJ = np.log(J)
        h1 = (self.lam * lnJ - self.mu) / J
        if order == 1:
            return (h1,)
        return h1, (self.mu + self.lam - self.lam * lnJ) / J**2


@dataclass(frozen=True)
class InvertibleNeoHookean(_NeoHookeanFamily):
    """Neo-Hookean extrapolated below J = ``compression_threshold`` (finite for inverted elements).

    Parameters
    ----------
    mu, lam : float, Lame parameters (Pa), both > 0.
    compression_threshold : float in (0, 1), J_t below which h(J) is its Taylor expansion.
    """
    mu: float
    lam: float
    compression_threshold: float = 0.2

    def __post_init__(self):
        _check_lame(self.mu, self.lam)
        if not 0.0 < self.compression_threshold < 1.0:
            raise ValueError(f"compression_threshold must be in (0, 1), got {self.compression_threshold}")

    @classmethod
    def from_youngs(cls, E: float, nu: float, compression_threshold: float = 0.2) -> "InvertibleNeoHookean":
        return cls(**_lame_from_youngs(E, nu), compression_threshold=compression_threshold)

    def volumetric_energy(self, j, det):
        """mu (j − det D) + h(1 + j): the stable form above J_t, its Taylor expansion below."""
        Jt = self.compression_threshold
        below = 1.0 + j < Jt
        (h_below,) = self.volumetric(np.where(below, 1.0 + j, Jt), 0)
        above = _rest_stable_energy(self.mu, self.lam, np.where(below, 0.0, j), det)
        return np.where(below, self.mu * (j - det) + h_below, above)

    def volumetric(self, J, order):
        mu, lam, Jt = self.mu, self.lam, self.compression_threshold
        lnt = math.log(Jt)
        ht, h1t, h2t = -mu * lnt + 0.5 * lam * lnt**2, (lam * lnt - mu) / Jt, (mu + lam - lam * lnt) / Jt**2
        below = J < Jt
        lnJ = np.log(np.where(below, Jt, J))
        d = J - Jt
        if order == 0:
            return (np.where(below, ht + h1t * d + 0.5 * h2t * d**2, -mu * lnJ + 0.5 * lam * lnJ**2),)
        Jc = np.where(below, Jt, J)
        h1 = np.where(below, h1t + h2t * d, (lam * lnJ - mu) / Jc)
        if order == 1:
            return (h1,)
        return h1, np.where(below, h2t, (mu + lam - lam * lnJ) / Jc**2)
