"""Comparison integrators on the same potentials: symplectic Euler, plain backward Euler, and
the highest natural frequency that bounds explicit steps."""
from __future__ import annotations

import numpy as np

from fem.newton import NewtonSettings

from .inertia import check_dt
from .step import backward_euler_step


def highest_frequency(potential, mass: np.ndarray, x: np.ndarray, fixed_nodes=()) -> float:
    """omega_max (rad/s): the largest natural frequency of ``potential`` linearised at x, with
    the ``fixed_nodes`` held and lumped ``mass`` (n,) — the step limit of explicit integrators
    is omega_max h = 2. Dense generalised eigenproblem: small meshes only (a few thousand dofs).

    x : (n, 3) or (3n,) float64; fixed_nodes : node ids held fixed.
    """
    import scipy.linalg as sla
    x = np.asarray(x, np.float64).reshape(-1, 3)
    free = np.setdiff1d(np.arange(len(x)), np.asarray(fixed_nodes, np.int64))
    dof = (3 * free[:, None] + np.arange(3)).ravel()
    K = potential.hessian(x.ravel()).toarray()[np.ix_(dof, dof)]
    M = np.diag(np.repeat(np.asarray(mass, np.float64)[free], 3))
    return float(np.sqrt(sla.eigh(K, M, eigvals_only=True).max()))


def symplectic_euler(internal, mass: np.ndarray, x0: np.ndarray, v0: np.ndarray, h: float, steps: int,
                     gravity=(0.0, 0.0, 0.0), fixed_nodes: np.ndarray | None = None) -> np.ndarray:
    """Explicit (symplectic) Euler on the same potential: v += h M^-1 (-grad Psi + M g); x += h v.

    Parameters
    ----------
    internal : Potential; mass : (n,); x0, v0 : (n, 3); h : step (s); steps : int.
    fixed_nodes : (p,) int nodes held at their x0 positions.

    Returns
    -------
    (steps + 1, n, 3) positions (non-finite once it has blown up).
    """
    check_dt(h)
    mass = np.asarray(mass, dtype=np.float64)
    x = np.asarray(x0, dtype=np.float64).ravel().copy()
    v = np.asarray(v0, dtype=np.float64).ravel().copy()
    free = np.ones(len(x), bool)
    if fixed_nodes is not None:
        free[(3 * np.asarray(fixed_nodes, dtype=np.int64)[:, None] + np.arange(3)).ravel()] = False
    minv = np.where(free, 1.0 / np.maximum(np.repeat(mass, 3), 1e-300), 0.0)
    g = np.tile(np.asarray(gravity, dtype=np.float64), len(mass))
    out = [x.reshape(-1, 3).copy()]
    with np.errstate(all="ignore"):
        for _ in range(steps):
            v = v + h * (-minv * internal.gradient(x) + np.where(free, g, 0.0))
            x = x + h * v
            out.append(x.reshape(-1, 3).copy())
    return np.array(out)


def backward_euler(internal, mass: np.ndarray, x0: np.ndarray, v0: np.ndarray, h: float, steps: int,
                   gravity=(0.0, 0.0, 0.0), fixed_nodes: np.ndarray | None = None,
                   settings: NewtonSettings | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Plain backward Euler without kinematics or contact (for checks and comparisons).

    Returns positions and velocities, each (steps + 1, n, 3).
    """
    check_dt(h)
    n = len(mass)
    x = np.asarray(x0, dtype=np.float64).ravel().copy()
    v = np.asarray(v0, dtype=np.float64).ravel().copy()
    kin = np.zeros(0, np.int64) if fixed_nodes is None else np.asarray(fixed_nodes, np.int64)
    dofs = (3 * kin[:, None] + np.arange(3)).ravel()
    settings = settings or NewtonSettings(tol=1e-10, max_iters=50)
    X, V = [x.reshape(n, 3).copy()], [v.reshape(n, 3).copy()]
    for _ in range(steps):
        x, v, _, _ = backward_euler_step(internal, mass, x, v, dofs, x[dofs], h, np.asarray(gravity, float),
                                         None, settings)
        X.append(x.reshape(n, 3).copy())
        V.append(v.reshape(n, 3).copy())
    return np.array(X), np.array(V)
