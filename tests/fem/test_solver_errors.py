import numpy as np
import pytest

from fem.elements import DegenerateElementError
from fem.linear import LinearSolveError, direct_solve
from fem.materials import InvertibleNeoHookean
from fem.newton import NewtonError, NewtonSettings, RigidModeError, newton
from fem.potentials import Elastic, Gravity, PinSprings, Sum, lumped_masses
from fem.problem import box_mesh

MAT = InvertibleNeoHookean.from_youngs(1.0, 0.3)


def test_degenerate_rest_element():
    mesh = box_mesh((2, 1, 1))
    X = mesh.X.copy()
    X[mesh.T[0, 3]] = X[mesh.T[0, 0]]           # collapse one corner onto another
    with pytest.raises(DegenerateElementError, match="zero or negative volume.*fix"):
        Elastic(X, mesh.T, MAT)


@pytest.mark.parametrize("mu,lam", [(0.0, 1.0), (1.0, -1.0)])
def test_non_positive_lame(mu, lam):
    with pytest.raises(ValueError, match="> 0"):
        InvertibleNeoHookean(mu, lam)


def test_nan_targets_and_start():
    mesh = box_mesh((1, 1, 1))
    t = np.zeros((2, 3))
    t[0, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        PinSprings([0, 1], t, 1.0)
    x0 = mesh.X.ravel().copy()
    x0[4] = np.nan
    with pytest.raises(ValueError, match="x0 contains NaN"):
        newton(Elastic(mesh.X, mesh.T, MAT), x0)


def test_free_body_without_pins_is_a_rigid_mode_error():
    mesh = box_mesh((2, 2, 2))
    pot = Sum([Elastic(mesh.X, mesh.T, MAT), Gravity(lumped_masses(mesh.X, mesh.T, 1.0), [0, 0, -1])])
    with pytest.raises(RigidModeError, match="no fixed dofs and no pin springs"):
        newton(pot, mesh.X.ravel())
    # with pins the same body has a unique equilibrium
    pins = PinSprings(np.arange(4), mesh.X[:4], 10.0)
    assert newton(Sum(pot.terms + [pins]), mesh.X.ravel()).stats.converged
    with pytest.raises(RigidModeError, match="rigid motion"):     # two pins: a free rotation
        newton(Sum(pot.terms + [PinSprings([0, 1], mesh.X[:2], 10.0)]), mesh.X.ravel())


@pytest.mark.parametrize("which", ["one_node", "collinear", "x_only"])
def test_dirichlet_sets_leaving_a_rigid_mode_free(which):
    mesh = box_mesh((2, 2, 2))
    X = mesh.X
    fixed = np.zeros_like(X, dtype=bool)
    if which == "one_node":
        fixed[0] = True                                    # rotations about node 0 remain
    elif which == "collinear":
        line = np.flatnonzero((np.abs(X[:, 1]) < 1e-9) & (np.abs(X[:, 2]) < 1e-9))
        fixed[line] = True                                 # rotation about the x axis remains
    else:
        fixed[:, 0] = True                                 # y, z translations remain
    x0 = X.copy()
    x0[:, 2] += 0.01 * X[:, 0]
    with pytest.raises(RigidModeError, match="rigid motion"):
        newton(Elastic(X, mesh.T, MAT), x0.ravel(), fixed.ravel())


def test_singular_factorisation_is_named():
    import scipy.sparse as sp
    A = sp.csr_matrix(np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(LinearSolveError, match="singular"):
        direct_solve(A, np.ones(2))
    # a potential with no stiffness at all on the free dofs: the factorisation must say so
    fixed = np.zeros(12, dtype=bool)
    fixed[:3] = True
    with pytest.raises(NewtonError, match="singular.*rigid mode"):
        newton(Gravity(np.ones(4), [0, 0, -1]), np.zeros(12), fixed, NewtonSettings(check_rigid_modes=False))
