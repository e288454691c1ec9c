"""Self-contact of the whole surface with edge-edge pairs: barrier derivatives (IPC Toolkit
agreement, finite differences), EE-only crossings, a fork whose prongs are pressed together."""
import numpy as np
import pytest

from fem.contact import BarrierContact, ContactSettings, ContactSurface, SelfContact, solve_with_contact
from fem.contact.ccd import additive_ccd
from fem.edge_distance import EA_EB, edge_edge_distance_type
from fem.materials import InvertibleNeoHookean
from fem.newton import NewtonSettings, newton
from fem.potentials import Elastic, PinSprings, Sum
from fem.problem import grid_tets
from tetmesh.mesh import boundary_faces
from test_contact import assert_fd_derivatives

DHAT = 0.05


def _crossing_triangles(dist, angle=np.pi / 2, slide=(0.0, 0.0), seed=0):
    """Two triangles whose edges (0, 1) and (3, 4) cross like an X at distance `dist`, the second
    turned by `angle` about z and slid by ``slide`` = (past the crossing along its own edge: a
    point-edge region, along the first edge: then past its end, point-point); their third
    corners far from the other triangle. Randomly rotated."""
    A = np.array([[-1.0, 0, 0], [1, 0, 0], [0, -0.3, -1]])
    c, s = np.cos(angle), np.sin(angle)
    B = np.array([[-1.0, 0, 0], [1, 0, 0], [0, 0.3, 1]]) @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    B = B + [0, 0, dist]
    if slide[0]:
        B = B + (1 + slide[0]) * (B[1] - B[0]) / 2 + [slide[1], 0, 0]
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return np.vstack([A, B]) @ q.T, np.array([[0, 1, 2], [3, 5, 4]])


@pytest.mark.parametrize("frac", [0.9, 0.5, 1e-2])
@pytest.mark.parametrize("angle, slide, kind", [(np.pi / 2, (0, 0), 8), (0.4, (0, 0), 8), (0.01, (0, 0), None),
                                                (np.pi / 2, (0.3, 0), 4), (0.7, (0.1, 1.0), 2)])
def test_edge_edge_barrier_derivatives_match_finite_differences(frac, angle, slide, kind):
    """Every EE region (interior, point-edge, point-point; near-parallel: mollified), with the
    point-triangle pairs that come with them."""
    d = frac * DHAT
    X, F = _crossing_triangles(d, angle, (slide[0] * d, slide[1] * (1 + slide[0] * d)))
    rest, _ = _crossing_triangles(d, np.pi / 2)          # rest edges: mollifier off unless near-parallel now
    S = ContactSurface(F, None, rest=rest)
    B = BarrierContact(S, DHAT, 1e4, project=False)
    x = X.ravel()
    st = B.stats(x)
    assert st.ee_pairs >= 1
    e = S.edge_candidates(X, DHAT)
    if kind is not None:
        assert kind in e.kind                           # the region this case is for
    if angle > 0.3 and not slide[0]:
        assert st.ee_pairs == 1 and st.pairs == 1                      # the edge pair only
    assert_fd_derivatives(B, x, B.gradient(x), B.hessian(x).toarray(), 1e-5 * frac * DHAT)
    Hp = BarrierContact(S, DHAT, 1e4).hessian(x).toarray()
    np.testing.assert_allclose(Hp, Hp.T, atol=1e-9 * np.abs(Hp).max())
    assert np.linalg.eigvalsh(Hp).min() > -1e-9 * np.abs(Hp).max()


