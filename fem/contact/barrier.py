"""IPC's log barrier on squared point-triangle distances (Li et al. 2020)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from fem.distance import point_triangle_distance_gradient, point_triangle_distance_hessian, psd_projection

from .scatter import XCache, scatter_gradient, scatter_hessian
from .surface import ContactStats, ContactSurface


class BarrierContact:
    """IPC log-barrier contact potential on a :class:`ContactSurface`.

    Parameters
    ----------
    surface : ContactSurface
    dhat : float
        Activation distance d_hat, metres (> 0).
    stiffness : float
        Barrier stiffness kappa, J / m^4 (the barrier acts on squared distances).
    project : bool
        PSD-project each pair's 12x12 Hessian (Newton needs it; False gives the
        exact Hessian, for derivative checks).

    Notes
    -----
    x is (3n,) node-major. ``energy`` is ``inf`` when a pair touches (s <= 0):
    a line search then backs off.
    """

    def __init__(self, surface: ContactSurface, dhat: float, stiffness: float, project: bool = True):
        if not (np.isfinite(dhat) and dhat > 0):
            raise ValueError(f"dhat must be a finite distance > 0 (e.g. 1 % of the mean edge length), got {dhat}")
        if not (np.isfinite(stiffness) and stiffness > 0):
            raise ValueError(f"barrier stiffness must be finite and > 0, got {stiffness}")
        self.surface, self.dhat, self.kappa, self.project = surface, float(dhat), float(stiffness), project
        self._cache = XCache()

    def _pairs(self, x):
        return self._cache.get(x, lambda x: self.surface.candidates(x.reshape(-1, 3), self.dhat))

    def _b(self, s):
        sh = self.dhat ** 2
        return -self.kappa * (s - sh) ** 2 * np.log(s / sh)

    def _db(self, s):
        sh = self.dhat ** 2
        return -self.kappa * (s - sh) * (2 * np.log(s / sh) - sh / s + 1)

    def _d2b(self, s):
        sh = self.dhat ** 2
        return -self.kappa * (2 * np.log(s / sh) + (s - sh) * (s + sh) / s ** 2 + 2 * (s - sh) / s)

    def energy(self, x) -> float:
        c = self._pairs(np.asarray(x, dtype=np.float64))
        if np.any(c.s <= 0):
            return np.inf
        return float(self._b(c.s).sum())

    def gradient(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        c = self._pairs(x)
        X = x.reshape(-1, 3)
        p, t = X[c.nodes[:, 0]], X[c.nodes[:, 1:]]
        g = point_triangle_distance_gradient(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        return scatter_gradient(c.nodes, self._db(c.s)[:, None] * g, len(X))

    has_exact_hessian = True

    def hessian(self, x, project: bool | None = None) -> sp.csr_matrix:
        """(3n, 3n) CSR barrier Hessian, each pair's 12x12 block PSD-projected unless ``project``
        (default ``self.project``) is False: Newton's exact steps near convergence ask for the
        exact one (the projected barrier turns a resting contact's quadratic tail linear)."""
        x = np.asarray(x, dtype=np.float64)
        c = self._pairs(x)
        X = x.reshape(-1, 3)
        p, t = X[c.nodes[:, 0]], X[c.nodes[:, 1:]]
        g = point_triangle_distance_gradient(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        H = point_triangle_distance_hessian(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        H = self._d2b(c.s)[:, None, None] * g[:, :, None] * g[:, None, :] + self._db(c.s)[:, None, None] * H
        project = self.project if project is None else project
        return scatter_hessian(c.nodes, psd_projection(H) if project else H, len(X))

    def max_step(self, x, dx) -> float:
        return self.surface.max_step(np.asarray(x, float).reshape(-1, 3), np.asarray(dx, float).reshape(-1, 3))

    def forces(self, x) -> np.ndarray:
        """(n, 3) contact forces -grad E on the nodes, newtons."""
        return -self.gradient(x).reshape(-1, 3)

    def stats(self, x, depth: float | None = None) -> ContactStats:
        """Active pairs, closest distance and penetration (searched within ``depth``, default 10 d_hat)."""
        X = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        c = self._pairs(np.asarray(x, dtype=np.float64))
        v, dep = self.surface.penetration(X, 10 * self.dhat if depth is None else depth)
        return ContactStats(int(len(c.s)), float(np.sqrt(c.s.min())) if len(c.s) else np.inf,
                            float(dep.max(initial=0.0)), int(len(v)))


def barrier_stiffness(force: float, dhat: float) -> float:
    """Barrier stiffness kappa (J/m^4) whose repulsion at d = d_hat / 2 equals ``force`` (N).

    At s = s_hat / 4 the barrier force magnitude is ``|b'(s)| 2 d = (3/4)(3 + 2 ln 4) kappa d_hat^3``.
    """
    return float(force / (0.75 * (3.0 + 2.0 * np.log(4.0)) * dhat ** 3))
