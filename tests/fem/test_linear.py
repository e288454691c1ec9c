import numpy as np
import pytest
import scipy.sparse as sp

from fem.linear import LinearSolveError, amg_solve, direct_solve, method_for, mkl_pardiso, rigid_modes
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
    """AMG hierarchy / LU factors of an earlier Hessian precondition CG on later ones; the
    direct solver iterates only within its fixed budget of CG iterations."""
    from fem.linear import StepSolver
    p = twisted_bar((10, 3, 3))
    free = ~p.fixed
    solver = StepSolver(method, precision="double")
    rng = np.random.default_rng(1)
    lagged = 0
    for k in range(4):   # a sequence of slowly changing Hessians, as along a Newton solve
        x = p.x0 + 0.002 * k * rng.standard_normal(p.x0.shape) * free
        H = p.potential.hessian(x)[free][:, free]
        b = rng.standard_normal(free.sum())
        budget = solver.lagged_budget() if method == "direct" else None
        builds = solver.builds
        sol = solver.solve(H, b, rigid_modes(x)[free], rtol=1e-9)
        assert sol.relative_residual < 1e-8 and sol.method == method
        if method == "direct" and solver.builds == builds:        # reused the factors
            lagged += 1
            assert 1 <= sol.iterations <= budget
    if method == "amg":
        assert solver.builds < 4
    else:
        assert solver.builds + lagged == 4 and solver.builds >= 1
        assert solver.lagged_budget() == StepSolver.LAGGED_ITERATIONS[solver._lu.name]


def test_direct_step_solver_refactors_when_lagged_cg_costs_more():
    """Factors of a very different Hessian: lagged CG runs over its budget, so the solver
    refactors and does not try lagged CG again in this solve."""
    from fem.linear import StepSolver
    p = twisted_bar((10, 3, 3))
    free = ~p.fixed
    solver = StepSolver("direct", lagged_iterations=2)
    H0 = p.potential.hessian(p.x0)[free][:, free]
    b = np.ones(free.sum())
    solver.solve(H0, b, None, rtol=1e-10)
    H1 = H0 + sp.diags(np.linspace(0.0, 50.0, H0.shape[0]) * H0.diagonal().mean())
    sol = solver.solve(H1, b, None, rtol=1e-10)
    assert solver.builds == 2 and sol.iterations == 0 and sol.relative_residual < 1e-10
    solver.solve(H0, b, None, rtol=1e-10)               # no lagged attempt after the overrun
    assert solver.builds == 3


def test_pardiso_agrees_with_superlu():
    """MKL PARDISO (the preferred direct factorisation) solves the Newton Hessian like SuperLU."""
    from fem.linear import PardisoFactor, SuperLUFactor, direct_backend, factorisation
    assert direct_backend() == "pardiso", "MKL is not installed: pip install mkl (pyproject dependency)"
    p = twisted_bar((10, 3, 3), angle=0.8)
    free = ~p.fixed
    H = p.potential.hessian(p.x0)[free][:, free].tocsr()
    b = np.random.default_rng(2).standard_normal(free.sum())
    ref = SuperLUFactor(H).solve(b)
    f = factorisation(H)
    x = f.solve(b)
    assert f.name == "pardiso" and isinstance(f, PardisoFactor)
    assert np.linalg.norm(ref) > 1e-8
    assert np.linalg.norm(x - ref) <= 1e-8 * np.linalg.norm(ref)
    assert np.linalg.norm(H @ x - b) <= 1e-10 * np.linalg.norm(b)
    # the factors are reusable: a second right-hand side without refactoring
    b2 = b[::-1].copy()
    assert np.linalg.norm(f.solve(b2) - SuperLUFactor(H).solve(b2)) <= 1e-8 * np.linalg.norm(ref)


