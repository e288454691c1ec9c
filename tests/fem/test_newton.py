import numpy as np
import pytest

from fem.convergence import quadratic_constant
from fem.materials import InvertibleNeoHookean, NeoHookean
from fem.newton import NewtonError, NewtonSettings, newton
from fem.potentials import Elastic, Sum, Traction
from fem.problem import bending_bar, box_mesh, compressed_block, inverted_start, twisted_bar

MAT = InvertibleNeoHookean.from_youngs(1.0, 0.3)
TIGHT = NewtonSettings(tol=1e-11)


def faces(X, axis, value):
    return np.flatnonzero(np.abs(X[:, axis] - value) < 1e-9)


def test_patch_test_affine_boundary_motion_reproduced():
    mesh = box_mesh((3, 3, 3))
    X = mesh.X
    A = np.array([[1.2, 0.1, -0.05], [0.05, 0.9, 0.1], [-0.1, 0.0, 1.1]])
    b = np.array([0.3, -0.2, 0.1])
    exact = X @ A.T + b
    x0 = X.copy()
    x0[: mesh.n_surface] = exact[: mesh.n_surface]        # boundary nodes come first
    fixed = np.zeros_like(X, dtype=bool)
    fixed[: mesh.n_surface] = True
    assert mesh.n_surface < mesh.n_nodes
    res = newton(Elastic(X, mesh.T, MAT), x0.ravel(), fixed.ravel(), TIGHT)
    assert np.abs(x0 - exact).max() > 0.1
    assert np.abs(res.x.reshape(-1, 3) - exact).max() < 1e-12


def uniaxial(L, lateral_free):
    """Unit cube, symmetry planes x=0, y=0, z=0; face x=1 moved to L; lateral faces y=1, z=1
    free (uniaxial stress) or held (uniaxial strain). Returns (x, reaction forces (n, 3), X)."""
    mesh = box_mesh((3, 3, 3))
    X = mesh.X
    fixed = np.zeros_like(X, dtype=bool)
    fixed[faces(X, 0, 0.0), 0] = fixed[faces(X, 1, 0.0), 1] = fixed[faces(X, 2, 0.0), 2] = True
    fixed[faces(X, 0, 1.0), 0] = True
    if not lateral_free:
        fixed[faces(X, 1, 1.0), 1] = fixed[faces(X, 2, 1.0), 2] = True
    x0 = X.copy()
    x0[faces(X, 0, 1.0), 0] = L
    el = Elastic(X, mesh.T, MAT)
    res = newton(el, x0.ravel(), fixed.ravel(), TIGHT)
    return res.x.reshape(-1, 3), el.gradient(res.x).reshape(-1, 3), X


def test_uniaxial_strain_reproduces_notes_values():
    x, f, X = uniaxial(2.0, lateral_free=False)
    P11 = f[faces(X, 0, 1.0), 0].sum()          # reaction force / rest area (= 1)
    P22 = f[faces(X, 1, 1.0), 1].sum()
    assert abs(P11 - 0.77686938) < 1e-8 and abs(P22 - 0.39989260) < 1e-8


def test_uniaxial_stress_reproduces_notes_values():
    x, f, X = uniaxial(2.0, lateral_free=True)
    s = x[faces(X, 1, 1.0), 1]
    assert np.abs(s - 0.79807754).max() < 1e-8
    assert abs(f[faces(X, 0, 1.0), 0].sum() - 0.64674466) < 1e-8
    assert np.abs(f[faces(X, 1, 1.0), 1]).max() < 1e-9    # lateral faces traction free


@pytest.mark.parametrize("mode", ["reflect", "collapse"])
def test_inverted_start_returns_to_rest_and_plain_model_fails(mode):
    p = inverted_start((3, 3, 3), mode)
    J = np.linalg.det(p.potential.terms[0].deformation_gradients(p.x0))
    assert (J <= 0).all()
    res = newton(p.potential, p.x0, p.fixed, TIGHT)
    assert res.stats.converged and np.abs(res.x - p.rest).max() < 1e-10
    plain = Sum([Elastic(p.mesh.X, p.mesh.T, NeoHookean.from_youngs(1.0, 0.3))])
    with pytest.raises(NewtonError, match="not finite.*InvertibleNeoHookean") as e:
        newton(plain, p.x0, p.fixed, TIGHT)
    assert e.value.result is not None and not e.value.result.stats.converged


def test_quadratic_tail_on_compressed_block():
    p = compressed_block((6, 3, 3), strain=0.3)
    res = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-10))
    r = res.stats.residuals
    tail = [k for k in range(len(r) - 1) if r[k] < 1e-2 and r[k + 1] > 1e-12]
    assert len(tail) >= 2
    assert quadratic_constant(r) < 1e3
    assert res.stats.exact_hessian_steps >= 2
    # the projected-only Newton converges linearly on the same problem: the check can fail
    slow = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-10, exact_below=0, max_iters=300))
    assert slow.stats.iterations > res.stats.iterations + 5 and quadratic_constant(slow.stats.residuals) > 1e5


def test_warm_start_reduces_iterations_on_a_pose_sequence():
    """A cantilever under a slowly turning end load (one 'pose' per load direction): cold starts
    from rest, warm from the previous pose's solution."""
    p = bending_bar((8, 2, 2), load=0.01)
    elastic = p.potential.terms[0]
    end = p.mesh.F[(p.mesh.X[p.mesh.F][:, :, 0] > 4.0 - 1e-9).all(axis=1)]
    cold = warm = 0
    prev = None
    for phi in np.linspace(0.0, 0.5, 6):
        pot = Sum([elastic, Traction(p.mesh.X, end, 0.01 * np.array([0.0, np.sin(phi), -np.cos(phi)]))])
        r_cold = newton(pot, p.rest, p.fixed, TIGHT)
        r_warm = newton(pot, p.rest if prev is None else prev, p.fixed, TIGHT)
        assert np.abs(r_warm.x - r_cold.x).max() < 1e-8
        cold += r_cold.stats.iterations
        warm += r_warm.stats.iterations
        prev = r_warm.x
    assert warm < 0.75 * cold, (warm, cold)