@pytest.mark.parametrize("angle", [np.pi / 2, 0.3, 0.1])
def test_edge_edge_barrier_matches_ipc_toolkit(angle):
    """One interior edge-edge pair: the same energy, gradient and Hessian as ipctk's
    BarrierPotential. The rest shape is 3x larger, so the mollifier is on below ~0.28 rad."""
    import ipctk
    X, F = _crossing_triangles(0.4 * DHAT, angle)
    rest = 3.0 * X
    q = X[[0, 1, 3, 4]]
    assert edge_edge_distance_type(*q[:, None])[0] == EA_EB
    S = ContactSurface(F, None, rest=rest)
    mine = BarrierContact(S, DHAT, 1e3, project=False)
    mesh = ipctk.CollisionMesh(rest, ipctk.edges(F.astype(np.int32)), F.astype(np.int32))
    col = ipctk.NormalCollisions()
    col.build(mesh, X, DHAT)
    assert len(col) == 1 and len(col.ee_collisions) == 1
    ref = ipctk.BarrierPotential(DHAT, 1e3)
    x = X.ravel()
    assert mine.energy(x) == pytest.approx(ref(col, mesh, X), rel=1e-10)
    np.testing.assert_allclose(mine.gradient(x), ref.gradient(col, mesh, X), rtol=1e-9, atol=1e-12)
    H_ref = ref.hessian(col, mesh, X, project_hessian_to_psd=ipctk.PSDProjectionMethod.NONE).toarray()
    np.testing.assert_allclose(mine.hessian(x).toarray(), H_ref, rtol=1e-8, atol=1e-8 * np.abs(H_ref).max())


def test_edge_edge_energy_is_the_mollified_barrier_fading_as_the_edges_turn_parallel():
    """E(angle) = m(|e_a x e_b|^2) b(d^2) with m from ipctk; rest 3x larger (mollifier on below
    ~0.28 rad); down to 0.06 rad no corner comes within d_hat, so the edge pair is alone."""
    import ipctk
    rest, F = _crossing_triangles(0.5 * DHAT)
    rest = 3.0 * rest
    S = ContactSurface(F, None, rest=rest)
    B = BarrierContact(S, DHAT, 1e3)
    full = B.energy(_crossing_triangles(0.5 * DHAT)[0].ravel())
    es = []
    for a in (0.4, 0.25, 0.1, 0.06):
        X = _crossing_triangles(0.5 * DHAT, a)[0]
        eps = ipctk.edge_edge_mollifier_threshold(*rest[[0, 1, 3, 4]])
        assert B.stats(X.ravel()).pairs == 1
        es.append(B.energy(X.ravel()))
        assert es[-1] == pytest.approx(full * ipctk.edge_edge_mollifier(*X[[0, 1, 3, 4]], eps), rel=1e-10)
    assert es[0] == pytest.approx(full, rel=1e-12) and full > es[1] > es[2] > es[3] > 0


def test_edge_edge_ccd_stops_crossing_edges():
    x = np.array([[[-1.0, 0, 0], [1, 0, 0], [0, -1, 0.1], [0, 1, 0.1]]])
    dx = np.zeros_like(x)
    dx[0, 2:, 2] = -0.4                                                 # meet at t = 0.25
    t = additive_ccd(x, dx, kind="ee")
    assert 0.2 <= t < 0.25
    assert additive_ccd(x, -dx, kind="ee") == 1.0                       # moving apart: full step


def _two_sticks(gap):
    """Two thin tets crossing like an X: stick A's top edge along x at z = 0, stick B's bottom edge
    along y at z = gap. Their corners are far from the other stick's faces."""
    A = np.array([[-1.0, 0, 0], [1, 0, 0], [0, -1, -0.2], [0, 1, -0.2]])
    B = np.array([[0.0, -1, 0], [0, 1, 0], [-1, 0, 0.2], [1, 0, 0.2]]) + [0, 0, gap]
    X = np.vstack([A, B])
    T = np.array([[0, 1, 2, 3], [4, 5, 6, 7]])
    T[np.linalg.det(X[T[:, 1:]] - X[T[:, :1]]) < 0] = T[np.linalg.det(X[T[:, 1:]] - X[T[:, :1]]) < 0][:, [0, 2, 1, 3]]
    return X, T, boundary_faces(T)


