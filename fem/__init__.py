"""fleshforge: fem -- physics on a tet mesh.

``elements`` (rest shapes, P1 gradients), ``materials`` (plain and invertible
neo-Hookean: energy density / stress / PSD-projected stiffness of F),
``assembly`` (fixed CSR pattern), ``potentials`` (Elastic, PinSprings, Gravity,
Traction, Sum: energy / gradient / hessian of x (3n,)), ``newton`` (one generic
Newton with Armijo line search, stats, explicit failure), ``linear`` (direct or
AMG-CG), ``problem`` (procedural meshes and reference problems),
``convergence`` (``make convergence``); ``contact`` and ``dynamics`` build on them.
"""

# One BLAS thread. Nothing in fem's hot paths needs a threaded BLAS (element kernels are numba,
# factorisations PARDISO), but OpenBLAS's idle threads spin for a while after every call and
# take the second core from numba's threads: on the arm scene the 2-thread Hessian assembly ran
# no faster than the serial one inside Newton (0.234 vs 0.246 s) until BLAS was limited
# (0.123 s; the pose 0.697 -> 0.560 s). scipy.linalg first, so its own OpenBLAS is loaded and
# limited too (numpy and scipy each ship one).
import scipy.linalg  # noqa: E402,F401
from threadpoolctl import threadpool_limits as _threadpool_limits  # noqa: E402

_threadpool_limits(1, user_api="blas")
