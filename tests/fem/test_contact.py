"""Self-contact: barrier derivatives, IPC Toolkit agreement, CCD, penetration detection and resolution."""
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem.contact import (BarrierContact, ContactRegionError, ContactSurface, PenetrationPenalty,
                         additive_ccd)
from fem.problem import box_mesh

TRI = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# (foot point on TRI, direction inside that feature's Voronoi region), per region code
REGIONS = {0: ([0, 0, 0], [-0.6, -0.4, 0.7]), 1: ([1, 0, 0], [0.7, -0.2, 0.5]), 2: ([0, 1, 0], [-0.2, 0.7, 0.5]),
           3: ([0.5, 0, 0], [0, -0.6, 0.5]), 4: ([0.5, 0.5, 0], [0.5, 0.5, 0.4]), 5: ([0, 0.5, 0], [-0.6, 0, 0.5]),
           6: ([0.25, 0.3, 0], [0, 0, 1])}
DHAT = 0.05


def _pair_scene(region, dist, seed=0):
    """Triangle B = TRI and triangle A whose tip is `dist` from B in `region`; randomly rotated."""
    foot, d = (np.array(v, float) for v in REGIONS[region])
    p = foot + dist * d / np.linalg.norm(d)
    A = np.array([p, p + [0.2, 0.0, 1.0], p + [0.0, 0.2, 1.0]])
    q, _ = np.linalg.qr(np.random.default_rng(seed + region).normal(size=(3, 3)))
    X = np.vstack([TRI, A]) @ q.T
    F = np.array([[0, 1, 2], [3, 4, 5]])
    return X, ContactSurface(F, [(np.array([1]), np.array([0]))])


def _cube(origin, size):
    """(8, 3) corners (x fastest: the bottom four first) and (12, 3) outward triangles of a cube."""
    m = box_mesh((1, 1, 1), (size, size, size), origin, x_fastest=True)
    return m.X, m.F


def _two_cubes(gap):
    """Unit cube and a 0.5 cube above it with its bottom `gap` over the top (negative = inside)."""
    V1, F1 = _cube(np.zeros(3), 1.0)
    V2, F2 = _cube(np.array([0.2, 0.3, 1.0 + gap]), 0.5)
    F = np.vstack([F1, F2 + 8])
    return np.vstack([V1, V2]), ContactSurface(F, [(np.arange(12), np.arange(12, 24))])


@pytest.mark.parametrize("region", range(7))
@pytest.mark.parametrize("frac", [0.9, 0.5, 1e-3])
def test_barrier_derivatives_match_finite_differences(region, frac):
    X, S = _pair_scene(region, frac * DHAT)
    B = BarrierContact(S, DHAT, 1e4, project=False)
    x = X.ravel()
    g = B.gradient(x)
    H = B.hessian(x).toarray()
    assert B.stats(x).pairs >= 1
    assert_fd_derivatives(B, x, g, H, 1e-5 * frac * DHAT)


def assert_fd_derivatives(B, x, g, H, eps):
    """A potential's gradient g and Hessian H at x match central differences of its energy and gradient."""
    assert np.linalg.norm(g) > 1e-8 and np.linalg.norm(H) > 1e-8
    fd_g = np.array([(B.energy(x + eps * e) - B.energy(x - eps * e)) / (2 * eps) for e in np.eye(len(x))])
    fd_H = np.array([(B.gradient(x + eps * e) - B.gradient(x - eps * e)) / (2 * eps) for e in np.eye(len(x))])
    np.testing.assert_allclose(g, fd_g, rtol=1e-5, atol=1e-6 * np.abs(g).max())
    np.testing.assert_allclose(H, fd_H, rtol=1e-4, atol=1e-5 * np.abs(H).max())


@pytest.mark.parametrize("region", range(7))
def test_projected_hessian_is_psd_and_symmetric(region):
    X, S = _pair_scene(region, 0.3 * DHAT)
    H = BarrierContact(S, DHAT, 1e4).hessian(X.ravel()).toarray()
    np.testing.assert_allclose(H, H.T, atol=1e-9 * np.abs(H).max())
    assert np.linalg.eigvalsh(H).min() > -1e-9 * np.abs(H).max()


