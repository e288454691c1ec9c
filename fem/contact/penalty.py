"""Signed-distance penalty that separates an interpenetrating start."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from fem.distance import face_params

from .scatter import XCache, scatter_gradient, scatter_hessian
from .surface import ContactSurface


class PenetrationPenalty:
    """Signed-distance penalty that pushes interpenetrating vertices out.

    The pairing is frozen at ``x_ref`` (the start of a solve): each vertex that
    is inside there keeps its closest triangle of the other group, and its
    energy is ``k/2 (offset - phi)^2`` while ``phi < offset``, ``phi`` the
    signed distance to that triangle's plane (outward positive). Frozen pairs
    and the plane distance make the energy C1 and free of kinks for the whole
    solve (a closest-triangle switch is a convex kink that stalls a line search).
    ``grad phi = [n, -w0 n, -w1 n, -w2 n]`` exactly (w: barycentrics of the
    projection, n: unit normal); the Hessian is Gauss-Newton ``k grad phi grad phi^T``.

    Parameters
    ----------
    surface : ContactSurface
    stiffness : float
        k, N/m per vertex.
    depth : float
        How deep below the other group a vertex still counts as inside, metres.
    offset : float
        Target separation (use the barrier's d_hat so the barrier takes over smoothly).
    x_ref : (3n,) or (n, 3) float64
        Configuration that fixes the pairs.
    ccd : cap steps by CCD for the vertices not inside at ``x_ref`` (``max_step``).
    """

    def __init__(self, surface: ContactSurface, stiffness: float, depth: float, offset: float, x_ref,
                 ccd: bool = True):
        for name, val in (("stiffness", stiffness), ("depth", depth)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"penalty {name} must be finite and > 0, got {val}")
        if not (np.isfinite(offset) and 0 <= offset < depth):
            raise ValueError(f"penalty offset must be in [0, depth), got {offset} (depth {depth})")
        self.surface, self.k, self.depth, self.offset = surface, float(stiffness), float(depth), float(offset)
        self.ccd = bool(ccd)
        c, phi, _ = surface.signed_distances(np.asarray(x_ref, dtype=np.float64).reshape(-1, 3), depth)
        self.nodes = c.nodes[phi < 0]                  # (q, 4) vertex, t0, t1, t2
        self._cache = XCache()

    def _state(self, x):
        def make(x):
            X = x.reshape(-1, 3)
            p, t = X[self.nodes[:, 0]], X[self.nodes[:, 1:]]
            n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            phi = ((p - t[:, 0]) * n).sum(1)
            act = phi < self.offset
            uv = face_params(p[act], t[act])
            w = np.column_stack([1.0 - uv.sum(1), uv])
            a = np.concatenate([np.ones((len(w), 1)), -w], axis=1)
            grad = (a[:, :, None] * n[act, None, :]).reshape(len(w), 12)
            return self.nodes[act], phi[act], grad
        return self._cache.get(x, make)

    def max_step(self, x, dx) -> float:
        """Point-triangle CCD for every vertex not already inside: the penalty phase makes no new
        vertex-face intersection (1.0 when built with ``ccd=False``). Edge-edge pairs are left
        out: separating a crossing moves its edges back through each other."""
        if not self.ccd:
            return 1.0
        return self.surface.max_step(np.asarray(x, float).reshape(-1, 3), np.asarray(dx, float).reshape(-1, 3),
                                     exclude=self.nodes[:, 0], edge_edge=False)

    def energy(self, x) -> float:
        _, phi, _ = self._state(np.asarray(x, dtype=np.float64))
        return float(0.5 * self.k * ((self.offset - phi) ** 2).sum())

    def gradient(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        nodes, phi, g = self._state(x)
        return scatter_gradient(nodes, -self.k * (self.offset - phi)[:, None] * g, len(x) // 3)

    def hessian(self, x) -> sp.csr_matrix:
        x = np.asarray(x, dtype=np.float64)
        nodes, _, g = self._state(x)
        return scatter_hessian(nodes, self.k * g[:, :, None] * g[:, None, :], len(x) // 3)
