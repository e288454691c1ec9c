"""The real physics composition on the bar scene (tetmesh.build + fem)."""
import numpy as np
import pytest

from pipelines import samples
from pipelines.tasks import sample_arrays, warm_start
from tetmesh.scene import load


@pytest.fixture(scope="module")
def bar(tmp_path_factory):
    return samples.load_model(load("bar"), tmp_path_factory.mktemp("bar"))


def test_rest_pose_is_its_own_equilibrium(bar):
    x, st = samples.solve_pose(bar, np.zeros((2, 3)))
    assert st["converged"] and st["iterations"] == 0
    np.testing.assert_allclose(x, bar.mesh.X, atol=1e-12)


def test_bent_pose_converges_and_warm_start_from_solution_is_free(bar):
    th = np.zeros((2, 3))
    th[1, 2] = np.radians(25)
    x, st = samples.solve_pose(bar, th)
    assert st["converged"] and st["iterations"] >= 2 and st["residual"] <= 1e-6
    xs = bar.skin(th[None])[0]
    np.testing.assert_array_equal(x[bar.kinematic], xs[bar.kinematic])     # pins held exactly
    d = sample_arrays(bar, th, x)["d_local"]
    assert np.abs(d).max() > 1e-5                                           # flesh moves off the skin
    x2, st2 = samples.solve_pose(bar, th, warm_start(bar, th, th, x))
    assert st2["warm_used"] and st2["iterations"] <= 1
    np.testing.assert_allclose(x2, x, atol=1e-8)


def test_a_start_that_does_not_converge_is_retried_from_the_other(bar, monkeypatch):
    """The chosen start fails (a wild one within a tight iteration cap); the solve is retried
    from the other start (the skin) and the answer, its start and both attempts are reported."""
    from fem.newton import NewtonSettings
    th = np.zeros((2, 3))
    th[1, 2] = np.radians(25)
    ref, st_ref = samples.solve_pose(bar, th)
    xs = bar.skin(th[None])[0]
    wild = xs + 0.02 * np.random.default_rng(0).standard_normal(xs.shape)
    monkeypatch.setattr(samples, "_safe_start", lambda pot, contact, xs_, xw: (xw, True, xs_.copy()))
    cap = NewtonSettings(tol=1e-6, max_iters=st_ref["iterations"] + 2, raise_on_failure=False)
    x, st = samples.solve_pose(bar, th, wild, cap)
    assert st["converged"] and st["retried"] and not st["warm_used"]
    assert st["iterations"] >= cap.max_iters + st_ref["iterations"]     # both attempts counted
    np.testing.assert_allclose(x, ref, atol=1e-7)
    # with no second start there is nothing to retry: an honest failure
    x1, st1 = samples.solve_pose(bar, th, None, NewtonSettings(tol=1e-6, max_iters=1, raise_on_failure=False))
    assert not st1["converged"] and not st1["retried"]
    # an offered start that is not finite is never tried (the skin fails alone, no exception)
    monkeypatch.undo()
    x2, st2 = samples.solve_pose(bar, th, np.full_like(xs, np.nan),
                                 NewtonSettings(tol=1e-6, max_iters=1, raise_on_failure=False))
    assert not st2["converged"] and not st2["retried"] and not st2["warm_used"] and np.isfinite(x2).all()


def test_quasistatic_and_dynamic_ground_truth_sag_under_the_same_gravity(tmp_path):
    """blob has gravity: its rest-pose equilibrium sags, and a dynamic run
    held at the rest pose stays at that equilibrium (the two stages agree)."""
    from tetmesh.build import scene_model
    model = scene_model("blob", tmp_path, verbose=False)
    assert model.scene.dynamics.gravity > 0
    rest = np.zeros((len(model.skeleton.names), 3))
    x, st = samples.solve_pose(model, rest)
    assert st["converged"]
    sag = (x - model.mesh.X)[:, 2]
    assert sag.mean() < -1e-4                       # flesh hangs down
    X, dst, _ = samples.simulate_segment(model, np.repeat(rest[None], 6, axis=0), fps=30.0)
    drift = np.abs(X - x[None]).max()
    assert drift < 0.02 * np.abs(sag).max(), (drift, np.abs(sag).max())


def _cube_pair(gap):
    """(16, 3) vertices of a unit cube and a 0.5 cube above it, its bottom ``gap`` over the top
    (negative: inside), and their SelfContact."""
    from fem.contact import ContactSettings, ContactSurface, SelfContact
    from fem.problem import box_mesh
    cube = box_mesh((1, 1, 1), x_fastest=True)
    V, F = cube.X, cube.F
    X = np.vstack([V, 0.5 * V + [0.2, 0.3, 1.0 + gap]])
    surf = ContactSurface(np.vstack([F, F + 8]), [(np.arange(12), np.arange(12, 24))])
    return X, SelfContact(surf, ContactSettings(dhat=0.01, stiffness=1.0, penalty_stiffness=10.0, depth=0.3))