@pytest.mark.parametrize("broad_phase", ["kdtree", "ipctk", "named"])
@pytest.mark.parametrize("edge_edge", [False, True])
def test_crossing_edges_pass_through_with_point_triangle_only_and_stop_with_edge_edge(edge_edge, broad_phase):
    """Whole surface (either broad phase) or the two sticks as named groups with edge_edge on."""
    X, T, F = _two_sticks(0.05)
    dhat = 0.02
    springs = PinSprings(np.arange(4, 8), X[4:] - [0, 0, 0.15], 100.0, 8)   # pulls B 0.1 through A
    fixed = np.zeros(24, bool)
    fixed[:12] = True
    if broad_phase == "named":
        a = np.all(F < 4, axis=1)
        S = ContactSurface(F, [(np.flatnonzero(a), np.flatnonzero(~a))], rest=X, edge_edge=edge_edge)
    else:
        S = ContactSurface(F, None, rest=X, edge_edge=edge_edge, broad_phase=broad_phase)
    B = BarrierContact(S, dhat, 1e3)
    r = newton(Sum([springs, B]), X.ravel(), fixed, NewtonSettings(tol=1e-8, max_iters=100, check_rigid_modes=False))
    x = r.x.reshape(-1, 3)
    assert r.stats.converged
    pt = S.candidates(x, 0.09)                                          # no corner ever near a face
    assert len(pt.s) == 0
    if edge_edge:
        st = B.stats(r.x)
        assert st.ee_pairs == 1 and 0 < st.min_distance < dhat
        assert x[4, 2] > 0 and len(S.intersections(x)) == 0             # B's edge stays above A's
    else:
        assert x[4, 2] == pytest.approx(-0.1)                           # straight through
        assert len(S.intersections(x)) > 0


def _fork(cells=(5, 2, 6), h=0.1):
    """A tuning fork: a box of hex cells with the middle column above the base removed, so two
    prongs face each other across a one-cell slot. Nodes compacted, surface from the tets."""
    X, T = grid_tets([h * np.arange(c + 1) for c in cells])
    centre = X[T].mean(axis=1)
    slot = (np.abs(centre[:, 0] - 0.5 * cells[0] * h) < 0.5 * h) & (centre[:, 2] > h)
    T = T[~slot]
    used, T = np.unique(T, return_inverse=True)
    return X[used], T.reshape(-1, 4), boundary_faces(T.reshape(-1, 4))


def test_broad_phases_find_the_same_pairs_and_steps():
    X, T, F = _fork()
    rng = np.random.default_rng(2)
    x = X + rng.normal(scale=0.01, size=X.shape)
    dx = rng.normal(scale=0.05, size=X.shape)
    kd, ipc = (ContactSurface(F, None, rest=X, rest_gap=1e-3, broad_phase=b) for b in ("kdtree", "ipctk"))
    for r in (1e-3, 0.07, 0.12):
        a, b = kd.candidates(x, r), ipc.candidates(x, r)
        assert len(a.v) > 10 or r < 0.01
        assert set(zip(a.v, a.f)) == set(zip(b.v, b.f))
        a, b = kd.edge_candidates(x, r), ipc.edge_candidates(x, r)
        assert set(map(tuple, a.e)) == set(map(tuple, b.e))
    # the k-d tree's spheres hold more swept pairs than ipctk's boxes; additive CCD also stops
    # pairs that only come close, so its steps are at most ipctk's (both never collide)
    assert kd.max_step(x, dx) <= ipc.max_step(x, dx) < 1.0
    assert np.all(kd.vertex_steps(x, dx) <= ipc.vertex_steps(x, dx))


@pytest.mark.parametrize("mode", ["none", "kdtree", "ipctk"])
def test_fork_prongs_pressed_together_do_not_pass_through_each_other(mode):
    """Springs pull each prong tip 0.08 across the 0.1 slot: without contact the prongs cross;
    whole-surface contact (no named pairs: the slot faces are one surface) stops them apart."""
    X, T, F = _fork()
    h = 0.1
    top = np.flatnonzero(X[:, 2] > X[:, 2].max() - 1e-9)
    inward = np.where(X[top, 0] < X[:, 0].mean(), 1.0, -1.0)
    targets = X[top] + 0.08 * np.column_stack([inward, 0 * inward, 0 * inward])
    E = 1e4
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(E, 0.3))
    pot = Sum([psi, PinSprings(top, targets, 50 * E * h, len(X))])
    fixed = np.repeat(X[:, 2] < 1e-9, 3)
    S = ContactSurface(F, None, rest=X, rest_gap=0.01 * h, broad_phase="kdtree" if mode == "none" else mode)
    settings = NewtonSettings(tol=1e-6, max_iters=200)
    if mode == "none":
        r = newton(pot, X.ravel(), fixed, settings)
        assert len(S.intersections(r.x.reshape(-1, 3))) > 0              # the load really crosses them
        return
    dhat = 0.01 * h
    from fem.contact import barrier_stiffness
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(E * h * h, dhat), E * h, 3 * h))
    r, st = solve_with_contact(pot, X.ravel(), contact, fixed, settings)
    x = r.x.reshape(-1, 3)
    assert r.stats.converged
    assert len(S.intersections(x)) == 0
    assert st.pairs >= 4 and st.ee_pairs >= 1 and 0 < st.min_distance < dhat   # pressed together
    assert st.penetrating == 0


