import numpy as np
import pytest
import trimesh

from fem.problem import box_mesh
from tetmesh.mesh import TetMesh
from tetmesh.tetgen import TetgenSettings, tetrahedralize
from tetmesh.weights import harmonic_extension, laplacian, propagate_weights

def cube_mesh(n: int) -> TetMesh:
    """Structured tet mesh of [0, 1]^3 with n^3 cubes, boundary nodes first."""
    m = box_mesh((n, n, n))
    return TetMesh(m.X, m.T, m.F, m.n_surface)


@pytest.fixture(scope="module")
def ball():
    s = trimesh.creation.icosphere(subdivisions=2)
    return tetrahedralize(s.vertices, s.faces, TetgenSettings(max_volume=0.005, check_intersections=False))


def test_laplacian_properties(ball):
    K = laplacian(ball)
    assert abs(K - K.T).max() < 1e-12
    np.testing.assert_allclose(K @ np.ones(ball.n_nodes), 0, atol=1e-12)
    # linear functions are discretely harmonic at interior nodes
    r = K @ (ball.X @ [1.0, -2.0, 0.5])
    assert np.abs(r[ball.n_surface:]).max() < 1e-12 and np.abs(r[:ball.n_surface]).max() > 1e-3


def test_linear_weights_reproduced_exactly(ball):
    a = 0.5 + 0.4 * (ball.X[:, 0] - 0.3 * ball.X[:, 2])          # in [0, 1] on the unit ball
    ns = ball.n_surface
    W, stats = propagate_weights(ball, np.column_stack([a[:ns], 1 - a[:ns]]))
    assert ball.n_nodes - ns > 50
    np.testing.assert_allclose(W[:, 0], a, atol=1e-10)
    assert stats.min_weight_raw >= 0 and stats.solver == "splu"


def test_clamped_renormalised_and_dead_bones(ball):
    ns = ball.n_surface
    z = ball.X[:ns, 2]
    Ws = np.zeros((ns, 4))
    Ws[:, 0] = z > 0.3                                            # sharp fronts: negative overshoot
    Ws[:, 1] = (z <= 0.3) & (ball.X[:ns, 0] > 0)
    Ws[:, 3] = 1 - Ws[:, 0] - Ws[:, 1]
    W, st = propagate_weights(ball, Ws)
    assert W.min() >= 0 and st.min_weight == W.min()
    assert st.max_sum_err <= 1e-9 and np.abs(W.sum(1) - 1).max() <= 1e-9
    assert np.all(W[:, 2] == 0)                                   # no surface weight, no solve
    np.testing.assert_array_equal(W[:ns], Ws)
    assert 0 < W[ns:, 0].max() < 1


def test_amg_agrees_with_direct(ball):
    ns = ball.n_surface
    u = np.exp(ball.X[:ns, 0]) * np.sin(ball.X[:ns, 1])
    U1, s1 = harmonic_extension(ball, u, "splu")
    U2, s2 = harmonic_extension(ball, u, "amg")
    assert (s1, s2) == ("splu", "amg")
    np.testing.assert_allclose(U1, U2, atol=1e-7)


def test_bad_weights_rejected(ball):
    ns = ball.n_surface
    with pytest.raises(ValueError, match=">= 0"):
        propagate_weights(ball, -np.ones((ns, 2)))
    with pytest.raises(ValueError, match="no weight"):
        propagate_weights(ball, np.zeros((ns, 2)))
    with pytest.raises(ValueError, match="n_surface"):
        propagate_weights(ball, np.ones((ns + 1, 2)))


def l2_error(mesh: TetMesh, uh: np.ndarray, exact) -> float:
    from skfem import Basis, ElementTetP1, Functional, MeshTet
    basis = Basis(MeshTet(np.ascontiguousarray(mesh.X.T), np.ascontiguousarray(mesh.T.T)),
                  ElementTetP1(), intorder=4)
    err = Functional(lambda w: (w["uh"] - exact(w.x)) ** 2)
    return float(np.sqrt(err.assemble(basis, uh=basis.interpolate(uh))))


def test_laplace_convergence_rate():
    exact = lambda x: np.exp(x[0]) * np.sin(x[1])                # harmonic  # noqa: E731
    h, e = [], []
    for n in (4, 8, 16):
        m = cube_mesh(n)
        uh, _ = harmonic_extension(m, exact(m.X[:m.n_surface].T))
        h.append(m.mean_edge_length())
        e.append(l2_error(m, uh, exact))
    slope = np.polyfit(np.log(h), np.log(e), 1)[0]
    assert e[-1] < e[0] / 10
    assert abs(slope - 2.0) < 0.15, (h, e, slope)


def test_procedural_bar_weights():
    from tetmesh.procedural import bar
    c = bar()
    m = tetrahedralize(c.V, c.F, TetgenSettings(max_volume=4e-7, radius_edge=1.6, check_intersections=False))
    W, st = propagate_weights(m, c.W)
    assert W.shape == (m.n_nodes, 2) and st.min_weight >= 0 and st.max_sum_err <= 1e-9
    # the interior blends along the bar: upper-bone weight falls off across the elbow
    x = m.X[m.n_surface:, 0]
    w = W[m.n_surface:, 0]
    assert w[x < 0.1].min() > 0.9 and w[x > 0.3].max() < 0.1
