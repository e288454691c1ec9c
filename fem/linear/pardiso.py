"""MKL PARDISO factors: Cholesky (double or mixed precision) and symmetric-indefinite LDL^T.

A refactorisation of a matrix with the stored pattern of the last one keeps PARDISO's symbolic
analysis (METIS ordering + symbolic factorisation) and redoes only the numeric phase.
"""
from __future__ import annotations

import ctypes

import numpy as np
import scipy.sparse as sp

from .errors import SINGULAR, LinearSolveError, NotPositiveDefiniteError, PrecisionError, canonical_csr
from .mkl import mkl_pardiso


class PardisoFactor:
    """MKL PARDISO factors of the symmetric matrix A (k, k): Cholesky LL^T (mtype 2) when
    ``spd``, else LDL^T with Bunch-Kaufman pivoting (mtype -2, symmetric indefinite).

    ``single``: mixed precision. The Cholesky factors are computed and applied in single
    precision (PARDISO iparm[27] = 1) and every ``solve`` is refined in double precision
    (residual b - A x with the float64 A, a single-precision correction) to a relative residual
    of ``REFINE_RTOL``, so callers get a double-accuracy answer at the cost of a cheaper
    factorisation. A matrix too ill-conditioned for that (refinement slower than halving the
    residual a step, or not there in ``REFINE_MAX`` steps) raises PrecisionError.

    Cholesky is what every PSD-projected Hessian gets; it raises NotPositiveDefiniteError on an
    indefinite matrix (the handle keeps its analysis). Raises LinearSolveError when A is
    singular (LDL^T perturbs zero pivots instead of failing; a perturbed pivot on these matrices
    means a free rigid mode)."""
    name = "pardiso"
    REFINE_RTOL = 1e-10      # single precision: refine to this relative residual ...
    REFINE_MAX = 6           # ... in at most this many steps (PrecisionError past it)
    GROWTH = 1.25            # superset refactors: union patterns up to this x the matrix's entries

    def __init__(self, A: sp.spmatrix, spd: bool = False, single: bool = False):
        self._f = mkl_pardiso()
        if self._f is None:
            raise RuntimeError("MKL is not installed: pip install pypardiso (or mkl)")
        if single and not spd:
            raise ValueError("single-precision PARDISO factors are Cholesky only (spd=True)")
        self.spd = bool(spd)
        self.single = bool(single)
        self._dtype = np.float32 if self.single else np.float64
        self._MTYPE = 2 if self.spd else -2
        self._err = 0            # PARDISO's error code of the last failed call
        self._pt = np.zeros(64, dtype=np.int64)
        self._iparm = np.zeros(64, dtype=np.int32)
        self._pattern = None     # (indptr, indices) of the last A placed in the analysed pattern
        self._keys = np.zeros(0, dtype=np.int64)   # analysed upper-triangle entries, row * k + col
        self._valid = False
        self.analyses = 0        # symbolic analyses (phase 11) done by this handle
        self.refinements = 0     # refinement steps of the last single-precision solve
        self.refactor(A)

    @property
    def valid(self) -> bool:
        """True when the handle holds usable numeric factors (False after a singular refactor)."""
        return self._valid

    def refactor(self, A: sp.spmatrix, superset: bool = False) -> "PardisoFactor":
        """Factor the new matrix A (k, k) in place; returns self.

        When A has the stored sparsity pattern of the matrix analysed last (same indptr and
        indices arrays: every Hessian of one Newton solve), PARDISO's symbolic analysis (the
        METIS ordering and the symbolic factorisation, phase 11: a large share of a
        factorisation) is kept and only the numeric factorisation (phase 22) runs; any other
        pattern gets a fresh analysis. Raises LinearSolveError when A is singular (the
        analysis is kept for the next refactor; ``solve`` raises until then).

        ``superset``: a pattern inside the analysed one also keeps the analysis (A's entries
        are placed in it, the rest stored as zeros), and a pattern outside it is analysed as
        the union of both (while that stays within ``GROWTH`` x A's entries), so Hessians whose
        contact couplings come and go settle on one analysis."""
        A = canonical_csr(A)
        n = A.shape[0]
        self._A = A if self.single else None     # the float64 matrix of the refinement residuals
        phase = 22
        if not self.has_pattern(A):
            rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(A.indptr))
            src = np.flatnonzero(A.indices >= rows)        # upper triangle: PARDISO's symmetric input
            keys = rows[src] * n + A.indices[src]          # row-major entry keys, sorted (canonical A)
            grow = superset and self.analysed_size_is(n)
            slots, missing = self._slots_of(keys, return_missing=True) if grow else (None, keys)
            if slots is None:
                keys_all = _merge_sorted(self._keys, missing) if grow else keys
                if len(keys_all) > self.GROWTH * len(keys):      # too much stale fill: start over
                    keys_all = keys
                self._analyse(n, keys_all)
                slots = np.searchsorted(keys_all, keys)
                phase = 12
            self._src, self._slots = src, slots
            self._pattern = (A.indptr.copy(), A.indices.copy())
        data = np.zeros(len(self._keys), dtype=self._dtype)
        data[self._slots] = A.data[self._src]
        self._data = data
        self._valid = False
        try:
            self._call(phase, np.zeros(n))
        except LinearSolveError as e:
            if self.spd and self._err == -4:
                raise NotPositiveDefiniteError(f"Cholesky factorisation failed: the matrix is not positive "
                                               f"definite (PARDISO error -4, pivot {self._iparm[29]})") from e
            raise
        if self._iparm[13] > 0:   # perturbed pivots: numerically singular
            raise LinearSolveError(f"direct factorisation found {self._iparm[13]} zero pivots: {SINGULAR}")
        self._valid = True
        return self

    def analysed_size_is(self, n: int) -> bool:
        """True while the handle holds an analysis of an (n, n) matrix (a union can grow from it)."""
        return self.holds_analysis and self._n == n

    def _slots_of(self, keys: np.ndarray, return_missing: bool = False):
        """Slots of the entry keys (sorted int64) in the analysed pattern, None if one is outside
        it; with ``return_missing`` also the keys outside it (sorted)."""
        slots = np.searchsorted(self._keys, keys)
        inside = slots < len(self._keys)
        inside[inside] = self._keys[slots[inside]] == keys[inside]
        out = slots if inside.all() else None
        return (out, keys[~inside]) if return_missing else out

    def covers(self, A: sp.csr_matrix) -> bool:
        """True when the analysed pattern holds every entry of A (canonical CSR): a
        ``refactor(A, superset=True)`` keeps the analysis."""
        if self.has_pattern(A):
            return True
        if not self.analysed_size_is(A.shape[0]):
            return False
        n = A.shape[0]
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(A.indptr))
        up = A.indices >= rows
        return self._slots_of(rows[up] * n + A.indices[up]) is not None

    def _analyse(self, n: int, keys: np.ndarray) -> None:
        """Set up the upper-triangle pattern of entry keys (sorted) for a fresh phase 12."""
        self.free()
        self._n = n
        self._keys = keys
        r = keys // n
        self._ia = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=n))]).astype(np.int32)
        self._ja = (keys - r * n).astype(np.int32)
        ip = self._iparm
        ip[:] = 0
        ip[0] = 1        # explicit parameters below, the rest 0
        ip[1] = 2        # METIS nested-dissection ordering
        ip[9] = 8        # pivot perturbation 1e-8 (symmetric default)
        ip[27] = int(self.single)   # single-precision factors and solves
        ip[34] = 1       # zero-based indices (scipy's)
        self.analyses += 1

    @property
    def holds_analysis(self) -> bool:
        """True while the handle holds a symbolic analysis (reusable by a later refactor)."""
        return self._pattern is not None and bool(self._pt.any())

    def has_pattern(self, A: sp.csr_matrix) -> bool:
        """True when the handle holds an analysis of A's sparsity pattern (canonical CSR)."""
        return (self.holds_analysis and A.shape[0] == self._n
                and np.array_equal(A.indptr, self._pattern[0]) and np.array_equal(A.indices, self._pattern[1]))

    def _call(self, phase: int, b: np.ndarray) -> np.ndarray:
        """PARDISO phase on right-hand sides b: (n,) or (nrhs, n), one right-hand side a row (C
        order: PARDISO's column-major n x nrhs)."""
        i32 = ctypes.c_int32
        b = np.ascontiguousarray(b, dtype=self._dtype)
        nrhs = 1 if b.ndim == 1 else b.shape[0]
        x = np.empty_like(b)
        err = i32(0)
        ptr = ctypes.POINTER(i32)
        self._f(self._pt.ctypes.data, ctypes.byref(i32(1)), ctypes.byref(i32(1)),
                ctypes.byref(i32(self._MTYPE)), ctypes.byref(i32(phase)), ctypes.byref(i32(self._n)),
                self._data.ctypes.data, self._ia.ctypes.data_as(ptr), self._ja.ctypes.data_as(ptr),
                None, ctypes.byref(i32(nrhs)), self._iparm.ctypes.data_as(ptr), ctypes.byref(i32(0)),
                b.ctypes.data, x.ctypes.data, ctypes.byref(err))
        if err.value != 0:
            # a numeric factorisation (22) that fails keeps the analysis for the next refactor
            if phase not in (-1, 22):
                self.free()
            self._err = err.value
            raise LinearSolveError(f"PARDISO phase {phase} failed with error {err.value}: "
                                   + (SINGULAR if err.value == -4 else "out of memory or bad input; "
                                      "use linear='amg' or uninstall mkl to use SuperLU"))
        return x

    def solve(self, b: np.ndarray, refine: bool = True) -> np.ndarray:
        """x float64 with A x = b: b (k,), or (k, m) for m right-hand sides in one PARDISO call.
        Single-precision factors: refined in double to ``REFINE_RTOL`` (every column) unless
        ``refine`` is False (a preconditioner application, where the raw single-precision solve
        is enough)."""
        if not self._valid:
            raise LinearSolveError("PARDISO factors were released or the last refactor was singular; "
                                   "refactor a nonsingular matrix first")
        b = np.asarray(b, dtype=np.float64)
        rows = b.T if b.ndim == 2 else b               # (m, k): a right-hand side a row
        x = self._call(33, rows).astype(np.float64)
        if self.single and refine:
            x = self._refine(rows, x)
        return x.T if b.ndim == 2 else x

    def _refine(self, b: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Iterative refinement of single-precision solutions x of A x = b (rows: right-hand sides)."""
        B, X = np.atleast_2d(b), np.atleast_2d(x)
        nb = np.linalg.norm(B, axis=1)
        nb = np.where(nb > 0, nb, 1.0)
        rel_old = np.inf
        self.refinements = 0
        for _ in range(self.REFINE_MAX + 1):
            R = B - (self._A @ X.T).T
            nr = np.linalg.norm(R, axis=1)
            rel = float(np.max(nr / nb))
            if rel <= self.REFINE_RTOL:
                return X.reshape(x.shape)
            if not rel < 0.5 * rel_old:      # not converging (or NaN)
                break
            rel_old = rel
            scale = np.where(nr > 0, nr, 1.0)[:, None]
            X = X + scale * self._call(33, R / scale)  # unit right-hand sides: no float32 underflow
            self.refinements += 1
        raise PrecisionError(f"single-precision PARDISO factors: iterative refinement stalled at "
                             f"relative residual {rel:.2e} (the matrix is too ill-conditioned); "
                             "factor in double precision (precision='double')")

    def free(self) -> None:
        """Release PARDISO's internal memory (also on garbage collection)."""
        self._valid = False
        if self._pt.any():
            self._call(-1, np.zeros(self._n))
            self._pt[:] = 0

    def __getstate__(self):
        # the handle points into this process's PARDISO memory: a copy would free it twice
        raise TypeError("PARDISO factors cannot be pickled or copied; refactor in the other process")

    def __del__(self):
        try:
            self.free()
        except Exception:   # interpreter shutdown: MKL may already be unloaded
            pass


def _merge_sorted(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The sorted union of the sorted int64 keys ``a`` and the sorted keys ``b`` none of which
    is in ``a``: one linear insertion (``np.union1d`` sorts both again)."""
    return np.insert(a, np.searchsorted(a, b), b)