@pytest.mark.parametrize("with_contact", [False, True])
def test_fork_squeezed_in_backward_euler_keeps_its_prongs_apart(with_contact):
    """The prong tips' outer edges are driven 0.08 inward each over 12 frames (the slot is 0.1):
    without contact the tips cross; with whole-surface contact no frame intersects."""
    from fem.contact import barrier_stiffness
    from fem.dynamics import DynamicsSettings, lumped_mass, simulate
    X, T, F = _fork()
    h, E = 0.1, 1e4
    base = np.flatnonzero(X[:, 2] < 1e-9)
    tip = np.flatnonzero((X[:, 2] > X[:, 2].max() - 1e-9) & ((X[:, 0] < 1e-9) | (X[:, 0] > X[:, 0].max() - 1e-9)))
    kin = np.r_[base, tip]
    ramp = np.linspace(0, 0.08, 13)
    frames = np.repeat(X[kin][None], len(ramp), axis=0)
    frames[:, len(base):, 0] += ramp[:, None] * np.where(X[tip, 0] < 0.25, 1.0, -1.0)
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(E, 0.3))
    S = ContactSurface(F, None, rest=X, rest_gap=0.05 * h)
    dhat = 0.01 * h
    settings = ContactSettings(dhat, barrier_stiffness(E * h * h, dhat), E * h, 3 * h)
    contact = SelfContact(S, settings) if with_contact else None
    tr = simulate(psi, lumped_mass(X, T, 1000.0), X, kin, frames, DynamicsSettings(dt=1 / 30),
                  contact, mean_edge=h)
    crossings = [len(S.intersections(x)) for x in tr.positions]
    if not with_contact:
        assert crossings[-1] > 0
        return
    assert max(crossings) == 0
    assert tr.stat("contact_pairs")[-1] >= 4 and tr.stat("contact_ee_pairs")[-1] >= 1


def test_a_start_with_only_edges_crossed_is_named_in_an_error_not_simulated_through():
    """The sticks crossed (no vertex inside anything, so no penalty pair): an error, not a solve."""
    from fem.contact import PenetrationError
    X, T, F = _two_sticks(0.05)
    start = X.copy()
    start[4:, 2] -= 0.15                                               # B's edge 0.1 below A's
    S = ContactSurface(F, None, rest=X)
    assert len(S.intersections(start)) > 0 and len(S.penetration(start, 0.3)[0]) == 0
    springs = PinSprings(np.arange(4, 8), start[4:], 100.0, 8)
    contact = SelfContact(S, ContactSettings(0.02, 1e3, 1e3, 0.3))
    fixed = np.zeros(24, bool)
    fixed[:12] = True
    with pytest.raises(PenetrationError, match="intersects itself"):
        solve_with_contact(springs, start.ravel(), contact, fixed, NewtonSettings(check_rigid_modes=False))


