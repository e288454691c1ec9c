"""Backward Euler and BDF2: convergence order, exact oscillator damping, stability, contact at rest, bad input."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fem.contact import ContactSettings, ContactSurface, SelfContact, barrier_stiffness
from fem.dynamics import (DynamicsSettings, Inertia, MotionError, backward_euler, highest_frequency,
                          lumped_mass, simulate, symplectic_euler)
from fem.materials import InvertibleNeoHookean, NeoHookean
from fem.newton import NewtonSettings
from fem.potentials import Elastic, PinSprings
from fem.problem import box_mesh

G = (0.0, 0.0, -9.81)


def _block(origin, size, nx=1):
    """Box of nx x 1 x 1 cubes, 6 tets each, nodes x fastest; returns X, T, outward boundary faces F."""
    m = box_mesh((nx, 1, 1), np.broadcast_to(np.asarray(size, float), (3,)), origin, x_fastest=True)
    return m.X, m.T, m.F


def _tet_case():
    """A single neo-Hookean tet, three nodes held, the fourth swung at ~20 % strain under gravity,
    and its DOP853 trajectory end point."""
    X, T, _ = _block(np.zeros(3), 0.1)
    X, T = X[[0, 1, 2, 4]], np.array([[0, 1, 2, 3]])
    psi = Elastic(X, T, NeoHookean.from_youngs(200.0, 0.3))
    m = lumped_mass(X, T, 1000.0)
    v0 = np.zeros((4, 3))
    v0[3] = [0.15, -0.1, 0.2]                           # ~20 % strain swing: nonlinear regime

    def rhs(t, y):
        x = X.copy()
        x[3] = y[:3]
        return np.r_[y[3:], -psi.gradient(x.ravel())[9:] / m[3] + G]
    t_end = 0.1
    ref = solve_ivp(rhs, (0, t_end), np.r_[X[3], v0[3]], method="DOP853", rtol=1e-12, atol=1e-14).y[:3, -1]
    return X, psi, m, v0, t_end, ref


def test_single_tet_converges_first_order_in_h():
    X, psi, m, v0, t_end, ref = _tet_case()
    hs, errs = [], []
    for N in (16, 32, 64):
        Xs, _ = backward_euler(psi, m, X, v0, t_end / N, N, gravity=G, fixed_nodes=[0, 1, 2],
                               settings=NewtonSettings(tol=1e-9, max_iters=30))
        hs.append(t_end / N)
        errs.append(np.linalg.norm(Xs[-1, 3] - ref))
    assert np.linalg.norm(ref - X[3]) > 0.01           # it really moved
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    print("backward Euler vs DOP853: h", hs, "error", errs, "slope", slope)
    assert abs(slope - 1.0) < 0.15, (slope, errs)


def _tet_run(X, psi, m, v0, h, frames, integrator, previous=None):
    st = DynamicsSettings(dt=h, gravity=G, integrator=integrator, newton=NewtonSettings(tol=1e-10, max_iters=30))
    return simulate(psi, m, X, np.arange(3), np.repeat(X[None, :3], frames, axis=0), st, v0=v0, previous=previous)


def test_bdf2_converges_second_order_where_backward_euler_is_first():
    X, psi, m, v0, t_end, ref = _tet_case()
    errs = {"bdf2": [], "backward_euler": []}
    for N in (16, 32, 64):
        for name in errs:
            errs[name].append(np.linalg.norm(_tet_run(X, psi, m, v0, t_end / N, N + 1, name).positions[-1, 3] - ref))
    hs = t_end / np.array([16, 32, 64])
    slope = {k: np.polyfit(np.log(hs), np.log(e), 1)[0] for k, e in errs.items()}
    print("vs DOP853:", errs, "slopes", slope)
    assert abs(slope["bdf2"] - 2.0) < 0.25 and abs(slope["backward_euler"] - 1.0) < 0.15, slope
    assert errs["bdf2"][-1] < 0.1 * errs["backward_euler"][-1]


def test_bdf2_in_pieces_equals_one_run_and_restarts_after_a_step_of_another_length():
    X, psi, m, v0, t_end, _ = _tet_case()
    h = t_end / 20
    whole = _tet_run(X, psi, m, v0, h, 21, "bdf2")
    first = _tet_run(X, psi, m, v0, h, 8, "bdf2")
    rest = _tet_run(first.positions[-1], psi, m, first.velocities[-1], h, 14, "bdf2", first.previous)
    np.testing.assert_array_equal(rest.positions, whole.positions[7:])
    # without the step before, the piece starts with backward Euler: another trajectory
    cold = _tet_run(first.positions[-1], psi, m, first.velocities[-1], h, 14, "bdf2")
    assert np.abs(cold.positions - whole.positions[7:]).max() > 1e-6
    # a step before of another length is not continued either (the two-step formula assumes one h)
    other = _tet_run(first.positions[-1], psi, m, first.velocities[-1], h, 14, "bdf2",
                     first.previous[:2] + (2 * h,))
    np.testing.assert_array_equal(other.positions, cold.positions)


def test_bdf2_stays_bounded_and_damps_far_past_the_explicit_step_limit():
    m, k = 2.0, 50.0
    h = 20.0 / np.sqrt(k / m)                                  # w h = 20
    st = DynamicsSettings(dt=h, integrator="bdf2", newton=NewtonSettings(tol=1e-12, max_iters=20))
    tr = simulate(PinSprings([0], np.zeros((1, 3)), k), np.array([m]), np.array([[0.1, 0.2, -0.3]]),
                  np.zeros(0, int), np.zeros((40, 0, 3)), st, v0=np.array([[0.5, 0.0, 0.1]]))
    E = 0.5 * m * (tr.velocities ** 2).sum((1, 2)) + 0.5 * k * (tr.positions ** 2).sum((1, 2))
    assert np.all(E[1:] <= E[0]) and E[-1] < 1e-6 * E[0]


def test_an_unknown_integrator_is_an_error():
    with pytest.raises(ValueError, match="integrator must be one of backward_euler, bdf2"):
        DynamicsSettings(dt=0.01, integrator="rk4")


@pytest.mark.parametrize("wh", [0.1, 1.0, 2.5, 10.0])
def test_linear_oscillator_energy_decays_by_one_over_one_plus_w2h2(wh):
    m, k = 2.0, 50.0
    w = np.sqrt(k / m)
    h = wh / w
    spring = PinSprings([0], np.zeros((1, 3)), k)
    X, V = backward_euler(spring, np.array([m]), np.array([[0.1, 0.2, -0.3]]), np.array([[0.5, 0.0, 0.1]]), h, 8)
    E = 0.5 * m * (V ** 2).sum((1, 2)) + 0.5 * k * (X ** 2).sum((1, 2))
    np.testing.assert_allclose(E[1:] / E[:-1], 1.0 / (1.0 + wh ** 2), rtol=1e-9)


def test_highest_frequency_of_a_mass_on_a_spring():
    from fem.potentials import PinSprings
    x = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    springs = PinSprings(np.array([0, 1]), x.copy(), 400.0, 2)       # k = 400 N/m per node
    m = np.array([1.0, 4.0])
    assert abs(highest_frequency(springs, m, x) - 20.0) < 1e-9      # sqrt(k / m_min)
    assert abs(highest_frequency(springs, m, x, fixed_nodes=[0]) - 10.0) < 1e-9


def _stability_scene():
    X, T, _ = _block(np.zeros(3), [0.3, 0.1, 0.1], nx=3)
    mat = InvertibleNeoHookean.from_youngs(1e4, 0.3)
    psi = Elastic(X, T, mat)
    m = lumped_mass(X, T, 1000.0)
    fixed = np.flatnonzero(X[:, 0] == 0)
    w_max = highest_frequency(psi, m, X, fixed)
    return X, psi, m, fixed, w_max


def test_symplectic_euler_blows_up_above_its_step_limit_where_backward_euler_stays_bounded():
    X, psi, m, fixed, w_max = _stability_scene()
    v0 = np.zeros_like(X)
    v0[X[:, 0] > 0.25, 2] = 0.01                       # small kick: the linear regime
    amp = lambda traj: np.max(np.abs(np.nan_to_num(traj - X, nan=np.inf)), axis=(1, 2))
    stable = symplectic_euler(psi, m, X, v0, 0.9 * 2 / w_max, 200, fixed_nodes=fixed)
    unstable = symplectic_euler(psi, m, X, v0, 1.1 * 2 / w_max, 200, fixed_nodes=fixed)
    assert np.isfinite(stable).all() and amp(stable).max() < 0.01
    a = amp(unstable)
    assert not np.isfinite(unstable).all() or a[-1] > 1e3 * a[1]
    for wh in (2.2, 20.0):
        Xb, _ = backward_euler(psi, m, X, v0, wh / w_max, 40, fixed_nodes=fixed,
                               settings=NewtonSettings(tol=1e-7))
        assert np.isfinite(Xb).all() and amp(Xb).max() < 0.01


def test_block_dropped_on_a_plane_rests_with_contact_force_equal_to_weight():
    Xb, T, Fb = _block(np.array([-0.05, -0.05, 0.01]), 0.1)
    ground = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    X = np.vstack([Xb, ground])
    F = np.vstack([Fb, [[8, 9, 10], [8, 10, 11]]])
    S = ContactSurface(F, [(np.arange(len(Fb)), np.array([len(Fb), len(Fb) + 1]))])
    m = lumped_mass(X, T, 1000.0)
    weight = m.sum() * 9.81
    dhat = 1e-3
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(weight / 4, dhat), 1e5, 0.02))
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(5e4, 0.3))
    kin = np.arange(8, 12)
    frames = np.repeat(ground[None], 61, axis=0)
    tr = simulate(psi, m, X, kin, frames, DynamicsSettings(dt=0.02, gravity=G), contact)
    x = tr.positions[-1]
    f_contact = contact.barrier.forces(x.ravel())[:8, 2].sum()
    assert f_contact == pytest.approx(weight, rel=0.02)
    # at rest vertically; frictionless, so an in-plane drift/spin picked up at impact may remain
    assert np.abs(tr.velocities[-1, :8, 2]).max() < 1e-3
    assert x[:8, 2].min() > 0 and tr.stat("max_penetration").max() == 0.0
    assert tr.stat("contact_pairs")[-1] >= 4
    assert x[:8, 2].min() < dhat                       # it did come down onto the plane


def _two_blocks(overlap):
    """Left block (0.06 cube) with its right face `overlap` inside a right block (0.1 cube)."""
    Xa, Ta, Fa = _block(np.array([-0.06 + overlap, 0.02, 0.02]), 0.06)
    Xb, Tb, Fb = _block(np.zeros(3), 0.1)
    X = np.vstack([Xa, Xb])
    T = np.vstack([Ta, Tb + 8])
    F = np.vstack([Fa, Fb + 8])
    S = ContactSurface(F, [(np.arange(len(Fa)), np.arange(len(Fa), len(F)))])
    return X, T, S


def test_two_parts_pushed_together_do_not_interpenetrate():
    X, T, S = _two_blocks(-0.004)                      # 4 mm apart
    dhat = 5e-4
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(5.0, dhat), 1e5, 0.02))
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(5e4, 0.3))
    m = lumped_mass(X, T, 1000.0)
    left = np.flatnonzero(X[:8, 0] < -0.05)            # left face of the left block: pushed +x
    right = 8 + np.flatnonzero(X[8:, 0] > 0.09)        # right face of the right block: fixed
    kin = np.r_[left, right]
    push = np.linspace(0, 0.02, 16)                    # 2 cm: 4 mm gap then 16 mm of squeeze
    frames = np.repeat(X[kin][None], len(push), axis=0)
    frames[:, : len(left), 0] += push[:, None]
    tr = simulate(psi, m, X, kin, frames, DynamicsSettings(dt=1 / 30), contact, mean_edge=0.06)
    assert tr.stat("contact_pairs")[-1] >= 4           # really pressed together
    assert tr.stat("max_penetration").max() <= 1e-6    # stated tolerance: 1 um (1.7e-5 edge lengths)
    for x in tr.positions:
        assert np.sqrt(S.candidates(x, dhat).s.min(initial=np.inf)) > 0


def test_interpenetrating_start_is_resolved_and_stays_resolved():
    X, T, S = _two_blocks(0.01)                        # 1 cm deep overlap
    dhat = 5e-4
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(5.0, dhat), 1e5, 0.03))
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(5e4, 0.3))
    m = lumped_mass(X, T, 1000.0)
    kin = np.r_[np.flatnonzero(X[:8, 0] < -0.04), 8 + np.flatnonzero(X[8:, 0] > 0.09)]
    frames = np.repeat(X[kin][None], 20, axis=0)
    tr = simulate(psi, m, X, kin, frames, DynamicsSettings(dt=1 / 30), contact)
    depth = tr.stat("max_penetration")
    assert depth[0] == pytest.approx(0.01, rel=1e-6)
    resolved = np.flatnonzero(depth == 0)
    assert resolved.size and np.all(depth[resolved[0]:] == 0)
    assert resolved[0] <= 10


def test_inertia_triad_and_lumped_mass():
    X, T, _ = _block(np.zeros(3), 0.1)
    m = lumped_mass(X, T, 1000.0)
    assert m.sum() == pytest.approx(1.0)
    xt = np.random.default_rng(0).normal(size=24)
    I = Inertia(m, xt, 0.01)
    x = xt + 0.01
    g = I.gradient(x)
    assert np.linalg.norm(g) > 1e-8
    d = np.random.default_rng(1).normal(size=24)
    assert (I.energy(x + 1e-6 * d) - I.energy(x - 1e-6 * d)) / 2e-6 == pytest.approx(g @ d, rel=1e-6)
    np.testing.assert_allclose(I.hessian(x) @ d, np.repeat(m, 3) * d / 1e-4)


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan"), float("inf")])
def test_bad_time_step_is_an_error(dt):
    with pytest.raises(ValueError, match="time step|dt"):
        DynamicsSettings(dt=dt)
    with pytest.raises(ValueError, match="time step"):
        Inertia(np.ones(1), np.zeros(3), dt)


@pytest.mark.parametrize("rho", [0.0, -1000.0, float("nan")])
def test_bad_density_is_an_error(rho):
    X, T, _ = _block(np.zeros(3), 0.1)
    with pytest.raises(ValueError, match="density"):
        lumped_mass(X, T, rho)


def test_motion_that_jumps_too_far_is_reported_with_its_frame():
    X, T, _ = _block(np.zeros(3), 0.1)
    psi = Elastic(X, T, NeoHookean.from_youngs(5e4, 0.3))   # plain NH: an inverted start has no energy
    m = lumped_mass(X, T, 1000.0)
    kin = np.arange(8)[X[:, 2] > 0.05]                 # top face is kinematic
    frames = np.repeat(X[kin][None], 5, axis=0)
    frames[3:, :, 2] -= 1.0                            # frame 3 jumps 1 m down through the fixed...
    kin = np.r_[kin, np.arange(8)[X[:, 2] < 0.05]]     # ...bottom face
    frames = np.concatenate([frames, np.repeat(X[X[:, 2] < 0.05][None], 5, axis=0)], axis=1)
    settings = DynamicsSettings(dt=0.01, max_substeps=4, newton=NewtonSettings(max_iters=8))
    with pytest.raises(MotionError, match="frame 3") as e:
        simulate(psi, m, X, kin, frames, settings)
    assert e.value.frame == 3


def _cantilever_swing(tol, frames=31, tip_speed=1e-4):
    """Issue 17 item 3: 10x2x2-cell cantilever (1 x 0.2 x 0.2 m) clamped at x = 0, its free
    end moving at tip_speed, no gravity; the backward-Euler Trajectory at 30 fps."""
    mesh = box_mesh((10, 2, 2), (1.0, 0.2, 0.2))
    X, T = mesh.X, mesh.T
    internal = Elastic(X, T, InvertibleNeoHookean.from_youngs(3e4, 0.45))
    clamp = np.flatnonzero(X[:, 0] == 0.0)
    v0 = np.zeros_like(X)
    v0[X[:, 0] == 1.0, 1] = tip_speed
    settings = DynamicsSettings(dt=1 / 30, gravity=(0.0, 0.0, 0.0),
                                newton=NewtonSettings(tol=tol, max_iters=50))
    return simulate(internal, lumped_mass(X, T, 1000.0), X, clamp,
                    np.repeat(X[clamp][None], frames, axis=0), settings, v0=v0)


def test_round_off_does_not_split_frames_or_change_the_small_strain_trajectory():
    runs = {tol: _cantilever_swing(tol) for tol in (1e-9, 1e-12, 1e-13)}
    for tol, traj in runs.items():
        assert (traj.stat("substeps")[1:] == 1).all(), (tol, traj.stat("substeps"))
    ref = runs[1e-13].positions
    travel = np.abs(ref - ref[0]).max()
    assert travel > 1e-6                                  # it swings, at small strain
    # tight tolerances agree on one trajectory (no frame split at 1e-12 or 1e-13);
    # a looser one differs by its residual, not by a different sub-stepping
    assert np.abs(runs[1e-12].positions - ref).max() <= 1e-8 * travel
    assert np.abs(runs[1e-9].positions - ref).max() <= 1e-5 * travel


def test_a_tolerance_below_round_off_is_named_not_sub_stepped():
    with pytest.raises(MotionError, match="below this problem's precision"):
        _cantilever_swing(1e-15, frames=3)


def _pushed_blocks(frames=16):
    """Two blocks 4 mm apart, the left one pushed 2 cm into the right one (the kinematic left face
    and the whole left block's guide motion move alike)."""
    X, T, S = _two_blocks(-0.004)
    dhat = 5e-4
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(5.0, dhat), 1e5, 0.02))
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(5e4, 0.3))
    m = lumped_mass(X, T, 1000.0)
    left = np.flatnonzero(X[:8, 0] < -0.05)
    right = 8 + np.flatnonzero(X[8:, 0] > 0.09)
    kin = np.r_[left, right]
    push = 0.02 * (np.linspace(0, 1, frames) ** 2)       # accelerating: the predictors differ
    guide = np.repeat(X[None], frames, axis=0)
    guide[:, :8, 0] += push[:, None]
    return psi, m, X, kin, guide[:, kin], contact, guide