def test_a_penetration_free_start_beats_a_penetrating_skin():
    """The skin interpenetrates with the lower elastic energy (springs to it); the offered start
    is apart. The start must be the offered one: from the skin a penalty phase would come first."""
    from fem.potentials import PinSprings
    xs, contact = _cube_pair(-0.1)
    xw, _ = _cube_pair(0.1)
    assert contact.penetrating(xs.ravel()) and not contact.penetrating(xw.ravel())
    pot = PinSprings(np.arange(16), xs, 1.0, 16)
    assert pot.energy(xw.ravel()) > pot.energy(xs.ravel())
    x, warm, other = samples._safe_start(pot, contact, xs, xw)
    assert warm and np.array_equal(x, xw) and np.array_equal(other, xs)
    # a penetrating offered start has to win on energy (here it loses to the skin)
    xp, _ = _cube_pair(-0.2)
    x, warm, _ = samples._safe_start(pot, contact, xs, xp)
    assert not warm and np.array_equal(x, xs)


def test_displacement_sensitivity_matches_finite_differences_of_solves(bar):
    """dD/dθ from one factorisation (implicit function theorem + the analytic derivative of the
    polar frames) against central differences of tightly converged solves."""
    from fem.newton import NewtonSettings
    from pipelines.tasks import local_displacement
    cols = samples.sensitivity_columns(bar)
    assert len(cols) >= 1
    theta = np.zeros((len(bar.skeleton.names), 3))
    theta.ravel()[cols] = 0.35 * np.linspace(1.0, -0.6, len(cols))
    tight = NewtonSettings(tol=1e-11, max_iters=80, raise_on_failure=False)
    x, st = samples.solve_pose(bar, theta, settings=tight)
    assert st["converged"]
    J, jc = samples.displacement_sensitivity(bar, theta, x)
    assert np.array_equal(jc, cols) and J.shape == (len(cols), bar.mesh.n_nodes, 3)
    h = 1e-3
    free = ~bar.kinematic
    for c, col in enumerate(cols[:3]):
        d = []
        for s in (1, -1):
            th = theta.copy()
            th.ravel()[col] += s * h
            xs_, st_ = samples.solve_pose(bar, th, x, settings=tight)
            assert st_["converged"]
            d.append(local_displacement(bar, th, xs_))
        fd = (d[0] - d[1]) / (2 * h)
        assert np.abs(fd[free]).max() > 1e-3          # the angle moves the flesh
        # seen: 1e-7 (the differences' own truncation error)
        assert np.abs(J[c][free] - fd[free]).max() <= 1e-5 * np.abs(fd[free]).max()


def test_no_sensitivity_where_the_equilibrium_hessian_cannot_be_trusted(bar, monkeypatch):
    """An indefinite Hessian (Cholesky rejects it) or one too ill-conditioned to refine gives no
    derivative (None: the predictor fits that history without gradients), not an exception."""
    import fem.linear as L
    rest = np.zeros((len(bar.skeleton.names), 3))
    x, st = samples.solve_pose(bar, rest)
    assert st["converged"] and samples.displacement_sensitivity(bar, rest, x) is not None

    def indefinite(*a, **k):
        raise L.NotPositiveDefiniteError("test: not positive definite")
    monkeypatch.setattr(L, "factorisation", indefinite)
    assert samples.displacement_sensitivity(bar, rest, x) is None
    monkeypatch.undo()

    class Stalls:
        def solve(self, b):
            raise L.PrecisionError("test: refinement stalled")
    monkeypatch.setattr(L, "factorisation", lambda *a, **k: Stalls())
    assert samples.displacement_sensitivity(bar, rest, x) is None


def test_a_bdf2_motion_in_segments_equals_one_run_through_the_state_they_hand_on(bar):
    """The dynamics stage cuts a motion into segments; with ``[dynamics] integrator = "bdf2"``
    the state a segment hands the next carries the step before, so the cut changes nothing,
    and the two integrators give different trajectories of the same motion."""
    import dataclasses
    sc = bar.scene
    bdf = dataclasses.replace(bar, scene=dataclasses.replace(sc, dynamics=dataclasses.replace(sc.dynamics, integrator="bdf2")))
    th = np.zeros((7, 2, 3))
    th[:, 1, 2] = np.radians(np.linspace(0.0, 30.0, 7))
    whole, st, _ = samples.simulate_segment(bdf, th, fps=30.0)
    a, _, state = samples.simulate_segment(bdf, th[:4], fps=30.0)
    assert {"x_prev", "v_prev", "h_prev"} <= set(state) and float(state["h_prev"]) == 1.0 / 30.0
    b, _, _ = samples.simulate_segment(bdf, th[4:], fps=30.0, state=dict(state, lead_theta=th[2:4]))
    assert all(st["converged"])
    # (the skinning of a 4- and a 7-frame batch differ in round-off, as for backward Euler)
    np.testing.assert_allclose(np.concatenate([a, b]), whole, rtol=0, atol=1e-12)
    # without the step before, the second segment restarts with a backward-Euler step
    cold = {k: state[k] for k in ("x", "v")}
    c, _, _ = samples.simulate_segment(bdf, th[4:], fps=30.0, state=dict(cold, lead_theta=th[2:4]))
    assert np.abs(c - whole[4:]).max() > 1e-7
    be, _, be_state = samples.simulate_segment(bar, th, fps=30.0)
    assert "x_prev" not in be_state and np.abs(be - whole).max() > 1e-6
