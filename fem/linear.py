"""Linear solves for Newton steps: sparse direct (MKL PARDISO, else SuperLU) or pyamg SA-CG.

Elasticity needs the six rigid-body modes as the near-nullspace ``B`` of
smoothed aggregation (NOTES §8). ``auto`` picks the direct solver up to
``direct_max_dofs`` unknowns (fast and exact on small systems) and AMG above.
Within one Newton solve ``StepSolver`` keeps the LU factors (direct) or the
AMG hierarchy of an earlier Hessian as the CG preconditioner for later ones
(their sparsity is identical and the values change slowly) and refactors /
rebuilds only when CG slows down: a factorisation or hierarchy setup costs
far more than a few preconditioned CG iterations.

The direct factorisation is MKL PARDISO (Cholesky for the PSD-projected Hessians, symmetric
indefinite LDL^T with Bunch-Kaufman pivoting where a matrix may be indefinite or Cholesky fails by
round-off; the upper triangle) when the ``mkl`` wheel (PyPI; a pyproject dependency) is
installed: on the arm-scene Newton matrix (9,939 free dofs) it factors ~3-4x faster than
SuperLU. MKL runs its TBB threading layer, the runtime numba's threads use too, so the two share
one pool instead of oversubscribing the cores: in one process on this 2-core box PARDISO's share
of an arm-scene Newton solve is 0.19 s on two threads against 0.33 s on one (measured with BLAS at
one thread, see ``fem/__init__``: OpenBLAS's spinning threads had made two MKL threads slower
than one, 0.080 vs 0.060 s a factorisation). Where MKL_NUM_THREADS=1 (Dask workers: the
parallelism is across poses there) MKL runs its sequential layer instead. Without MKL it falls
back to SuperLU; the solution's ``method`` stays 'direct'; ``direct_backend()`` and
``factorisation(A).name`` say which was used.
A refactorisation (``PardisoFactor.refactor``, used by ``StepSolver``) of a matrix with the stored
pattern of the last one keeps PARDISO's symbolic analysis (METIS ordering + symbolic factorisation)
and redoes only the numeric phase: 0.04-0.06 s instead of ~0.10 s on the arm-scene matrix above.
Between Newton solves the handles wait in ``PARDISO_POOL``, so the next solve on the same mesh
(the next pose) skips the analysis too. Cholesky + pool against LDL^T without, the same arm pose
solved 20 times each, interleaved, one process: median 0.572 s vs 0.619 s.

Mixed precision (``StepSolver(precision='mixed')``, the default; ``NewtonSettings.precision``):
the Cholesky factors are single precision and each solve is refined in double to a relative
residual of 1e-10 (``PardisoFactor(single=True)``): a third of the factorisation time on the
arm-scene matrix (0.0125 vs 0.036 s) for the same Newton iterates (to ~1e-16 on the bench pose).
A matrix too ill-conditioned for single precision (Cholesky rejects it, or the refinement
stalls: PrecisionError) is factored in double, and the rest of that Newton solve stays double.
"""
from __future__ import annotations

import ctypes
import functools
import glob
import os
import site
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import pyamg
import scipy.sparse as sp
import scipy.sparse.linalg as spla


class LinearSolveError(RuntimeError):
    """A linear solve that failed (singular matrix, non-finite result)."""


class NotPositiveDefiniteError(LinearSolveError):
    """A Cholesky factorisation of a matrix that is not positive definite (an exact Hessian
    away from a stable equilibrium)."""


class PrecisionError(LinearSolveError):
    """Single-precision factors too inaccurate for the matrix: iterative refinement in double
    precision did not reach its tolerance (an ill-conditioned matrix); factor in double."""


@dataclass(frozen=True)
class LinearSolution:
    """dx : (k,) solution; iterations : CG iterations (0 for direct); method : 'direct' | 'amg';
    relative_residual : |A dx - b| / |b|."""
    dx: np.ndarray
    iterations: int
    method: str
    relative_residual: float


