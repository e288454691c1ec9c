"""fleshforge: fem -- physics on a tet mesh.

``elements`` (rest shapes, P1 gradients), ``materials`` (plain and invertible
neo-Hookean: energy density / stress / PSD-projected stiffness of F),
``assembly`` (fixed CSR pattern), ``potentials`` (Elastic, PinSprings, Gravity,
Traction, Sum: energy / gradient / hessian of x (3n,)), ``newton`` (one generic
Newton with Armijo line search, stats, explicit failure), ``linear`` (direct or
AMG-CG), ``problem`` (procedural meshes and reference problems),
``convergence`` (``make convergence``); ``contact`` and ``dynamics`` build on them.
"""
