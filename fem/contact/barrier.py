"""IPC's log barrier on squared point-triangle and (mollified) edge-edge distances (Li et al. 2020)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from fem.distance import point_triangle_distance_gradient, point_triangle_distance_hessian, psd_projection
from fem.edge_distance import (edge_edge_cross_squarednorm, edge_edge_cross_squarednorm_gradient,
                               edge_edge_cross_squarednorm_hessian, edge_edge_distance_gradient,
                               edge_edge_distance_hessian, mollifier, mollifier_derivative,
                               mollifier_second_derivative)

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
    a line search then backs off. With ``surface.edge_edge`` every edge-edge pair closer than
    d_hat adds ``m(c) b(s)`` (Li et al. 2020: ``s`` the squared segment distance of any
    region, ``m`` the mollifier of ``c = |e_a x e_b|^2``), summed without reweighting.
    """

    def __init__(self, surface: ContactSurface, dhat: float, stiffness: float, project: bool = True):
        if not (np.isfinite(dhat) and dhat > 0):
            raise ValueError(f"dhat must be a finite distance > 0 (e.g. 1 % of the mean edge length), got {dhat}")
        if not (np.isfinite(stiffness) and stiffness > 0):
            raise ValueError(f"barrier stiffness must be finite and > 0, got {stiffness}")
        self.surface, self.dhat, self.kappa, self.project = surface, float(dhat), float(stiffness), project
        self._cache, self._edge_cache = XCache(), XCache()

    def _pairs(self, x):
        return self._cache.get(x, lambda x: self.surface.candidates(x.reshape(-1, 3), self.dhat))

    def _edge_pairs(self, x):
        """EdgePairs at x, or None without edge-edge contact."""
        if not self.surface.edge_edge:
            return None
        return self._edge_cache.get(x, lambda x: self.surface.edge_candidates(x.reshape(-1, 3), self.dhat))

    def _edge_terms(self, X, e, order):
        """Per-pair mollified edge-edge barrier: energies (P,), gradients (P, 12) and, for
        order 2, exact Hessians (P, 12, 12) of m(c) b(s)."""
        q = X[e.nodes].transpose(1, 0, 2)
        c = edge_edge_cross_squarednorm(*q)
        m, b = mollifier(c, e.eps_x), self._b(e.s)
        if order == 0:
            return m * b
        dm, db = mollifier_derivative(c, e.eps_x), self._db(e.s)
        gs, gc = edge_edge_distance_gradient(*q, e.kind), edge_edge_cross_squarednorm_gradient(*q)
        g = (m * db)[:, None] * gs + (dm * b)[:, None] * gc
        if order == 1:
            return m * b, g
        outer = lambda a, w: a[:, :, None] * w[:, None, :]
        H = (m[:, None, None] * (self._d2b(e.s)[:, None, None] * outer(gs, gs)
                                 + db[:, None, None] * edge_edge_distance_hessian(*q, e.kind))
             + b[:, None, None] * (mollifier_second_derivative(c, e.eps_x)[:, None, None] * outer(gc, gc)
                                   + dm[:, None, None] * edge_edge_cross_squarednorm_hessian(*q))
             + (dm * db)[:, None, None] * (outer(gs, gc) + outer(gc, gs)))
        return m * b, g, H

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
        x = np.asarray(x, dtype=np.float64)
        c, e = self._pairs(x), self._edge_pairs(x)
        if np.any(c.s <= 0) or (e is not None and np.any(e.s <= 0)):
            return np.inf
        if e is None:
            return float(self._b(c.s).sum())
        return float(self._b(c.s).sum() + self._edge_terms(x.reshape(-1, 3), e, 0).sum())

    def gradient(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        c = self._pairs(x)
        X = x.reshape(-1, 3)
        p, t = X[c.nodes[:, 0]], X[c.nodes[:, 1:]]
        g = point_triangle_distance_gradient(p, t[:, 0], t[:, 1], t[:, 2], c.kind)
        g = self._db(c.s)[:, None] * g
        e = self._edge_pairs(x)
        if e is None or len(e.s) == 0:
            return scatter_gradient(c.nodes, g, len(X))
        return scatter_gradient(np.vstack([c.nodes, e.nodes]), np.vstack([g, self._edge_terms(X, e, 1)[1]]), len(X))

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
        nodes, e = c.nodes, self._edge_pairs(x)
        if e is not None and len(e.s):                  # both are 4-node pairs: one 12x12 block each
            nodes, H = np.vstack([nodes, e.nodes]), np.concatenate([H, self._edge_terms(X, e, 2)[2]])
        return scatter_hessian(nodes, psd_projection(H) if project else H, len(X))

    def max_step(self, x, dx) -> float:
        return self.surface.max_step(np.asarray(x, float).reshape(-1, 3), np.asarray(dx, float).reshape(-1, 3))

    def forces(self, x) -> np.ndarray:
        """(n, 3) contact forces -grad E on the nodes, newtons."""
        return -self.gradient(x).reshape(-1, 3)

    def stats(self, x, depth: float | None = None) -> ContactStats:
        """Active pairs (edge-edge among them), closest distance and penetration (searched within
        ``depth``, default 10 d_hat)."""
        x = np.asarray(x, dtype=np.float64)
        X = x.reshape(-1, 3)
        c, e = self._pairs(x), self._edge_pairs(x)
        v, dep = self.surface.penetration(X, 10 * self.dhat if depth is None else depth)
        s = c.s if e is None else np.concatenate([c.s, e.s])
        return ContactStats(int(len(s)), float(np.sqrt(s.min())) if len(s) else np.inf,
                            float(dep.max(initial=0.0)), int(len(v)), 0 if e is None else int(len(e.s)))


def barrier_stiffness(force: float, dhat: float) -> float:
    """Barrier stiffness kappa (J/m^4) whose repulsion at d = d_hat / 2 equals ``force`` (N).

    At s = s_hat / 4 the barrier force magnitude is ``|b'(s)| 2 d = (3/4)(3 + 2 ln 4) kappa d_hat^3``.
    """
    return float(force / (0.75 * (3.0 + 2.0 * np.log(4.0)) * dhat ** 3))
