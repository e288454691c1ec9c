import numpy as np
import pytest

from fem.linear import amg_solve, direct_solve, method_for, rigid_modes
from fem.newton import NewtonSettings, newton
from fem.potentials import Elastic
from fem.problem import box_mesh, default_material, twisted_bar


def test_rigid_modes_span_the_rest_nullspace():
    mesh = box_mesh((3, 2, 2))
    H = Elastic(mesh.X, mesh.T, default_material()).hessian(mesh.X.ravel())
    B = rigid_modes(mesh.X)
    assert np.linalg.matrix_rank(B) == 6
    assert np.abs(H @ B).max() < 1e-12 * abs(H).max()


def test_amg_matches_direct():
    p = twisted_bar((10, 3, 3))
    free = ~p.fixed
    H = p.potential.hessian(p.x0)[free][:, free]
    b = np.random.default_rng(0).standard_normal(free.sum())
    d = direct_solve(H, b)
    a = amg_solve(H, b, rigid_modes(p.x0)[free], rtol=1e-10)
    assert d.relative_residual < 1e-10 and a.relative_residual < 1e-9 and a.iterations > 0
    assert np.abs(a.dx - d.dx).max() < 1e-6 * np.abs(d.dx).max()


def test_auto_choice_and_stats_name_the_solver():
    assert method_for(100, "auto", 1000) == "direct" and method_for(5000, "auto", 1000) == "amg"
    with pytest.raises(ValueError, match="'auto', 'direct' or 'amg'"):
        method_for(10, "cholmod", 100)
    p = twisted_bar((6, 2, 2), angle=0.5)
    res = newton(p.potential, p.x0, p.fixed, NewtonSettings(direct_max_dofs=10))
    assert res.stats.linear_solver == "amg" and min(res.stats.linear_iterations) > 0


@pytest.mark.parametrize("method", ["amg", "direct"])
def test_step_solver_reuses_the_hierarchy_and_stays_exact(method):
    """AMG hierarchy / LU factors of an earlier Hessian precondition CG on later ones."""
    from fem.linear import StepSolver
    p = twisted_bar((10, 3, 3))
    free = ~p.fixed
    solver = StepSolver(method)
    rng = np.random.default_rng(1)
    for k in range(4):   # a sequence of slowly changing Hessians, as along a Newton solve
        x = p.x0 + 0.002 * k * rng.standard_normal(p.x0.shape) * free
        H = p.potential.hessian(x)[free][:, free]
        b = rng.standard_normal(free.sum())
        sol = solver.solve(H, b, rigid_modes(x)[free], rtol=1e-9)
        assert sol.relative_residual < 1e-8 and sol.method == method
    assert solver.builds < 4