def test_pardiso_names_singular_matrices_and_zero_diagonals_fall_back():
    import scipy.sparse as sp
    from fem.linear import LinearSolveError, PardisoFactor, factorisation
    with pytest.raises(LinearSolveError, match="singular"):
        PardisoFactor(sp.csr_matrix(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]])))
    # a stored-less diagonal (a dof without stiffness) goes to SuperLU, which can say 'singular'
    A = sp.csr_matrix(np.array([[2.0, 1.0], [1.0, 0.0]]))
    f = factorisation(A)
    assert f.name == "superlu" and np.allclose(A @ f.solve(np.array([1.0, 2.0])), [1.0, 2.0])


def test_pardiso_refactor_reuses_the_analysis_for_the_same_pattern():
    """New values on the analysed pattern: only the numeric factorisation is redone, and the
    solution equals a fresh factorisation's; another pattern gets a fresh analysis."""
    import scipy.sparse as sp
    from fem.linear import PardisoFactor, factorisation
    p = twisted_bar((10, 3, 3), angle=0.8)
    free = ~p.fixed
    rng = np.random.default_rng(3)
    H0 = p.potential.hessian(p.x0)[free][:, free].tocsr()
    x1 = p.x0 + 0.01 * rng.standard_normal(p.x0.shape) * free
    H1 = p.potential.hessian(x1)[free][:, free].tocsr()
    assert np.array_equal(H0.indptr, H1.indptr) and np.array_equal(H0.indices, H1.indices)
    assert abs(H1 - H0).max() > 1e-3 * abs(H0).max()        # the values really changed
    b = rng.standard_normal(free.sum())
    f = PardisoFactor(H0)
    x0 = f.solve(b)
    assert factorisation(H1, reuse=f) is f and f.analyses == 1
    x_reused, x_fresh = f.solve(b), PardisoFactor(H1).solve(b)
    assert np.linalg.norm(x_reused - x0) > 1e-3 * np.linalg.norm(x0)   # new factors, not the old
    assert np.linalg.norm(x_reused - x_fresh) <= 1e-10 * np.linalg.norm(x_fresh)
    assert np.linalg.norm(H1 @ x_reused - b) <= 1e-10 * np.linalg.norm(b)
    # a different pattern (an extra coupling) and a different size: fresh analyses, exact solves
    n = H1.shape[0]
    E = sp.csr_matrix(([1e-3, 1e-3], ([0, n - 1], [n - 1, 0])), shape=(n, n))
    H2 = (H1 + E).tocsr()
    assert H2.nnz > H1.nnz
    f.refactor(H2)
    assert f.analyses == 2 and np.linalg.norm(H2 @ f.solve(b) - b) <= 1e-10 * np.linalg.norm(b)
    H3 = H1[:-3][:, :-3].tocsr()
    f.refactor(H3)
    assert f.analyses == 3 and np.linalg.norm(H3 @ f.solve(b[:-3]) - b[:-3]) <= 1e-10 * np.linalg.norm(b)
    # a singular matrix on the kept pattern: raises, the handle stays usable for the next one
    S = sp.csr_matrix(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 2.0]]))
    f.refactor(2 * S + sp.eye(3, format="csr"))
    with pytest.raises(LinearSolveError, match="zero pivots"):
        f.refactor(S)
    with pytest.raises(LinearSolveError, match="refactor"):
        f.solve(np.ones(3))
    A = S + sp.eye(3, format="csr")
    f.refactor(A)
    assert f.analyses == 4 and np.allclose(A @ f.solve(np.ones(3)), 1.0, atol=1e-12)