def rigid_modes(x: np.ndarray) -> np.ndarray:
    """(3n, 6) translations and infinitesimal rotations about the centroid of positions x (3n,) or (n, 3)."""
    p = np.asarray(x, dtype=np.float64).reshape(-1, 3)
    p = p - p.mean(axis=0)
    n = len(p)
    B = np.zeros((n, 3, 6))
    B[:, [0, 1, 2], [0, 1, 2]] = 1.0
    # columns 3..5: e_k x p
    B[:, 1, 3], B[:, 2, 3] = -p[:, 2], p[:, 1]
    B[:, 0, 4], B[:, 2, 4] = p[:, 2], -p[:, 0]
    B[:, 0, 5], B[:, 1, 5] = -p[:, 1], p[:, 0]
    return B.reshape(3 * n, 6)


def method_for(n_dofs: int, requested: str, direct_max_dofs: int) -> str:
    """'direct' or 'amg' for a system of ``n_dofs`` unknowns."""
    if requested not in ("auto", "direct", "amg"):
        raise ValueError(f"linear solver must be 'auto', 'direct' or 'amg', got {requested!r}")
    if requested == "auto":
        return "direct" if n_dofs <= direct_max_dofs else "amg"
    return requested


_SINGULAR = ("the stiffness matrix is singular; a rigid mode is probably free — fix more nodes "
             "(Dirichlet) or add pin springs")


class SuperLUFactor:
    """SuperLU factors of the SPD matrix A (symmetric ordering, no pivoting needed)."""
    name = "superlu"

    def __init__(self, A: sp.spmatrix):
        try:
            self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options=dict(SymmetricMode=True))
        except RuntimeError as e:
            raise LinearSolveError(f"direct factorisation failed ({e}): {_SINGULAR}") from None

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x (k,) with A x = b (k,)."""
        return self._lu.solve(b)


def _one_thread() -> bool:
    """True when the process asked for one MKL thread (MKL_NUM_THREADS=1) or has one core."""
    return os.environ.get("MKL_NUM_THREADS", "").strip() == "1" or (os.cpu_count() or 1) == 1


@functools.cache
def _load_tbb() -> bool:
    """Load oneTBB's runtime (the ``tbb`` wheel, a dependency of ``mkl``) into the process
    namespace; False when it is not installed."""
    names = ["libtbb.so.12"]
    for root in (sys.prefix, site.getuserbase()):
        names += sorted(glob.glob(os.path.join(root, "lib", "libtbb.so.12*")), key=len)
    for name in names:
        try:
            ctypes.CDLL(name, mode=ctypes.RTLD_GLOBAL)
            return True
        except OSError:
            continue
    return False


@functools.cache
def _mkl_pardiso():
    """MKL's ``pardiso`` C entry point, TBB threading layer, or None when MKL is not installed."""
    names = ["libmkl_rt.so.3", "libmkl_rt.so.2", "libmkl_rt.so"]
    for root in (sys.prefix, site.getuserbase()):
        names += sorted(glob.glob(os.path.join(root, "lib", "libmkl_rt.so*")), key=len)
    for name in names:
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        # before any other MKL call: the TBB layer (see the module docstring), or the sequential
        # one where MKL_NUM_THREADS=1 (Dask workers): MKL's TBB layer ignores MKL_NUM_THREADS, and
        # two workers each factoring on two TBB threads made the blob's dynamics 0.61 s a frame
        # instead of 0.36-0.42. The TBB layer needs libtbb loaded: numba loads it only once a
        # parallel kernel has run, and MKL aborts the process (not an exception) when it cannot
        # find it, so it is loaded here, and without it MKL runs sequentially
        tbb = not _one_thread() and _load_tbb()
        lib.MKL_Set_Threading_Layer(ctypes.c_int(4 if tbb else 1))   # TBB / SEQUENTIAL
        f = lib.pardiso
        i32 = ctypes.POINTER(ctypes.c_int32)
        f.argtypes = [ctypes.c_void_p, i32, i32, i32, i32, i32, ctypes.c_void_p, i32, i32, i32, i32,
                      i32, i32, ctypes.c_void_p, ctypes.c_void_p, i32]
        f.restype = None
        return f
    return None