def test_fast_preset_reaches_the_main_solution_with_contact_in_fewer_iterations():
    """The 'fast' preset changes the warm start and the linear algebra, not the step's solution:
    the same trajectory to the Newton tolerance, no penetration, and fewer Newton iterations."""
    psi, m, X, kin, frames, contact, guide = _pushed_blocks()
    main = simulate(psi, m, X, kin, frames, DynamicsSettings.preset("main", 1 / 30), contact, mean_edge=0.06)
    fast = simulate(psi, m, X, kin, frames, DynamicsSettings.preset("fast", 1 / 30), contact, mean_edge=0.06,
                    guess_frames=guide)
    assert fast.stat("contact_pairs")[-1] >= 4 and fast.stat("max_penetration").max() <= 1e-6
    # 1e-4 of the 2 cm push; it does not shrink below ~0.5 um with the tolerance: where contact
    # starts, the two starts reach minima of the (non-convex) contact step that far apart
    assert np.abs(fast.positions - main.positions).max() <= 2e-6
    assert np.abs(fast.positions - X).max() > 0.01                     # and the motion is not trivial
    assert fast.stat("newton_iterations").sum() < main.stat("newton_iterations").sum()
    for x in fast.positions:
        assert np.sqrt(contact.surface.candidates(x, contact.settings.dhat).s.min(initial=np.inf)) > 0