@pytest.mark.parametrize("spd,single", [(True, True), (True, False), (False, False)])
def test_pardiso_superset_refactor_keeps_one_analysis_for_couplings_that_come_and_go(spd, single):
    """Contact couplings entering and leaving: the union pattern is analysed once, a matrix inside
    it refactors numerically only, and every solve is the exact one of its own matrix."""
    from fem.linear import PardisoFactor
    if mkl_pardiso() is None:
        pytest.fail("MKL PARDISO cannot be loaded (the declared dependency mkl): run make install")
    p = twisted_bar((8, 3, 3), angle=0.8)
    free = ~p.fixed
    H = p.potential.hessian(p.x0)[free][:, free].tocsr()
    H.eliminate_zeros()
    n = H.shape[0]

    def coupled(i, j, w=1e-2):
        E = sp.csr_matrix(([w, w, w, w], ([i, j, i, j], [j, i, i, j])), shape=(n, n))   # PSD
        return (H + E).tocsr()

    A, B, C = coupled(0, n - 1), coupled(1, n - 2), coupled(0, n - 1) + coupled(1, n - 2) - H
    assert H.nnz < A.nnz < C.nnz and H.nnz < B.nnz < C.nnz      # C: both couplings
    b = np.random.default_rng(1).standard_normal(n)
    f = PardisoFactor(A, spd=spd, single=single)
    for M, analyses in ((H, 1), (B, 2), (A, 2), (C, 2), (H, 2), (B, 2)):
        f.refactor(M, superset=True)
        assert f.analyses == analyses
        assert np.linalg.norm(M @ f.solve(b) - b) <= 1e-10 * np.linalg.norm(b)
    assert f.covers(C) and f.covers(H)
    up = sp.triu(C).tocoo()
    assert np.array_equal(f._keys, np.sort(up.row.astype(np.int64) * n + up.col))   # the union, sorted, once each
    # without superset, another pattern is analysed afresh, as before
    f.refactor(A)
    assert f.analyses == 3 and not f.covers(B)
    assert np.linalg.norm(A @ f.solve(b) - b) <= 1e-10 * np.linalg.norm(b)


def test_pardiso_superset_starts_over_when_the_union_grows_too_large():
    from fem.linear import PardisoFactor
    if mkl_pardiso() is None:
        pytest.fail("MKL PARDISO cannot be loaded (the declared dependency mkl): run make install")
    D = sp.identity(40, format="csr") * 4.0
    far = sp.csr_matrix(np.ones((40, 40))) + 40 * sp.identity(40)       # dense: far past GROWTH
    f = PardisoFactor(D, spd=True)
    f.refactor(far.tocsr(), superset=True)
    assert f.analyses == 2 and len(f._keys) == 40 * 41 // 2
    f.refactor(D, superset=True)                                         # inside: kept
    assert f.analyses == 2 and np.allclose(f.solve(np.ones(40)), 0.25)


def test_newton_keep_analysis_reaches_the_same_solution():
    """keep_analysis changes the linear algebra's pattern only: the same iterates to round-off."""
    p = twisted_bar((10, 3, 3), angle=0.8)
    a = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9))
    b = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9, keep_analysis=True))
    assert b.stats.converged and b.stats.iterations == a.stats.iterations >= 3
    assert np.abs(b.x - a.x).max() <= 1e-9 * np.abs(a.x).max()


def test_restriction_reuses_the_pattern_and_matches_fancy_indexing():
    from fem.newton import Restriction
    p = twisted_bar((6, 2, 2), angle=0.5)
    free = ~p.fixed
    restrict = Restriction(free)
    rng = np.random.default_rng(4)
    first = None
    for k in range(3):
        H = p.potential.hessian(p.x0 + 0.01 * k * rng.standard_normal(p.x0.shape) * free).tocsr()
        R = restrict(H)
        ref = H[free][:, free]
        assert R.shape == ref.shape and abs(R - ref).max() == 0.0 and abs(ref).max() > 0
        first = R if first is None else first
        assert np.shares_memory(R.indices, first.indices)   # one pattern, gathered values only


