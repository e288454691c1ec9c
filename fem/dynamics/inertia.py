"""The backward-Euler incremental potential's inertial term and the masses it needs."""
from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from fem.potentials import lumped_masses


def check_dt(dt, name="time step"):
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"{name} must be a finite number > 0 (seconds), got {dt}; "
                         "use 1 / fps of the motion")


def lumped_mass(X: np.ndarray, T: np.ndarray, density: float) -> np.ndarray:
    """(n,) lumped nodal masses (kg): a quarter of each tet's mass on each corner.

    Parameters
    ----------
    X : (n, 3) float64 rest positions (m).
    T : (m, 4) int tets.
    density : float, kg/m^3, > 0.
    """
    if not (math.isfinite(density) and density > 0):
        raise ValueError(f"density must be a finite number > 0 (kg/m^3; flesh ~1000), got {density}")
    return lumped_masses(X, T, density)


class Inertia:
    """Inertial term of backward Euler, ``1/(2 h^2) sum_i m_i |x_i - x~_i|^2``.

    Parameters
    ----------
    mass : (n,) float64 nodal masses (kg), >= 0.
    x_tilde : (3n,) float64 predictor x_n + h v_n + h^2 g.
    h : float, time step (s), > 0.
    """

    anchors = True          # the mass term removes the rigid null space
    force_scale = 0.0

    def __init__(self, mass: np.ndarray, x_tilde: np.ndarray, h: float):
        check_dt(h)
        self.m3 = np.repeat(np.asarray(mass, dtype=np.float64), 3)
        self.x_tilde = np.asarray(x_tilde, dtype=np.float64).ravel()
        if self.x_tilde.shape != self.m3.shape:
            raise ValueError(f"x_tilde must be (3n,) = {self.m3.shape}, got {self.x_tilde.shape}")
        self.h = float(h)
        n = len(self.m3)
        self._H = sp.csr_matrix((self.m3 / self.h ** 2, np.arange(n), np.arange(n + 1)), shape=(n, n))

    def energy(self, x) -> float:
        r = np.asarray(x) - self.x_tilde
        return float(0.5 * (self.m3 * r * r).sum() / self.h ** 2)

    def gradient(self, x) -> np.ndarray:
        return self.m3 * (np.asarray(x) - self.x_tilde) / self.h ** 2

    def hessian(self, x) -> sp.csr_matrix:
        return self._H.copy()
