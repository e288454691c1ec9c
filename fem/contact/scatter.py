"""Scattering per-pair contact gradients and Hessians into global arrays; a per-x cache."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def scatter_gradient(nodes, g, n):
    """(3n,) sum of per-pair gradients g (P, 3c) over the nodes (P, c) they act on."""
    dof = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), 3 * nodes.shape[1])
    out = np.zeros(3 * n)
    np.add.at(out, dof.ravel(), g.ravel())
    return out


def scatter_hessian(nodes, H, n):
    """(3n, 3n) CSR sum of per-pair Hessians H (P, 3c, 3c) over the nodes (P, c)."""
    dof = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(nodes), 3 * nodes.shape[1])
    k = dof.shape[1]
    rows = np.repeat(dof, k, axis=1).ravel()
    cols = np.tile(dof, (1, k)).ravel()
    return sp.csr_matrix((H.ravel(), (rows, cols)), shape=(3 * n, 3 * n))


class XCache:
    """Recompute pair data only when x changes (energy, gradient, hessian share it)."""

    def __init__(self):
        self._key = None
        self._val = None

    def get(self, x, make):
        if self._key is None or self._key.shape != x.shape or not np.array_equal(self._key, x):
            self._key, self._val = x.copy(), make(x)
        return self._val