def _bar_hessians():
    p = twisted_bar((10, 3, 3), angle=0.8)
    free = ~p.fixed
    H = p.potential.hessian(p.x0)[free][:, free].tocsr()
    lam_min = float(np.linalg.eigvalsh(H.toarray())[0])
    assert lam_min > 0
    # the same pattern, shifted past its smallest eigenvalue: symmetric indefinite, nonsingular
    Hi = H.copy()
    Hi.data[Hi.indices == np.repeat(np.arange(H.shape[0]), np.diff(H.indptr))] -= 1.5 * lam_min
    assert np.array_equal(Hi.indices, H.indices) and np.linalg.eigvalsh(Hi.toarray())[0] < 0
    return p, free, H, Hi


def test_pardiso_cholesky_solves_spd_rejects_indefinite_and_keeps_its_analysis():
    from fem.linear import NotPositiveDefiniteError, PardisoFactor, SuperLUFactor, factorisation
    _, free, H, Hi = _bar_hessians()
    b = np.random.default_rng(5).standard_normal(H.shape[0])
    f = factorisation(H, spd=True)
    assert isinstance(f, PardisoFactor) and f.spd
    ref = SuperLUFactor(H).solve(b)
    assert np.linalg.norm(f.solve(b) - ref) <= 1e-9 * np.linalg.norm(ref)
    with pytest.raises(NotPositiveDefiniteError, match="not positive definite"):
        f.refactor(Hi)
    assert not f.valid and f.analyses == 1
    f.refactor(H)                                   # numeric phase only: the analysis survived
    assert f.valid and f.analyses == 1
    assert np.linalg.norm(f.solve(b) - ref) <= 1e-9 * np.linalg.norm(ref)
    # LDL^T factors the indefinite matrix
    xi = PardisoFactor(Hi).solve(b)
    assert np.linalg.norm(Hi @ xi - b) <= 1e-9 * np.linalg.norm(b)


def test_single_precision_cholesky_is_refined_to_double_accuracy():
    """Mixed precision: the raw single-precision solve is ~1e-6 accurate, the refined one matches
    double-precision factors to 1e-10 (relative residual), and single is Cholesky only."""
    from fem.linear import PardisoFactor
    _, _, H, _ = _bar_hessians()
    b = np.random.default_rng(7).standard_normal(H.shape[0])
    f32, f64 = PardisoFactor(H, spd=True, single=True), PardisoFactor(H, spd=True)
    assert f32._data.dtype == np.float32 and f64._data.dtype == np.float64
    raw, x, ref = f32.solve(b, refine=False), f32.solve(b), f64.solve(b)
    rel = lambda y: np.linalg.norm(H @ y - b) / np.linalg.norm(b)   # noqa: E731
    assert 1e-9 < rel(raw) < 1e-4          # single precision really was used ...
    assert rel(x) <= PardisoFactor.REFINE_RTOL and rel(ref) < 1e-13   # ... and refined away
    assert np.linalg.norm(x - ref) <= 1e-8 * np.linalg.norm(ref)
    # several right-hand sides in one call: the same answers as one at a time
    Bm = np.random.default_rng(8).standard_normal((H.shape[0], 3))
    for f in (f32, f64):
        Xm = f.solve(Bm)
        assert Xm.shape == Bm.shape
        assert all(np.linalg.norm(Xm[:, j] - f.solve(Bm[:, j])) <= 1e-9 * np.linalg.norm(Xm[:, j]) for j in range(3))
    with pytest.raises(ValueError, match="Cholesky only"):
        PardisoFactor(H, spd=False, single=True)


