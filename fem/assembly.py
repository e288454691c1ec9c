"""Assembly of element blocks into global vectors and a fixed CSR pattern.

The sparsity of a P1 stiffness matrix depends only on the tets, so the CSR
pattern and the map from every entry of the (m, 12, 12) element blocks to its
slot in ``csr.data`` are computed once per mesh (``Pattern``). Each assembly
then writes straight into the data array: no COO build, no duplicate summing,
no index sort per Newton step. Two paths: on one thread a fused serial kernel
computes each element block and adds it at its slots (``block_slot``); with
more threads the blocks are computed in parallel and summed per slot by a
parallel segmented sum (entries pre-sorted by destination, ``order/starts``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp


def element_dofs(T: np.ndarray) -> np.ndarray:
    """(m, 12) int64 global dofs of each tet, node-major (3 * node + axis)."""
    return (3 * np.asarray(T, dtype=np.int64)[:, :, None] + np.arange(3)).reshape(len(T), 12)


@dataclass(frozen=True, eq=False)
class Pattern:
    """Fixed CSR pattern of a P1 tet mesh.

    Attributes
    ----------
    indptr, indices : CSR structure of the (3n, 3n) matrix, sorted columns.
    order : (m * 144,) int64, element-block entries sorted by destination slot.
    starts : (nnz + 1,) int64, segment bounds of ``order`` for each slot.
    n_dofs : int
    block_slot : (m, 4, 4) int64, data index of entry (3 T[e, a], 3 T[e, b]) (the 3x3 node
        block of rows 3 T[e, a] + r sits at the same offset within each of its three rows).
    """
    indptr: np.ndarray
    indices: np.ndarray
    order: np.ndarray
    starts: np.ndarray
    n_dofs: int
    block_slot: np.ndarray

    @property
    def nnz(self) -> int:
        return len(self.indices)

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """CSR matrix on this pattern with values ``data`` (nnz,) (shares the index arrays)."""
        A = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n_dofs, self.n_dofs))
        A.has_canonical_format = True     # sorted, no duplicates by construction (``pattern``)
        return A


def pattern(T: np.ndarray, n_nodes: int) -> Pattern:
    """The CSR pattern and block scatter map of tets ``T`` (m, 4) over ``n_nodes`` nodes."""
    dofs = element_dofs(T)
    n = 3 * n_nodes
    rows = np.repeat(dofs, 12, axis=1).ravel()
    cols = np.tile(dofs, (1, 12)).ravel()
    key = rows * n + cols
    order = np.argsort(key, kind="stable")
    sk = key[order]
    first = np.empty(len(sk), dtype=bool)
    first[0] = True
    np.not_equal(sk[1:], sk[:-1], out=first[1:])
    slots = np.flatnonzero(first)
    ukey = sk[slots]
    urow, ucol = ukey // n, ukey % n
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(urow, minlength=n), out=indptr[1:])
    starts = np.append(slots, len(sk)).astype(np.int64)
    slot_of = np.empty(len(sk), dtype=np.int64)
    slot_of[order] = np.cumsum(first) - 1
    block_slot = slot_of.reshape(len(T), 12, 12)[:, ::3, ::3].copy()
    idx_dtype = np.int32 if max(n, len(ukey)) < 2**31 else np.int64
    return Pattern(indptr=indptr.astype(idx_dtype), indices=ucol.astype(idx_dtype),
                   order=order.astype(np.int64), starts=starts, n_dofs=n, block_slot=block_slot)


@numba.njit(cache=True, parallel=True)
def _segment_sums(values, order, starts):
    nnz = starts.shape[0] - 1
    out = np.empty(nnz)
    for k in numba.prange(nnz):
        acc = 0.0
        for p in range(starts[k], starts[k + 1]):
            acc += values[order[p]]
        out[k] = acc
    return out


def assemble_matrix(pat: Pattern, blocks: np.ndarray) -> sp.csr_matrix:
    """Global (3n, 3n) CSR matrix from element blocks (m, 12, 12) on the fixed pattern."""
    return pat.matrix(_segment_sums(blocks.reshape(-1), pat.order, pat.starts))


def assemble_vector(T: np.ndarray, blocks: np.ndarray, n_nodes: int) -> np.ndarray:
    """Global (3n,) vector from element blocks (m, 4, 3)."""
    return np.bincount(element_dofs(T).ravel(), weights=blocks.reshape(-1), minlength=3 * n_nodes)