class PardisoFactor:
    """MKL PARDISO factors of the symmetric matrix A (k, k): Cholesky LL^T (mtype 2) when
    ``spd``, else LDL^T with Bunch-Kaufman pivoting (mtype -2, symmetric indefinite).

    ``single``: mixed precision. The Cholesky factors are computed and applied in single
    precision (PARDISO iparm[27] = 1) and every ``solve`` is refined in double precision
    (residual b - A x with the float64 A, a single-precision correction) to a relative residual
    of ``REFINE_RTOL``, so callers get a double-accuracy answer. On the arm-scene Newton matrix
    (10,056 dofs, 395k stored entries) a numeric factorisation takes 0.0125 s in single against
    0.036 s in double; a single solve leaves a relative residual of 2e-6 and one refinement step
    5.6e-12. A matrix too ill-conditioned for that (refinement slower than halving the residual
    a step, or not there in ``REFINE_MAX`` steps) raises PrecisionError.

    Cholesky is what every PSD-projected Hessian gets (0.036 vs 0.054 s a numeric factorisation
    of the arm-scene Newton matrix timed alone; inside Newton the two came out close); it raises
    NotPositiveDefiniteError on an indefinite matrix (the handle keeps its analysis). Raises
    LinearSolveError when A is singular (LDL^T perturbs zero pivots instead of failing; a
    perturbed pivot on these matrices means a free rigid mode)."""
    name = "pardiso"
    REFINE_RTOL = 1e-10      # single precision: refine to this relative residual ...
    REFINE_MAX = 6           # ... in at most this many steps (PrecisionError past it)

    def __init__(self, A: sp.spmatrix, spd: bool = False, single: bool = False):
        self._f = _mkl_pardiso()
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
        self._pattern = None     # (indptr, indices) of the A whose pattern PARDISO analysed
        self._valid = False
        self.analyses = 0        # symbolic analyses (phase 11) done by this handle
        self.refinements = 0     # refinement steps of the last single-precision solve
        self.refactor(A)

    @property
    def valid(self) -> bool:
        """True when the handle holds usable numeric factors (False after a singular refactor)."""
        return self._valid

    def refactor(self, A: sp.spmatrix) -> "PardisoFactor":
        """Factor the new matrix A (k, k) in place; returns self.

        When A has the stored sparsity pattern of the matrix analysed last (same indptr and
        indices arrays: every Hessian of one Newton solve), PARDISO's symbolic analysis (the
        METIS ordering and the symbolic factorisation, phase 11: about half the cost of a
        factorisation) is kept and only the numeric factorisation (phase 22) runs; any other
        pattern gets a fresh analysis. Raises LinearSolveError when A is singular (the
        analysis is kept for the next refactor; ``solve`` raises until then)."""
        A = _canonical(A)
        n = A.shape[0]
        self._A = A if self.single else None     # the float64 matrix of the refinement residuals
        if self.has_pattern(A):
            self._data = np.ascontiguousarray(A.data[self._upper], dtype=self._dtype)
            phase = 22
        else:
            self.free()
            self._n = n
            rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(A.indptr))
            # upper triangle (PARDISO's symmetric input) in A's canonical (row, column) order
            self._upper = np.flatnonzero(A.indices >= rows)
            self._data = np.ascontiguousarray(A.data[self._upper], dtype=self._dtype)
            self._ia = np.concatenate([[0], np.cumsum(np.bincount(rows[self._upper], minlength=n))]).astype(np.int32)
            self._ja = A.indices[self._upper].astype(np.int32)
            self._pattern = (A.indptr.copy(), A.indices.copy())
            ip = self._iparm
            ip[:] = 0
            ip[0] = 1        # explicit parameters below, the rest 0
            ip[1] = 2        # METIS nested-dissection ordering
            ip[9] = 8        # pivot perturbation 1e-8 (symmetric default)
            ip[27] = int(self.single)   # single-precision factors and solves
            ip[34] = 1       # zero-based indices (scipy's)
            phase = 12
            self.analyses += 1
        self._valid = False
        try:
            self._call(phase, np.zeros(n))
        except LinearSolveError as e:
            if self.spd and self._err == -4:
                raise NotPositiveDefiniteError(f"Cholesky factorisation failed: the matrix is not positive "
                                               f"definite (PARDISO error -4, pivot {self._iparm[29]})") from e
            raise
        if self._iparm[13] > 0:   # perturbed pivots: numerically singular
            raise LinearSolveError(f"direct factorisation found {self._iparm[13]} zero pivots: {_SINGULAR}")
        self._valid = True
        return self

    def has_pattern(self, A: sp.csr_matrix) -> bool:
        """True when the handle holds an analysis of A's sparsity pattern (canonical CSR)."""
        return (self._pattern is not None and bool(self._pt.any()) and A.shape[0] == self._n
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
                                   + (_SINGULAR if err.value == -4 else "out of memory or bad input; "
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


def direct_backend() -> str:
    """'pardiso' when MKL is installed, else 'superlu': the library behind ``factorisation``."""
    return "pardiso" if _mkl_pardiso() is not None else "superlu"


class _PardisoPool:
    """Idle PARDISO handles kept between Newton solves, so that a solve whose Hessians have the
    sparsity pattern of an earlier solve's (every pose of one mesh) skips the symbolic analysis
    (~0.045 s of METIS + symbolic factorisation on the arm-scene matrix). A handle is owned by
    one ``StepSolver`` at a time (taken here, given back by ``StepSolver.close``); at most
    ``size`` idle handles are kept, the oldest freed first."""

    def __init__(self, size: int = 6):
        self.size = size
        self._idle: list[PardisoFactor] = []
        self._lock = threading.Lock()

    def take(self, A: sp.csr_matrix, spd: bool, single: bool = False):
        """An idle handle of kind (``spd``, ``single``) whose analysed pattern is A's, removed from
        the pool, or None."""
        with self._lock:
            for k in range(len(self._idle) - 1, -1, -1):
                f = self._idle[k]
                if f.spd == spd and f.single == single and f.has_pattern(A):
                    return self._idle.pop(k)
        return None

    def give(self, f) -> None:
        if not isinstance(f, PardisoFactor) or f._pattern is None or not f._pt.any():
            return
        with self._lock:
            self._idle.append(f)
            while len(self._idle) > self.size:
                self._idle.pop(0).free()

    def clear(self) -> None:
        with self._lock:
            for f in self._idle:
                f.free()
            self._idle.clear()


PARDISO_POOL = _PardisoPool()


def factorisation(A: sp.csr_matrix, reuse=None, spd: bool = False, single: bool = False):
    """Factors of the symmetric (k, k) matrix A with ``.solve(b)`` and ``.name``: PARDISO when MKL
    is installed and every diagonal entry is nonzero (PARDISO needs stored diagonals; a zero one
    means a dof with no stiffness, which SuperLU reports as singular), else SuperLU.

    ``spd``: A is expected positive definite: PARDISO's Cholesky (NotPositiveDefiniteError if it
    is not); else LDL^T. ``single`` (with ``spd``): mixed-precision Cholesky (``PardisoFactor``;
    ignored by SuperLU). ``reuse``: earlier factors (of any matrix) to overwrite; a
    ``PardisoFactor`` of the same kind is refactored in place, keeping its symbolic analysis when
    A has the same sparsity pattern (else an idle pooled handle with A's pattern is used)."""
    if _mkl_pardiso() is not None and A.shape[0] > 0 and np.all(A.diagonal() != 0):
        A = _canonical(A)
        single = bool(single and spd)
        if isinstance(reuse, PardisoFactor) and reuse.spd == spd and reuse.single == single:
            return reuse.refactor(A)
        pooled = PARDISO_POOL.take(A, spd, single)
        PARDISO_POOL.give(reuse)              # the other kind's handle waits for its next use
        return pooled.refactor(A) if pooled is not None else PardisoFactor(A, spd=spd, single=single)
    return SuperLUFactor(A)


def _canonical(A) -> sp.csr_matrix:
    A = sp.csr_matrix(A)
    if not A.has_canonical_format:    # sorted, no duplicates: comparable patterns
        A = A.copy()
        A.sum_duplicates()
    return A


def direct_solve(A: sp.csr_matrix, b: np.ndarray, lu=None) -> LinearSolution:
    """Solve the SPD system A dx = b by ``factorisation`` (``lu``: factors of A, computed when None)."""
    lu = factorisation(A) if lu is None else lu
    dx = lu.solve(b)
    if not np.isfinite(dx).all():
        raise LinearSolveError("direct solve returned NaN/inf: the stiffness matrix is singular or "
                               "ill-conditioned; check the Dirichlet set and the material")
    return LinearSolution(dx, 0, "direct", _relres(A, dx, b))


def amg_solve(A: sp.csr_matrix, b: np.ndarray, B: np.ndarray, rtol: float, maxiter: int = 500) -> LinearSolution:
    """Solve A dx = b by smoothed-aggregation AMG-preconditioned CG with near-nullspace B (k, 6)."""
    ml = pyamg.smoothed_aggregation_solver(A, B=B, symmetry="hermitian", max_coarse=300, coarse_solver="splu")
    res: list[float] = []
    dx = ml.solve(b, tol=rtol, accel="cg", maxiter=maxiter, residuals=res)
    if not np.isfinite(dx).all():
        raise LinearSolveError("AMG-CG returned NaN/inf: the stiffness matrix is singular or indefinite")
    return LinearSolution(dx, max(len(res) - 1, 0), "amg", _relres(A, dx, b))


def _relres(A, dx, b) -> float:
    nb = np.linalg.norm(b)
    return float(np.linalg.norm(A @ dx - b) / nb) if nb > 0 else 0.0


class StepSolver:
    """Linear solves of one Newton solve.

    'direct': factors (``factorisation``) of the first Hessian, then CG on later Hessians preconditioned
    by those factors, but only while that is cheaper than refactoring: CG gets at most as many
    iterations as a refactorisation costs in preconditioned iterations (both timed in this
    solve), capped by ``lagged_max_iterations``; past that it refactors, and every later step of
    the solve refactors directly. PARDISO's numeric
    refactorisation costs ~5 of its solves on the arm-scene Newton matrix, SuperLU's ~20, so
    PARDISO refactors almost every step and SuperLU mostly iterates.
    'amg': AMG-preconditioned CG with a reused hierarchy (rebuilt when CG needs more than
    ``rebuild_factor`` x the iterations it took right after the last build).

    Parameters
    ----------
    method : 'direct' | 'amg'.
    rebuild_factor : float; lagged_max_iterations : int; maxiter : CG cap.
    precision : 'mixed' (Cholesky factors in single precision, refined in double: see
        ``PardisoFactor``; the solve falls back to double-precision factors for good once a
        single-precision factorisation or refinement fails) | 'double'.
    """

    def __init__(self, method: str, rebuild_factor: float = 2.0, lagged_max_iterations: int = 12,
                 maxiter: int = 500, precision: str = "mixed"):
        if method not in ("direct", "amg"):
            raise ValueError(f"method must be 'direct' or 'amg', got {method!r}")
        if precision not in ("mixed", "double"):
            raise ValueError(f"precision must be 'mixed' or 'double', got {precision!r}")
        self.precision = precision
        self._single_failed = False
        self.method, self.rebuild_factor, self.maxiter = method, rebuild_factor, maxiter
        self.lagged_max_iterations = lagged_max_iterations
        self._ml = None
        self._lu = None
        self._base_iterations = 0
        self.builds = 0
        self._factor_s = None     # seconds of the last (re)factorisation
        self._apply_s = None      # seconds of one preconditioned CG iteration (solve + matvec)
        self._lagged_failed = False
        self._exact_indefinite = False

    def solve(self, A: sp.csr_matrix, b: np.ndarray, B: np.ndarray | None, rtol: float,
              definite: bool = True, lagged: bool = False) -> LinearSolution:
        """Solve A dx = b (A symmetric (k, k), b (k,)) to relative residual ``rtol`` (exactly for a
        fresh factorisation); B (k, 6) near-nullspace for AMG.

        ``definite``: A is positive definite by construction (a PSD-projected Hessian with the
        rigid modes held). Every matrix is factored by Cholesky first, by LDL^T where that
        fails; an exact Hessian (``definite`` False) that Cholesky rejected once goes straight
        to LDL^T for the rest of the solve. An indefinite exact Hessian still gives a usable
        Newton direction often enough (Newton checks descent): with the penalty of an
        interpenetrating arm pose, refusing it turned a 6-step quadratic tail into 11 linear steps.

        ``lagged``: try CG preconditioned by the current factors even after lagged CG has run
        over budget in this solve (the caller knows A is close to the factored matrix: the
        second of two consecutive exact-Hessian steps)."""
        if self.method == "direct":
            return self._direct(A, b, rtol, definite, lagged)
        if self._ml is not None:
            sol = self._pcg(A, b, rtol)
            if sol is not None and sol.iterations <= self.rebuild_factor * max(self._base_iterations, 5):
                return sol
        self._ml = pyamg.smoothed_aggregation_solver(A, B=B, symmetry="hermitian", max_coarse=300,
                                                     coarse_solver="splu")
        self.builds += 1
        sol = self._pcg(A, b, rtol)
        if sol is None:
            raise LinearSolveError("AMG-preconditioned CG did not converge: the stiffness matrix is "
                                   "singular or indefinite (a free rigid mode?); use linear='direct' to check")
        self._base_iterations = sol.iterations
        return sol

    def lagged_budget(self) -> int:
        """CG iterations with lagged factors that cost no more than a refactorisation + solve."""
        if self._factor_s is None or not self._apply_s:
            return self.lagged_max_iterations
        return int(min(self.lagged_max_iterations, self._factor_s / self._apply_s))

    def close(self) -> None:
        """Give the factors back to the pool for the next solve with this pattern (``PARDISO_POOL``)."""
        PARDISO_POOL.give(self._lu)
        self._lu = None

    def _direct(self, A, b, rtol, definite=True, lagged=False):
        lu = self._lu
        # a caller-requested retry gets a fixed budget: its outcome must not depend on timings
        budget = min(3, self.lagged_max_iterations) if lagged and self._lagged_failed else self.lagged_budget()
        if lu is not None and getattr(lu, "valid", True) and budget >= 1 and (lagged or not self._lagged_failed):
            # single-precision factors precondition unrefined: CG does the refining
            apply = ((lambda v: lu.solve(np.ascontiguousarray(v), refine=False))
                     if getattr(lu, "single", False) else (lambda v: lu.solve(np.ascontiguousarray(v))))
            M = spla.LinearOperator(A.shape, matvec=apply, dtype=float)
            sol = self._pcg(A, b, rtol, M, "direct", budget)
            if sol is not None:
                return sol
            # the Hessians drift further from the factors as Newton proceeds: once lagged CG
            # runs over budget, refactor every later step of this solve instead of trying again
            self._lagged_failed = True
        # PARDISO factors are refactored in place: the Hessians of one Newton solve share their
        # sparsity pattern, so the symbolic analysis of the first one is reused
        t0 = time.perf_counter()
        self._factor(A, definite)
        t1 = time.perf_counter()
        self.builds += 1
        try:
            sol = direct_solve(A, b, self._lu)
        except PrecisionError:           # too ill-conditioned for single precision: double from now on
            self._single_failed = True
            self._factor(A, definite)
            t1 = time.perf_counter()
            sol = direct_solve(A, b, self._lu)
        t2 = time.perf_counter()
        # a first factorisation includes the symbolic analysis (about half of it): count half
        self._factor_s = (t1 - t0) * (0.5 if self.builds == 1 else 1.0)
        # one solve + one residual matvec ~ one PCG iteration; a refined single-precision solve
        # did that 1 + refinements times (lagged CG applies the unrefined solve)
        self._apply_s = (t2 - t1) / (1 + getattr(self._lu, "refinements", 0))
        return sol

    def _factor(self, A, definite):
        """Factor A into self._lu: Cholesky (single precision first under 'mixed'), then LDL^T.

        A projected Hessian (``definite``) that single-precision Cholesky rejects is positive
        definite all the same (round-off of an ill-conditioned matrix): double Cholesky next, and
        single precision is not tried again in this solve. An exact Hessian that Cholesky rejects
        is taken as indefinite: LDL^T, for the rest of the solve too."""
        spd = definite or not self._exact_indefinite
        single = spd and self.precision == "mixed" and not self._single_failed
        kinds = ([(True, True)] if single else []) + ([(True, False)] if spd and (definite or not single) else [])
        for chol, one in kinds:
            try:
                self._lu = factorisation(A, reuse=self._lu, spd=chol, single=one)
                return
            except NotPositiveDefiniteError:
                if one and definite:
                    self._single_failed = True
        self._exact_indefinite = self._exact_indefinite or not definite
        self._lu = factorisation(A, reuse=self._lu, spd=False)

    def _pcg(self, A, b, rtol, M=None, method="amg", maxiter=None):
        count = [0]

        def step(_):
            count[0] += 1

        if M is None:
            M = self._ml.aspreconditioner(cycle="V")
        dx, info = spla.cg(A, b, rtol=rtol, maxiter=maxiter or self.maxiter, M=M, callback=step)
        if info != 0 or not np.isfinite(dx).all():
            return None
        return LinearSolution(dx, count[0], method, _relres(A, dx, b))
