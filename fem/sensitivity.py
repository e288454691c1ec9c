"""Equilibrium sensitivity by the implicit-function theorem.

At an equilibrium x*(p) of a potential whose kinematic dofs k follow a parameter p and whose
free dofs f satisfy grad_f E(x) = 0, differentiating the equilibrium gives

    H_ff dx_f/dp = -H_fk dx_k/dp,

one solve per parameter on the exact (unprojected) Hessian, all right-hand sides at once.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

import fem.linear as linear


def equilibrium_sensitivity(potential, x: np.ndarray, fixed: np.ndarray, dx_fixed: np.ndarray) -> np.ndarray:
    """dx/dp of the equilibrium ``x`` for k parameter directions.

    Parameters
    ----------
    potential : fem.potentials.Potential whose ``hessian(x, project=False)`` is exact.
    x : (3n,) or (n, 3) float64 equilibrium (free dofs at zero gradient).
    fixed : (3n,) bool kinematic dofs.
    dx_fixed : (k, 3n) or (k, n, 3) float64 derivatives of the positions along each direction;
        only the kinematic entries are read.

    Returns
    -------
    dx : (k, 3n) float64, the kinematic entries copied from ``dx_fixed``, the free ones solved.

    Raises
    ------
    fem.linear.LinearSolveError
        The free block of the Hessian is not positive definite (``NotPositiveDefiniteError``) or
        too ill-conditioned to refine (``PrecisionError``): no derivative to trust.
    """
    x = np.asarray(x, np.float64).ravel()
    fixed = np.asarray(fixed, bool)
    if fixed.shape != x.shape:
        raise ValueError(f"fixed must be ({x.size},) bool like x.ravel(), got {fixed.shape}")
    dx = np.array(dx_fixed, np.float64).reshape(-1, x.size)
    free = ~fixed
    rows = sp.csr_matrix(potential.hessian(x, project=False))[free]
    lu = linear.factorisation(rows[:, free].tocsr(), spd=True, single=True)
    try:
        rhs = -(rows[:, fixed].tocsr() @ dx[:, fixed].T)
        dx[:, free] = np.asarray(lu.solve(rhs)).T
    finally:
        linear.PARDISO_POOL.give(lu)    # the next solve on this pattern reuses the analysis
    return dx
