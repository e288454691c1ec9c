"""Equilibrium sensitivity (implicit-function theorem) against finite differences of solves."""
import numpy as np
import pytest

import fem.linear as L
from fem.materials import InvertibleNeoHookean
from fem.newton import NewtonSettings, newton
from fem.potentials import Elastic, Gravity, Sum, lumped_masses
from fem.problem import box_mesh
from fem.sensitivity import equilibrium_sensitivity

MAT = InvertibleNeoHookean.from_youngs(1.0, 0.3)
TIGHT = NewtonSettings(tol=1e-12, max_iters=60)


def bar_problem():
    """A 4x2x2 bar clamped at x=0, its x=2 face moved by a twist angle p[0] and a lift p[1];
    gravity makes the equilibrium nonlinear in both. Returns (potential, X, fixed (3n,), move)."""
    mesh = box_mesh((4, 2, 2), size=(2.0, 0.5, 0.5))
    X = mesh.X
    pot = Sum([Elastic(X, mesh.T, MAT), Gravity(lumped_masses(X, mesh.T, 1.0), (0.0, 0.0, -0.2))])
    left, right = np.abs(X[:, 0]) < 1e-9, np.abs(X[:, 0] - 2.0) < 1e-9
    fixed = np.repeat(left | right, 3)

    def move(p):
        """(n, 3) start with the kinematic nodes at their targets for parameters p (2,)."""
        c, s = np.cos(p[0]), np.sin(p[0])
        x = X.copy()
        y, z = X[right, 1] - 0.25, X[right, 2] - 0.25
        x[right, 1], x[right, 2] = 0.25 + c * y - s * z, 0.25 + s * y + c * z + p[1]
        return x
    return pot, X, fixed, move


def equilibrium(pot, fixed, move, p, x0=None):
    x = move(p) if x0 is None else np.where(fixed.reshape(-1, 3), move(p), x0.reshape(-1, 3))
    r = newton(pot, x.ravel(), fixed, TIGHT)
    assert r.stats.converged
    return r.x


@pytest.mark.parametrize("p", [(0.0, 0.0), (0.4, 0.1), (-0.7, -0.15)])
def test_sensitivity_matches_central_differences_of_solves(p):
    pot, X, fixed, move = bar_problem()
    p = np.array(p, float)
    x = equilibrium(pot, fixed, move, p)
    eps, h = 1e-6, 1e-4
    dk = np.stack([(move(p + eps * e) - move(p - eps * e)).ravel() / (2 * eps) for e in np.eye(2)])
    dx = equilibrium_sensitivity(pot, x, fixed, dk)
    assert dx.shape == (2, x.size)
    np.testing.assert_array_equal(dx[:, fixed], dk[:, fixed])            # kinematic rows as given
    for c, e in enumerate(np.eye(2)):
        fd = (equilibrium(pot, fixed, move, p + h * e, x) - equilibrium(pot, fixed, move, p - h * e, x)) / (2 * h)
        assert np.abs(fd[~fixed]).max() > 1e-2                           # the parameter moves the free nodes
        assert np.abs(dx[c, ~fixed] - fd[~fixed]).max() <= 1e-5 * np.abs(fd[~fixed]).max()


def test_sensitivity_is_linear_in_the_directions():
    pot, X, fixed, move = bar_problem()
    x = equilibrium(pot, fixed, move, np.array([0.3, 0.05]))
    d = np.random.default_rng(0).standard_normal((3, x.size))
    one = equilibrium_sensitivity(pot, x, fixed, d)
    mixed = equilibrium_sensitivity(pot, x, fixed, [2.0 * d[0] - d[1]])
    np.testing.assert_allclose(mixed[0], 2.0 * one[0] - one[1], atol=1e-9 * np.abs(one).max())


def test_an_indefinite_hessian_raises_and_a_bad_mask_is_named(monkeypatch):
    pot, X, fixed, move = bar_problem()
    x = move(np.zeros(2)).ravel()
    with pytest.raises(ValueError, match="fixed must be"):
        equilibrium_sensitivity(pot, x, fixed[:-3], np.zeros((1, x.size)))

    def indefinite(*a, **k):
        raise L.NotPositiveDefiniteError("test: not positive definite")
    monkeypatch.setattr(L, "factorisation", indefinite)
    with pytest.raises(L.LinearSolveError):
        equilibrium_sensitivity(pot, x, fixed, np.zeros((1, x.size)))