def test_line_search_honours_max_step():
    mesh = box_mesh((2, 2, 2))

    class Capped(Elastic):
        calls = 0

        def max_step(self, x, dx):
            Capped.calls += 1
            return 0.25

    pot = Capped(mesh.X, mesh.T, MAT)
    x0 = mesh.X.copy()
    fixed = np.zeros_like(x0, dtype=bool)
    fixed[faces(mesh.X, 2, 0.0)] = True
    x0[faces(mesh.X, 2, 1.0), 2] += 0.3
    res = newton(pot, x0.ravel(), fixed.ravel(), NewtonSettings(max_iters=3, raise_on_failure=False))
    assert Capped.calls == 3 and max(res.stats.step_sizes) <= 0.25


def test_descent_fallback_when_solver_returns_uphill_direction(monkeypatch):
    import fem.newton.solve as nm
    p = compressed_block((4, 2, 2), strain=0.1)
    real = nm._solve_step
    monkeypatch.setattr(nm, "_solve_step", lambda *a: -real(*a))   # a broken linear solver
    res = newton(p.potential, p.x0, p.fixed, NewtonSettings(max_iters=5, raise_on_failure=False))
    assert res.stats.descent_fallbacks == 5
    assert all(np.diff(res.stats.energies) < 0)                     # never went uphill


def test_non_convergence_raises_with_result_or_flags():
    p = twisted_bar((6, 2, 2))
    with pytest.raises(NewtonError, match="max_iters=2") as e:
        newton(p.potential, p.x0, p.fixed, NewtonSettings(max_iters=2))
    assert e.value.result.stats.iterations == 2 and not e.value.result.stats.converged
    res = newton(p.potential, p.x0, p.fixed, NewtonSettings(max_iters=2, raise_on_failure=False))
    assert not res.stats.converged and len(res.stats.residuals) == 3
    assert res.stats.linear_solver == "direct" and res.stats.seconds > 0


class _DoubleWell:
    """Sum of (x_i^2 - 1)^2 with a too-soft 'exact' Hessian (0.1 I): from x = 0.05 its step
    lowers the energy (to x ~ 1.05) while the residual doubles; the projected Hessian is
    |f''| + 0.1 (an honest convex model)."""
    has_exact_hessian = True
    force_scale = 1.0

    def energy(self, x):
        return float(np.sum((x * x - 1.0) ** 2))

    def gradient(self, x):
        return 4.0 * x * (x * x - 1.0)

    def hessian(self, x, project=None):
        import scipy.sparse as sp
        d = np.full(len(x), 0.1) if project is False else np.abs(12.0 * x * x - 4.0) + 0.1
        return sp.diags(d).tocsr()


@pytest.mark.parametrize("growth, undone", [(1.5, 1), (1e9, 0)])
def test_an_exact_step_that_blows_up_the_residual_is_undone(growth, undone):
    s = NewtonSettings(tol=1e-10, exact_below=1.0, exact_growth=growth, check_rigid_modes=False)
    r = newton(_DoubleWell(), np.full(3, 0.05), None, s)
    assert r.stats.converged and np.allclose(np.abs(r.x), 1.0)
    assert r.stats.exact_steps_undone == undone
    if undone:   # the undone step left x where it was: the next residual repeats the start's
        assert r.stats.residuals[1] == r.stats.residuals[0] and r.stats.step_sizes[0] == 0.0
    with pytest.raises(ValueError, match="exact_growth"):
        NewtonSettings(exact_growth=0.5)


class _NoisyEnergy:
    """A potential whose energy carries rounding-like noise of relative size ``noise``
    (deterministic in x), as a sum of many element energies does near rest."""

    def __init__(self, pot, noise):
        self.pot, self.noise = pot, noise
        self.force_scale = pot.force_scale
        self.has_exact_hessian = pot.has_exact_hessian

    def energy(self, x):
        E = self.pot.energy(x)
        jitter = np.sin(1e12 * float(np.sum(x * np.arange(1, len(x) + 1))))
        return E * (1.0 + self.noise * jitter)

    def gradient(self, x):
        return self.pot.gradient(x)

    def hessian(self, x, **kw):
        return self.pot.hessian(x, **kw)


def test_gradient_decides_a_step_the_energy_noise_hides():
    problem = bending_bar(cells=(8, 2, 2))
    noisy = _NoisyEnergy(problem.potential, 1e-12)      # far above the Armijo allowance 64 eps
    res = newton(noisy, problem.x0, problem.fixed, NewtonSettings(tol=1e-13, max_iters=30))
    clean = newton(problem.potential, problem.x0, problem.fixed, NewtonSettings(tol=1e-13))
    assert res.stats.gradient_accepts >= 1
    np.testing.assert_allclose(res.x, clean.x, rtol=0, atol=1e-10 * np.abs(clean.x).max())
    with pytest.raises(NewtonError, match="did not converge"):     # energy alone cannot finish it
        newton(noisy, problem.x0, problem.fixed,
               NewtonSettings(tol=1e-13, max_iters=30, energy_noise=0.0))


@pytest.mark.parametrize("noise", [-1e-12, 1e-2])
def test_bad_energy_noise_is_an_error(noise):
    with pytest.raises(ValueError, match="energy_noise"):
        NewtonSettings(energy_noise=noise)