@pytest.mark.parametrize("region", range(7))
def test_barrier_matches_ipc_toolkit(region):
    """Same barrier per primitive pair as ipctk. ipctk weights a vertex-vertex or
    edge-vertex collision by the number of point-triangle/edge-edge pairs that
    reduce to it (``weight``), we keep every point-triangle pair in each
    direction: compare per-pair values."""
    import ipctk
    X, S = _pair_scene(region, 0.4 * DHAT)
    kappa = 1e3
    mine = BarrierContact(S, DHAT, kappa, project=False)
    mesh = ipctk.CollisionMesh(X, ipctk.edges(S.F.astype(np.int32)), S.F.astype(np.int32))
    col = ipctk.NormalCollisions()
    col.build(mesh, X, DHAT)
    assert len(col) == 1 and len(col.ee_collisions) == 0     # one point-feature contact, nothing else
    weight = col[0].weight
    assert weight == {0: 6, 1: 6, 2: 6, 3: 3, 4: 3, 5: 3, 6: 1}[region]
    ref = ipctk.BarrierPotential(DHAT, kappa)
    x = X.ravel()
    scale = mine.stats(x).pairs / weight
    assert mine.energy(x) == pytest.approx(scale * ref(col, mesh, X), rel=1e-10)
    np.testing.assert_allclose(mine.gradient(x), scale * ref.gradient(col, mesh, X), rtol=1e-9, atol=1e-12)
    H_ref = ref.hessian(col, mesh, X, project_hessian_to_psd=ipctk.PSDProjectionMethod.NONE).toarray()
    H = mine.hessian(x).toarray()
    np.testing.assert_allclose(H, scale * H_ref, rtol=1e-8, atol=1e-8 * np.abs(H).max())


def test_barrier_is_zero_beyond_dhat_and_infinite_at_contact():
    X, S = _two_cubes(0.2)
    B = BarrierContact(S, 0.1, 1e3)
    assert B.energy(X.ravel()) == 0.0 and not np.any(B.gradient(X.ravel()))
    X, S = _two_cubes(0.05)
    B = BarrierContact(S, 0.1, 1e3)
    assert B.energy(X.ravel()) > 0 and B.stats(X.ravel()).pairs >= 4
    assert B.energy(_two_cubes(0.0)[0].ravel()) == np.inf


def test_ccd_step_is_conservative_and_close_to_the_time_of_impact():
    X, S = _two_cubes(0.05)
    dx = np.zeros_like(X)
    dx[8:, 2] = -0.2                                    # impact at 0.25 of the step
    alpha = S.max_step(X, dx)
    assert 0.8 * 0.25 <= alpha < 0.25
    assert np.sqrt(S.candidates(X + alpha * dx, 0.1).s.min()) > 0
    dx[8:, 0] = 3.0                                    # slides off sideways: never meets the top face... but
    assert S.max_step(X, dx) < 1.0                      # ...crosses the big cube's side face region on the way
    assert S.max_step(X, -dx) == 1.0                   # moving away: full step


def test_vertex_steps_clamp_only_the_vertices_that_would_collide():
    X, S = _two_cubes(0.05)
    dx = np.zeros_like(X)
    dx[8:, 2] = -0.2
    t = S.vertex_steps(X, dx)
    assert np.all(t[8:12] < 0.25) and np.all(t[0:4] == 1.0)     # bottom of the big cube is far
    assert S.max_step(X, t[:, None] * dx) == 1.0                # the clamped step is collision-free