def _ill_conditioned_spd(n=40, cond=1e10, seed=3):
    """A dense-in-a-band SPD matrix with condition number ``cond``: beyond single precision."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    A = (Q * np.logspace(0, -np.log10(cond), n)) @ Q.T
    return sp.csr_matrix(0.5 * (A + A.T))


def test_single_precision_fails_loudly_and_the_step_solver_falls_back_to_double():
    from fem.linear import NotPositiveDefiniteError, PardisoFactor, PrecisionError, StepSolver
    A = _ill_conditioned_spd()
    b = np.random.default_rng(1).standard_normal(A.shape[0])
    with pytest.raises((PrecisionError, NotPositiveDefiniteError)):
        PardisoFactor(A, spd=True, single=True).solve(b)
    s = StepSolver("direct", lagged_iterations=0)
    sol = s.solve(A, b, None, 1e-10)           # a projected Hessian: definite
    assert s._single_failed and not s._lu.single
    xref = np.linalg.solve(A.toarray(), b)
    # cond 1e10: what double precision can do, where single's 1e-7 x 1e10 is no digit at all
    assert np.linalg.norm(sol.dx - xref) <= 1e-3 * np.linalg.norm(xref)
    assert np.linalg.norm(A @ sol.dx - b) <= 1e-6 * np.linalg.norm(b)
    s.close()
    with pytest.raises(ValueError, match="precision"):
        StepSolver("direct", precision="half")


def test_newton_in_mixed_precision_takes_the_double_precision_path():
    """Same iterations, same equilibrium (to far below the solver tolerance), fewer seconds is the
    benchmark's business (bench/quasistatic.py: mixed_precision_gain)."""
    p = twisted_bar((10, 3, 3), angle=0.8)
    r = {pr: newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9, precision=pr)) for pr in ("mixed", "double")}
    assert r["mixed"].stats.iterations == r["double"].stats.iterations >= 3
    assert np.abs(r["mixed"].x - r["double"].x).max() <= 1e-9 * np.abs(p.x0).max()
    with pytest.raises(ValueError, match="precision"):
        NewtonSettings(precision="single")


def test_step_solver_cholesky_policy():
    """Cholesky first; a matrix it rejects is solved by LDL^T, and after an indefinite exact
    Hessian the solver goes straight to LDL^T for exact Hessians (one failed Cholesky a solve)."""
    from fem.linear import PardisoFactor, StepSolver
    _, _, H, Hi = _bar_hessians()
    b = np.ones(H.shape[0])
    s = StepSolver("direct", lagged_iterations=0)
    sol = s.solve(H, b, None, 1e-10)
    assert s._lu.spd and np.linalg.norm(H @ sol.dx - b) <= 1e-9 * np.linalg.norm(b)
    calls = []
    orig = PardisoFactor.refactor

    def spy(self, A, superset=False):
        calls.append(self.spd)
        return orig(self, A)
    PardisoFactor.refactor = spy
    try:
        for _ in range(2):
            sol = s.solve(Hi, b, None, 1e-10, definite=False)
            assert np.linalg.norm(Hi @ sol.dx - b) <= 1e-9 * np.linalg.norm(b) and not s._lu.spd
        sol = s.solve(H, b, None, 1e-10)                 # a projected Hessian: Cholesky again
        assert s._lu.spd and np.linalg.norm(H @ sol.dx - b) <= 1e-9 * np.linalg.norm(b)
    finally:
        PardisoFactor.refactor = orig
    # first exact: Cholesky (rejected) then LDL^T; second exact: LDL^T only; then Cholesky
    assert calls.count(True) == 2 and calls.count(False) == 2 and calls[0] is True
    s.close()


def test_newton_hands_its_factors_to_the_next_solve_of_the_same_mesh():
    """The symbolic analysis is done once for a sequence of solves on one mesh (the pool), and
    pooled factors change no result."""
    from fem.linear import PARDISO_POOL
    p = twisted_bar((10, 3, 3), angle=0.8)
    PARDISO_POOL.clear()
    r1 = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9))
    assert len(PARDISO_POOL._idle) == 1
    handle = PARDISO_POOL._idle[0]
    n_analyses = handle.analyses
    r2 = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9))
    assert PARDISO_POOL._idle == [handle] and handle.analyses == n_analyses
    assert r1.stats.iterations == r2.stats.iterations >= 3
    assert np.array_equal(r1.x, r2.x)
    size = PARDISO_POOL.size
    PARDISO_POOL.size = 0                 # no pool: every solve analyses afresh, same answer
    try:
        PARDISO_POOL.clear()
        r3 = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9))
        assert PARDISO_POOL._idle == [] and np.array_equal(r3.x, r1.x)
    finally:
        PARDISO_POOL.size = size


