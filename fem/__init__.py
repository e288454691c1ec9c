"""fleshforge: fem -- physics on a tet mesh.

``elements`` (rest shapes, P1 gradients), ``materials`` (plain and invertible
neo-Hookean: energy density / stress / PSD-projected stiffness of F; ``svd``, ``modes``,
``stiffness`` the numba kernels), ``assembly`` (fixed CSR pattern), ``potentials`` (Elastic,
PinSprings, Gravity, Traction, Sum: energy / gradient / hessian of x (3n,)), ``newton`` (one
generic Newton: settings, free dofs, Armijo line search, the loop; stats, explicit failure),
``linear`` (direct or AMG-CG), ``problem`` (the box mesher and reference problems),
``convergence`` (``make convergence``), ``sensitivity`` (equilibrium derivatives by the
implicit-function theorem); ``contact`` and ``dynamics`` build on them.
"""

# One BLAS thread. Nothing in fem's hot paths needs a threaded BLAS (element kernels are numba,
# factorisations PARDISO), but OpenBLAS's idle threads spin for a while after every call and
# take cores from numba's threads (threaded assembly then gains nothing). scipy.linalg first,
# so its own OpenBLAS is loaded and limited too (numpy and scipy each ship one).
import scipy.linalg  # noqa: E402,F401
from threadpoolctl import threadpool_limits as _threadpool_limits  # noqa: E402

_threadpool_limits(1, user_api="blas")