def test_additive_ccd_on_a_point_through_a_triangle():
    x = np.array([[[0.2, 0.2, 1.0], [0, 0, 0], [1, 0, 0], [0, 1, 0]]], float)
    dx = np.zeros_like(x)
    dx[0, 0, 2] = -4.0                                  # crosses the plane at t = 0.25
    t = additive_ccd(x.copy(), dx)
    assert 0.2 <= t < 0.25
    dx[0, 0, 2] = -0.85                                 # ends 0.15 above: 15 % of the start gap
    assert additive_ccd(x.copy(), dx) == 1.0            # no collision within the step: full step
    dx[0, 0, 2] = -0.95                                 # ends 5 % above: inside ACCD's 10 % margin
    assert 0.8 < additive_ccd(x.copy(), dx) < 0.95
    t = additive_ccd(x.copy(), dx, min_distance=0.3)   # warm-start use: stay 0.3 away
    assert 0.5 < t <= 0.7


def test_penetration_depths_and_facing_filter():
    X, S = _two_cubes(-0.05)
    v, depth = S.penetration(X, 0.3)
    assert sorted(v) == [8, 9, 10, 11]
    np.testing.assert_allclose(depth, 0.05, rtol=1e-12)
    # a flat sheet split into two groups continues across the border: never "inside"
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], float)
    F = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]])
    V[2, 2] = V[5, 2] = -0.05                           # bent slightly: the far edge dips below group A's plane
    sheet = ContactSurface(F, [(np.array([0, 1]), np.array([2, 3]))])
    assert len(sheet.penetration(V, 0.5)[0]) == 0


@pytest.mark.parametrize("gap", [-0.05, -0.01, -0.004])
def test_penalty_gradient_matches_finite_differences(gap):
    X, S = _two_cubes(gap)
    X = X + np.random.default_rng(1).normal(scale=1e-3, size=X.shape)   # no ties between triangles
    P = PenetrationPenalty(S, 1e3, depth=0.3, offset=0.01, x_ref=X)
    x = X.ravel()
    g = P.gradient(x)
    assert np.linalg.norm(g) > 1e-8
    eps = 1e-7
    fd = np.array([(P.energy(x + eps * e) - P.energy(x - eps * e)) / (2 * eps) for e in np.eye(len(x))])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(g).max())
    H = P.hessian(x).toarray()
    assert np.linalg.eigvalsh(H).min() > -1e-9 * np.abs(H).max()


def test_empty_region_is_an_error_naming_the_fix():
    F = np.array([[0, 1, 2], [1, 2, 3]])
    with pytest.raises(ContactRegionError, match="names no surface faces"):
        ContactSurface(F, [(np.array([0]), np.array([], dtype=int))])
    with pytest.raises(ContactRegionError, match="at least one"):
        ContactSurface(F, [])
    with pytest.raises(ContactRegionError, match="outside"):
        ContactSurface(F, [(np.array([0]), np.array([5]))])
    S = ContactSurface(F, [(np.array([0]), np.array([1]))])
    with pytest.raises(ValueError, match="dhat"):
        BarrierContact(S, 0.0, 1.0)


class _Springs:
    """Test fixture: k/2 |x - target|^2 on every node (a stand-in for elasticity)."""

    def __init__(self, target, k):
        self.t, self.k = target.ravel(), k

    def energy(self, x):
        return 0.5 * self.k * ((x - self.t) ** 2).sum()

    def gradient(self, x):
        return self.k * (x - self.t)

    def hessian(self, x):
        return sp.identity(len(x), format="csr") * self.k


def _test_newton(pots, x, free, iters=60):
    """Projected Newton with backtracking and CCD cap (test fixture only; fem.newton is the real one)."""
    E = lambda y: sum(p.energy(y) for p in pots)
    for _ in range(iters):
        g = sum(p.gradient(x) for p in pots)[free]
        if np.linalg.norm(g) < 1e-10:
            break
        H = sum(p.hessian(x) for p in pots)[free][:, free]
        d = np.zeros_like(x)
        d[free] = -spla.spsolve(H.tocsc(), g)
        a = min([1.0] + [p.max_step(x, d) for p in pots if hasattr(p, "max_step")])
        e0 = E(x)
        while E(x + a * d) > e0 and a > 1e-12:
            a *= 0.5
        x = x + a * d
    return x