def test_mkl_threading_layer_rule(monkeypatch):
    """MKL runs sequentially where one thread was asked for (Dask workers set MKL_NUM_THREADS=1:
    its TBB layer would ignore that and oversubscribe the cores), threaded elsewhere."""
    from fem.linear import one_thread
    monkeypatch.setenv("MKL_NUM_THREADS", "1")
    assert one_thread()
    monkeypatch.setenv("MKL_NUM_THREADS", "2")
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert not one_thread()
    monkeypatch.delenv("MKL_NUM_THREADS")
    assert not one_thread()
    monkeypatch.setattr("os.cpu_count", lambda: 1)
    assert one_thread()


def test_pardiso_as_the_first_threaded_call_of_a_process():
    """MKL's TBB layer needs libtbb, which numba loads only once a parallel kernel has run; MKL
    aborts the whole process when it is missing. A process whose first threaded call is a
    PARDISO factorisation must survive it (and solve correctly)."""
    import os
    import subprocess
    import sys
    code = ("import numpy as np, scipy.sparse as sp\n"
            "from fem.linear import factorisation\n"
            "A = sp.diags([np.full(49, -1.0), np.full(50, 4.0), np.full(49, -1.0)], [-1, 0, 1]).tocsr()\n"
            "x = factorisation(A, spd=True, single=True).solve(np.ones(50))\n"
            "print(float(np.abs(A @ x - 1).max()))\n")
    env = {k: v for k, v in os.environ.items() if k != "MKL_NUM_THREADS"}
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=root, timeout=120)
    assert p.returncode == 0, p.stderr[-500:]
    assert float(p.stdout.strip().splitlines()[-1]) < 1e-12


def test_newton_iterates_do_not_depend_on_threads_or_the_clock(monkeypatch):
    """The same Newton problem solved under 1 and 2 threads, and with clocks that make
    factorisations look free or very dear, takes the same steps: no solver choice is timed."""
    import time

    from threadpoolctl import threadpool_limits

    from fem.linear import StepSolver
    # a budget lagged CG fits in on this bar, so the lagged-or-refactor choice is exercised
    monkeypatch.setattr(StepSolver, "LAGGED_ITERATIONS", {"pardiso": 12, "superlu": 12})
    p = twisted_bar((10, 3, 3), angle=0.2)
    runs = []
    for threads, seed in ((1, 0), (2, 1), (1, 2)):
        rng = np.random.default_rng(seed)
        clock = iter(np.cumsum(rng.exponential(rng.choice([1e-6, 1e3]), 100_000)))
        monkeypatch.setattr(time, "perf_counter", lambda: float(next(clock)))
        with threadpool_limits(threads):
            runs.append(newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9)))
    base = runs[0].stats
    assert base.iterations >= 3 and max(base.linear_iterations) >= 1     # lagged CG was used
    for r in runs[1:]:
        assert r.stats.iterations == base.iterations
        assert r.stats.linear_iterations == base.linear_iterations
        assert np.array_equal(r.x, runs[0].x)


def test_newton_lagged_iterations_setting_reaches_the_step_solver():
    """lagged_iterations=0: every step is a fresh direct solve (no CG), the same equilibrium."""
    p = twisted_bar((10, 3, 3), angle=0.8)
    a = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9, lagged_iterations=50))
    b = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=1e-9, lagged_iterations=0))
    assert b.stats.converged and b.stats.iterations >= 3 and not any(b.stats.linear_iterations)
    assert any(a.stats.linear_iterations)                  # the budget is really used when given
    assert np.abs(b.x - a.x).max() <= 1e-8 * np.abs(a.x).max()