def test_guided_predictor_carries_the_velocity_relative_to_the_guide():
    from fem.dynamics.simulate import _guess_shift
    rng = np.random.default_rng(0)
    guide = rng.standard_normal((4, 5, 3))
    v = rng.standard_normal(15)
    s = DynamicsSettings(dt=0.1, predictor="guided")
    step = (guide[2] - guide[1]) / 2
    # first sub-step of frame 2: the guide's velocity over frame 1
    want = step + 0.05 * (v.reshape(5, 3) - (guide[1] - guide[0]) / 0.1)
    assert np.allclose(_guess_shift(s, guide, None, 2, 1, 2, v), want.ravel())
    # a later sub-step: the guide's velocity within the frame
    want = step + 0.05 * (v.reshape(5, 3) - (guide[2] - guide[1]) / 0.1)
    assert np.allclose(_guess_shift(s, guide, None, 2, 2, 2, v), want.ravel())
    # frame 1: the given velocity before the motion, or the guide's step alone
    v0 = rng.standard_normal((5, 3))
    assert np.allclose(_guess_shift(s, guide, v0, 1, 1, 1, v), (guide[1] - guide[0] + 0.1 * (v.reshape(5, 3) - v0)).ravel())
    assert np.allclose(_guess_shift(s, guide, None, 1, 1, 1, v), (guide[1] - guide[0]).ravel())
    assert np.allclose(_guess_shift(DynamicsSettings(dt=0.1), guide, None, 2, 1, 1, v), (guide[2] - guide[1]).ravel())
    assert _guess_shift(s, None, None, 2, 1, 1, v) is None
    with pytest.raises(ValueError, match="predictor"):
        DynamicsSettings(dt=0.1, predictor="skin")
    with pytest.raises(ValueError, match="preset"):
        DynamicsSettings.preset("fastest", 0.1)