def test_interpenetrating_start_is_resolved_then_barrier_keeps_it_apart():
    X, S = _two_cubes(-0.05)                            # small cube sunk 5 cm into the big one
    free = np.zeros(X.size, bool)
    free[24:] = True                                    # big cube fixed
    springs = _Springs(X, 10.0)                         # pulls the small cube back into the overlap
    assert S.penetration(X, 0.3)[1].max() == pytest.approx(0.05)
    pen = PenetrationPenalty(S, 1e4, depth=0.3, offset=0.01, x_ref=X)
    assert len(pen.nodes) == 4
    x = _test_newton([springs, pen], X.ravel().copy(), free)
    assert len(S.penetration(x.reshape(-1, 3), 0.3)[0]) == 0
    B = BarrierContact(S, 0.01, 1e6)
    x = _test_newton([springs, B], x, free)
    st = B.stats(x, depth=0.3)
    assert st.penetrating == 0 and 0 < st.min_distance < 0.01 and st.pairs >= 4
    # force balance: the barrier holds the springs' pull (0.05 + gap) * k per vertex
    f = B.forces(x).reshape(-1, 3)[8:12, 2]
    np.testing.assert_allclose(f, 10.0 * (x.reshape(-1, 3)[8:12, 2] - X[8:12, 2]), rtol=1e-6)


@pytest.mark.slow
def test_armpit_pose_of_the_arm_scene_that_interpenetrates_under_skinning_is_resolved():
    """upperarm_l rotated -0.6 rad about z: skinning pushes 16 arm vertices up to ~0.24 mean
    edge lengths into the torso (ipctk agrees the groups intersect); the quasistatic solve with
    contact separates them."""
    from tetmesh.build import scene_model

    from fem.contact import ContactSettings, SelfContact, barrier_stiffness, solve_with_contact
    from fem.materials import InvertibleNeoHookean
    from fem.newton import NewtonSettings
    from fem.potentials import Elastic
    m = scene_model("arm", verbose=False)
    h = m.mesh.mean_edge_length()
    E = m.scene.material.youngs
    dhat = 0.01 * h
    contact = SelfContact(ContactSurface(m.mesh.F, m.contact_faces),
                          ContactSettings(dhat, barrier_stiffness(E * h * h, dhat), E * h, 3 * h))
    theta = np.zeros((len(m.skeleton.names), 3))
    theta[m.skeleton.names.index("upperarm_l"), 2] = -0.6
    x = m.skin(theta)[0]
    before = contact.stats(x.ravel())
    assert before.penetrating >= 10 and before.max_penetration > 0.2 * h
    psi = Elastic(m.mesh.X, m.mesh.T, InvertibleNeoHookean.from_youngs(E, m.scene.material.poisson))
    r, after = solve_with_contact(psi, x.ravel(), contact, np.repeat(m.kinematic, 3),
                                  NewtonSettings(tol=1e-5, max_iters=60))
    assert r.stats.converged
    assert after.penetrating == 0 and after.max_penetration == 0.0
    assert 0 < after.min_distance                           # barrier phase: apart, no contact lost
    moved = np.linalg.norm(r.x.reshape(-1, 3) - x, axis=1)
    assert moved.max() > 0.2 * h                            # the flesh really was pushed out


def test_penalty_phase_never_makes_a_new_intersection():
    X, S = _two_cubes(-0.05)
    pen = PenetrationPenalty(S, 1e3, depth=0.3, offset=0.01, x_ref=X)
    assert sorted(pen.nodes[:, 0]) == [8, 9, 10, 11]
    dx = np.zeros_like(X)
    dx[8, 2] = -0.1                                    # an inside vertex may move (the penalty pulls it back)
    assert pen.max_step(X.ravel(), dx.ravel()) == 1.0
    dx[12, 2] = -1.0                                   # an outside top vertex would cross the big cube's top
    assert pen.max_step(X.ravel(), dx.ravel()) < 0.5
    free = PenetrationPenalty(S, 1e3, depth=0.3, offset=0.01, x_ref=X, ccd=False)
    assert free.max_step(X.ravel(), dx.ravel()) == 1.0      # without CCD the next round catches it


