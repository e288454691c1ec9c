"""Idle PARDISO handles kept between Newton solves on one mesh."""
from __future__ import annotations

import threading

import scipy.sparse as sp

from .pardiso import PardisoFactor


class PardisoPool:
    """Idle PARDISO handles kept between Newton solves, so that a solve whose Hessians have the
    sparsity pattern of an earlier solve's (every pose of one mesh) skips the symbolic analysis
    (METIS + symbolic factorisation). A handle is owned by
    one ``StepSolver`` at a time (taken here, given back by ``StepSolver.close``); at most
    ``size`` idle handles are kept, the oldest freed first."""

    def __init__(self, size: int = 6):
        self.size = size
        self._idle: list[PardisoFactor] = []
        self._lock = threading.Lock()

    def take(self, A: sp.csr_matrix, spd: bool, single: bool = False, superset: bool = False):
        """An idle handle of kind (``spd``, ``single``) whose analysed pattern is A's (``superset``:
        or contains it, else any of that kind and size, to grow), removed from the pool, or None."""
        with self._lock:
            for k in range(len(self._idle) - 1, -1, -1):
                f = self._idle[k]
                if f.spd == spd and f.single == single and (f.covers(A) if superset else f.has_pattern(A)):
                    return self._idle.pop(k)
            for k in range(len(self._idle) - 1, -1, -1) if superset else ():
                f = self._idle[k]
                if f.spd == spd and f.single == single and f.analysed_size_is(A.shape[0]):
                    return self._idle.pop(k)
        return None

    def give(self, f) -> None:
        if not isinstance(f, PardisoFactor) or not f.holds_analysis:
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


PARDISO_POOL = PardisoPool()
