"""Loading MKL's PARDISO entry point and choosing its threading layer.

MKL runs its TBB threading layer, the runtime numba's threads use too, so the two share one
pool instead of oversubscribing the cores. Where MKL_NUM_THREADS=1 (Dask workers: the
parallelism is across poses there) MKL runs its sequential layer instead.
"""
from __future__ import annotations

import ctypes
import functools
import glob
import os
import site
import sys


def one_thread() -> bool:
    """True when the process asked for one MKL thread (MKL_NUM_THREADS=1) or has one core."""
    return os.environ.get("MKL_NUM_THREADS", "").strip() == "1" or (os.cpu_count() or 1) == 1


@functools.cache
def load_tbb() -> bool:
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
def mkl_pardiso():
    """MKL's ``pardiso`` C entry point, TBB threading layer, or None when MKL is not installed."""
    names = ["libmkl_rt.so.3", "libmkl_rt.so.2", "libmkl_rt.so"]
    for root in (sys.prefix, site.getuserbase()):
        names += sorted(glob.glob(os.path.join(root, "lib", "libmkl_rt.so*")), key=len)
    for name in names:
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        # before any other MKL call: the TBB layer, or the sequential one where one thread was
        # asked for (MKL's TBB layer ignores MKL_NUM_THREADS, so workers would oversubscribe);
        # MKL aborts the process when the TBB layer cannot find libtbb, so it is loaded first
        tbb = not one_thread() and load_tbb()
        lib.MKL_Set_Threading_Layer(ctypes.c_int(4 if tbb else 1))   # TBB / SEQUENTIAL
        f = lib.pardiso
        i32 = ctypes.POINTER(ctypes.c_int32)
        f.argtypes = [ctypes.c_void_p, i32, i32, i32, i32, i32, ctypes.c_void_p, i32, i32, i32, i32,
                      i32, i32, ctypes.c_void_p, ctypes.c_void_p, i32]
        f.restype = None
        return f
    return None


def direct_backend() -> str:
    """'pardiso' when MKL is installed, else 'superlu': the library behind ``factorisation``."""
    return "pardiso" if mkl_pardiso() is not None else "superlu"