class _ProjectedOnly:
    """The barrier without ``has_exact_hessian``: Newton can only use its projected Hessian."""

    def __init__(self, b):
        self.b = b

    def energy(self, x):
        return self.b.energy(x)

    def gradient(self, x):
        return self.b.gradient(x)

    def hessian(self, x):
        return self.b.hessian(x)

    def max_step(self, x, d):
        return self.b.max_step(x, d)


def test_exact_barrier_hessian_gives_newton_its_quadratic_tail_in_resting_contact():
    """The small cube pulled down and sideways onto the big one comes to rest on the barrier.
    With the exact barrier Hessian in Newton's exact steps the tail is quadratic; with the
    per-pair PSD projection only it is linear (on an arm pose: 60 iterations, not converged)."""
    from fem.newton import NewtonSettings, newton
    from fem.potentials import Sum
    X, S = _two_cubes(0.004)
    target = X.copy()
    target[8:] += [0.03, 0.0, -0.05]
    springs = _Springs(target, 10.0)
    B = BarrierContact(S, 0.01, 1e3)
    x = X.ravel()
    np.testing.assert_array_equal(B.hessian(x + 0.0, project=False).toarray(),
                                  BarrierContact(S, 0.01, 1e3, project=False).hessian(x).toarray())
    fixed = np.zeros(X.size, bool)
    fixed[:24] = True
    settings = NewtonSettings(tol=1e-9, exact_below=1.0, max_iters=100)
    exact = newton(Sum([springs, B]), x, fixed, settings)
    proj = newton(Sum([springs, _ProjectedOnly(B)]), x, fixed, settings)
    assert exact.stats.exact_hessian_steps >= 3 and proj.stats.exact_hessian_steps == 0
    assert B.stats(exact.x).pairs >= 4                                  # really resting on the barrier
    np.testing.assert_allclose(exact.x, proj.x, atol=1e-7)
    r, q = exact.stats.residuals, proj.stats.residuals
    assert r[-1] <= 10 * r[-2] ** 2 and r[-2] <= 10 * r[-3] ** 2         # quadratic
    assert q[-1] > 100 * q[-2] ** 2                                     # linear
    assert exact.stats.iterations < proj.stats.iterations


def test_barrier_energy_is_continuous_where_a_vertex_crosses_into_a_shared_edges_region():
    """A vertex above a convex ridge (two triangles sharing an edge, the second folded down)
    moves across the boundary of the first triangle's face region. On the face side the first
    triangle is nearest at its face and the second at the shared edge; past it both are nearest
    at the edge, at the same distance. Keeping one pair per (vertex, feature) drops a whole
    barrier term there; every pair kept, the energy is continuous."""
    h = 0.3 * DHAT
    ridge = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, -1.0, 0.0], [0.5, 0.7, -0.7]])
    probe = np.array([[0.5, 0.0, h], [0.4, 0.0, 1.0], [0.6, 0.0, 1.0]])
    F = np.array([[0, 1, 2], [1, 0, 3], [4, 5, 6]])
    S = ContactSurface(F, [(np.array([2]), np.array([0, 1]))])
    B = BarrierContact(S, DHAT, 1e4)
    X = np.vstack([ridge, probe])

    def energy(y):
        Y = X.copy()
        Y[4, 1] = y
        return B.energy(Y.ravel())
    term = B._b(np.array([h * h]))[0]
    assert term > 0
    for eps in (1e-7, 1e-9):
        assert abs(energy(eps) - energy(-eps)) < 1e-4 * term
    # on the face side: the face at height h and the shared edge at sqrt(h^2 + y^2)
    assert energy(-1e-3) == pytest.approx(term + B._b(np.array([h * h + 1e-6]))[0], rel=1e-12)