def _bone_kicks_flesh():
    """A kinematic block (the bone) 1 mm below a free block at rest (the flesh), lifted 3 cm a
    frame; the guide motion lifts both."""
    Xa, Ta, Fa = _block(np.array([0.0, 0.0, -0.1]), 0.1)
    Xb, Tb, Fb = _block(np.array([0.02, 0.02, 0.001]), 0.06)
    X, T, F = np.vstack([Xa, Xb]), np.vstack([Ta, Tb + 8]), np.vstack([Fa, Fb + 8])
    S = ContactSurface(F, None, rest=X)                  # the whole surface
    dhat = 2e-4
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(5.0, dhat), 1e5, 0.02))
    guide = np.repeat(X[None], 3, axis=0)
    guide[:, :, 2] += np.array([0.0, 0.03, 0.06])[:, None]
    return (Elastic(X, T, InvertibleNeoHookean.from_youngs(5e4, 0.3)), lumped_mass(X, T, 1000.0), X,
            np.arange(8), guide, contact)


def test_a_start_along_the_guide_path_saves_the_sub_steps_of_a_colliding_kinematic_move():
    """Lifting the bone alone would drive it through the flesh at rest above it; moving the whole
    mesh along the guide is collision-free, so the frame needs no split, and never penetrates.
    Named pairs keep the kinematic-move start (an open patch can be passed round its rim)."""
    psi, m, X, kin, guide, contact = _bone_kicks_flesh()
    runs = {paths: simulate(psi, m, X, kin, guide[:, kin], DynamicsSettings.preset("fast", 1 / 30, guess_paths=paths),
                            contact, guess_frames=guide) for paths in (False, True)}
    assert runs[False].stat("substeps")[1] >= 2
    assert runs[True].stat("substeps")[1] == 1
    for tr in runs.values():
        assert tr.stat("max_penetration").max() == 0.0
        for x in tr.positions:
            assert np.sqrt(contact.surface.candidates(x, contact.settings.dhat).s.min(initial=np.inf)) > 0
        assert tr.positions[-1][8:, 2].min() > 0.06          # the flesh was carried up, not left behind
    assert DynamicsSettings.preset("fast", 1 / 30).guess_paths and not DynamicsSettings.preset("main", 1 / 30).guess_paths
    named = SelfContact(ContactSurface(contact.surface.F, [(np.arange(12), np.arange(12, 24))]), contact.settings)
    tr = simulate(psi, m, X, kin, guide[:, kin], DynamicsSettings.preset("fast", 1 / 30), named, guess_frames=guide)
    assert tr.stat("substeps")[1] >= 2 and tr.stat("max_penetration").max() == 0.0


