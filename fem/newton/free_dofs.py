"""The free dofs of a solve: the mask, the rigid-mode check, and the Hessian restricted to them."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..linear import rigid_modes
from .settings import RigidModeError


def free_mask(fixed, n_dofs):
    if fixed is None:
        return np.ones(n_dofs, dtype=bool)
    fixed = np.asarray(fixed)
    if fixed.dtype != bool or fixed.shape != (n_dofs,):
        raise ValueError(f"fixed must be a (3n,) = ({n_dofs},) bool mask, got {fixed.dtype} {fixed.shape}")
    return ~fixed


def check_rigid_modes(potential, x, free):
    """Raise RigidModeError when the fixed dofs and pinned nodes leave a rigid motion free.

    Kinematic test, independent of the stress state: some rigid velocity field must be
    nonzero on the held dofs for each of the six rigid modes (rank of their rows = 6)."""
    if getattr(potential, "anchors", False):
        return
    n = len(x)
    held = ~free.copy()
    pins = np.asarray(getattr(potential, "anchor_nodes", np.zeros(0, dtype=np.int64)), dtype=np.int64)
    if pins.size:
        held.reshape(n, 3)[pins] = True
    if not held.any():
        raise RigidModeError(
            "no fixed dofs and no pin springs: the body can translate and rotate freely and the "
            "equilibrium is not unique; fix some nodes (fixed mask) or add PinSprings")
    R = rigid_modes(x)
    R[:, 3:] /= max(np.abs(R[:, 3:]).max(), 1e-300)     # rotations to unit scale
    s = np.linalg.svd(R[held], compute_uv=False)
    if s.size < 6 or s[-1] <= 1e-8 * s[0]:
        free_modes = 6 - int((s > 1e-8 * s[0]).sum())
        raise RigidModeError(
            f"the fixed dofs and pinned nodes leave {free_modes} rigid motion(s) free (e.g. a rotation "
            f"about fixed nodes that are collinear or a single point, or a translation along an "
            f"unfixed axis); fix or pin at least three non-collinear nodes in all axes")


class Restriction:
    """H[free][:, free] (the Hessian on the free dofs) for a sequence of Hessians.

    The Hessians of one solve share their sparsity pattern: the positions of the free-free
    entries in H.data are found once (fancy indexing of the entry numbers) and later
    restrictions gather the values only, reusing the same index arrays (so the factorisation
    sees an identical pattern). A Hessian with another pattern is restricted afresh."""

    def __init__(self, free):
        self.free = free
        self._key = None

    def __call__(self, H):
        H = H.tocsr()
        if self.free.all():
            return H
        if not H.has_canonical_format:   # duplicates would break the entry numbering
            H = H.copy()
            H.sum_duplicates()
        if not (self._key is not None and np.array_equal(H.indptr, self._key[0])
                and np.array_equal(H.indices, self._key[1])):
            entry = sp.csr_matrix((np.arange(1, H.nnz + 1, dtype=np.float64), H.indices, H.indptr),
                                  shape=H.shape)[self.free][:, self.free]
            entry.sort_indices()    # canonical once, so nothing sorts the shared index arrays later
            self._pos = entry.data.astype(np.int64) - 1
            self._pattern = (entry.indices, entry.indptr, entry.shape)
            self._key = (H.indptr.copy(), H.indices.copy())
        indices, indptr, shape = self._pattern
        Hf = sp.csr_matrix((H.data[self._pos], indices, indptr), shape=shape)
        Hf.has_canonical_format = True     # sorted once above: spare every later O(nnz) check
        return Hf