@pytest.mark.parametrize("pull", [0.02, 0.06])
def test_fork_started_with_crossed_prongs_is_separated_or_named_in_an_error(pull):
    """Prongs crossed by 0.06 at the start, pins then pulling each tip `pull` inward: at 0.02 the
    penalty phase (no CCD, as the pipeline runs it) separates them and the barrier takes over;
    at 0.06 (0.02 of overlap wanted) it cannot and says so. Never a solve through."""
    from fem.contact import PenetrationError, barrier_stiffness
    X, T, F = _fork()
    h, E = 0.1, 1e4
    top = np.flatnonzero(X[:, 2] > X[:, 2].max() - 1e-9)
    inward = np.where(X[top, 0] < X[:, 0].mean(), 1.0, -1.0)[:, None] * [1.0, 0.0, 0.0]
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(E, 0.3))
    fixed = np.repeat(X[:, 2] < 1e-9, 3)
    crossed = newton(Sum([psi, PinSprings(top, X[top] + 0.08 * inward, 50 * E * h, len(X))]), X.ravel(), fixed,
                     NewtonSettings(tol=1e-6, max_iters=200)).x
    S = ContactSurface(F, None, rest=X, rest_gap=0.05 * h)
    assert len(S.intersections(crossed.reshape(-1, 3))) > 0 and len(S.penetration(crossed.reshape(-1, 3), 3 * h)[0]) > 0
    dhat = 0.01 * h
    contact = SelfContact(S, ContactSettings(dhat, barrier_stiffness(E * h * h, dhat), E * h, 3 * h, penalty_ccd=False))
    pot = Sum([psi, PinSprings(top, X[top] + pull * inward, 50 * E * h, len(X))])
    if pull > 0.05:
        with pytest.raises(PenetrationError, match="interpenetrate|intersects itself"):
            solve_with_contact(pot, crossed, contact, fixed, NewtonSettings(tol=1e-6, max_iters=200))
        return
    r, st = solve_with_contact(pot, crossed, contact, fixed, NewtonSettings(tol=1e-6, max_iters=200))
    assert r.stats.converged and st.penetrating == 0
    assert len(S.intersections(r.x.reshape(-1, 3))) == 0


def test_whole_surface_pickles_with_its_ipctk_broad_phase():
    """Dask ships potentials to workers: the ipctk broad phase is rebuilt on unpickling."""
    import pickle
    X, T, F = _fork()
    S = ContactSurface(F, None, rest=X, rest_gap=1e-3, broad_phase="ipctk")
    S2 = pickle.loads(pickle.dumps(S))
    x = X + np.random.default_rng(0).normal(scale=0.01, size=X.shape)
    assert len(S.edge_candidates(x, 0.07).e) > 10
    np.testing.assert_array_equal(S.edge_candidates(x, 0.07).e, S2.edge_candidates(x, 0.07).e)


def test_rest_gap_excludes_creased_neighbours_but_keeps_far_pairs_close_at_rest():
    """Two triangles sharing an edge, folded to 0.01 at rest (a crease: 2-ring neighbours), and a
    separate triangle 0.02 above them (far on the surface). With rest_gap = d_hat the crease
    pairs never count, the far pair stays contact; without, the crease is in the barrier at rest."""
    X = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, 1, 0.01],
                  [0.3, 0.3, 0.02], [0.6, 0.3, 0.02], [0.45, 0.6, 0.02]], float)
    F = np.array([[0, 1, 2], [0, 1, 3], [4, 5, 6]])
    bare = ContactSurface(F, None, rest=X)
    gapped = ContactSurface(F, None, rest=X, rest_gap=DHAT)
    assert gapped.rest_exclusions()[0] >= 1 and bare.rest_exclusions() == (0, 0)
    crease = lambda c: {tuple(p) for p in c.nodes[:, :1]} & {(2,), (3,)}
    assert crease(bare.candidates(X, DHAT)) and not crease(gapped.candidates(X, DHAT))
    far = gapped.candidates(X, DHAT)
    assert len(far.v) > 0 and np.all((far.v >= 4) | (far.f == 2))          # only the separate triangle's pairs
    assert 0.01 < np.sqrt(far.s).min() <= 0.02 + 1e-12                           # above both folded triangles
    assert BarrierContact(gapped, DHAT, 1e3).energy(X.ravel()) > 0             # the far pair: contact at rest


def test_whole_surface_of_a_box_bar_is_barrier_free_and_not_inside_at_rest():
    from fem.problem import box_mesh
    m = box_mesh((8, 2, 2), (0.8, 0.2, 0.2))
    S = ContactSurface(m.F, None, rest=m.X, rest_gap=0.01)
    B = BarrierContact(S, 0.01, 1e3)
    st = B.stats(m.X.ravel(), depth=0.3)
    assert B.energy(m.X.ravel()) == 0.0 and st.pairs == 0 and st.penetrating == 0
    assert S.rest_exclusions() == (0, 0) and len(S.intersections(m.X)) == 0