def test_a_warm_start_path_is_clamped_round_by_round_and_never_at_a_kinematic_vertex(monkeypatch):
    """A free triangle falls onto a still one below its corner, a free vertex above the falling
    triangle falls with it: clamping the triangle makes that vertex cross it, which only the
    next round sees. A kinematic vertex is never clamped: then no path is clear."""
    import fem.dynamics.step as step
    X = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.0, 0.1, 0.0],        # still obstacle
                  [0.0, 0.0, 0.01], [1.0, 0.0, 0.01], [0.0, 1.0, 0.01],        # falling triangle
                  [0.15, 0.05, 0.02], [0.15, 3.0, 0.02], [3.0, 0.05, 0.02]])   # a vertex above it
    S = ContactSurface(np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]]), None, rest=X)
    dhat = 1e-3
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(1.0, dhat), 1e3, 0.01))
    dx = np.zeros_like(X)
    dx[3:, 2] = -0.05
    free = np.zeros(len(X), bool)
    assert S.max_step(X, dx) < 1
    rounds = {}
    for r in (2, 3):
        monkeypatch.setattr(step, "CLAMP_ROUNDS", r)
        rounds[r] = step._clamped_path(contact, X, dx, free)
    assert rounds[2] is None                       # a single clamp leaves the vertex crossing
    path = rounds[3]
    assert S.max_step(X, path) >= 1.0 and np.all(path[:, 2] <= 0) and np.all(path[:, 2] >= dx[:, 2])
    assert path[6, 2] < path[3, 2] < 0             # both clamped, the vertex above kept above
    kinematic = free.copy()
    kinematic[6:] = True
    monkeypatch.setattr(step, "CLAMP_ROUNDS", 5)
    assert step._clamped_path(contact, X, dx, kinematic) is None
