"""Edge-edge squared distance and mollifier triads: regions, brute force, finite differences, IPC Toolkit."""
import numpy as np
import pytest
from scipy.optimize import minimize

from fem.edge_distance import (EA_EB, edge_edge_closest_parameters, edge_edge_cross_squarednorm,
                               edge_edge_cross_squarednorm_gradient, edge_edge_cross_squarednorm_hessian,
                               edge_edge_distance, edge_edge_distance_gradient, edge_edge_distance_hessian,
                               edge_edge_distance_type, edge_edge_mollifier_threshold, mollifier,
                               mollifier_derivative, mollifier_second_derivative)

RNG_PAIRS = np.random.default_rng(7).normal(size=(4000, 4, 3))
RNG_KIND = edge_edge_distance_type(*RNG_PAIRS.transpose(1, 0, 2))


def _pair(kind, h, scale=1.0):
    """A random pair of region `kind` moved (edge b along the closest-point direction, which keeps
    the region) so that its distance is h; then scaled."""
    E = RNG_PAIRS[np.flatnonzero(RNG_KIND == kind)[0]].copy()
    ab = edge_edge_closest_parameters(*E[:, None])[0]
    r = (E[0] + ab[0] * (E[1] - E[0])) - (E[2] + ab[1] * (E[3] - E[2]))
    E[2:] += r * (1 - h / np.linalg.norm(r))
    return [E[i:i + 1] * scale for i in range(4)]


def _fd(f, args, eps):
    x = np.concatenate([a.ravel() for a in args])
    y = lambda z: f(*[z[3 * i:3 * i + 3][None] for i in range(4)])[0]
    return np.array([(y(x + eps * e) - y(x - eps * e)) / (2 * eps) for e in np.eye(12)])


def test_every_region_occurs_on_random_pairs():
    assert np.bincount(RNG_KIND, minlength=9).min() >= 20


@pytest.mark.parametrize("kind", range(9))
@pytest.mark.parametrize("h", [0.3, 1e-2, 1e-4])
def test_derivatives_match_finite_differences(kind, h):
    args = _pair(kind, h)
    assert edge_edge_distance_type(*args)[0] == kind
    assert edge_edge_distance(*args)[0] == pytest.approx(h * h, rel=1e-9)
    g, H = edge_edge_distance_gradient(*args)[0], edge_edge_distance_hessian(*args)[0]
    assert np.linalg.norm(g) > 1e-8 and np.linalg.norm(H) > 1e-8
    eps = 1e-6 * max(h, 1e-3)
    np.testing.assert_allclose(g, _fd(edge_edge_distance, args, eps), atol=1e-6 * (1 + np.abs(g).max()))
    np.testing.assert_allclose(H, _fd(edge_edge_distance_gradient, args, eps), atol=1e-5 * (1 + np.abs(H).max()))
    np.testing.assert_allclose(H, H.T, atol=1e-12 * (1 + np.abs(H).max()))


def test_distance_matches_brute_force_minimisation_on_random_pairs():
    E = RNG_PAIRS[:300]
    s = edge_edge_distance(*E.transpose(1, 0, 2))
    grid = np.linspace(0, 1, 41)
    for i, e in enumerate(E):
        f = lambda ab: np.sum((e[0] + ab[0] * (e[1] - e[0]) - e[2] - ab[1] * (e[3] - e[2])) ** 2)
        a, b = np.meshgrid(grid, grid)
        start = np.argmin([f(q) for q in np.c_[a.ravel(), b.ravel()]])
        ref = minimize(f, np.c_[a.ravel(), b.ravel()][start], bounds=[(0, 1), (0, 1)], tol=1e-14).fun
        assert s[i] <= ref + 1e-12                     # never above the true minimum ...
        assert s[i] == pytest.approx(ref, rel=1e-7, abs=1e-12)   # ... and reaches it


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1.0, 1e3])
def test_distance_scales_quadratically(scale):
    for kind in range(9):
        ref = edge_edge_distance(*_pair(kind, 0.2))[0]
        assert edge_edge_distance(*_pair(kind, 0.2, scale))[0] == pytest.approx(ref * scale ** 2, rel=1e-9)


def test_agrees_with_ipc_toolkit():
    import ipctk
    E = RNG_PAIRS[:400]
    args = E.transpose(1, 0, 2)
    kind, s = edge_edge_distance_type(*args), edge_edge_distance(*args)
    g, H = edge_edge_distance_gradient(*args), edge_edge_distance_hessian(*args)
    c, gc, Hc = (edge_edge_cross_squarednorm(*args), edge_edge_cross_squarednorm_gradient(*args),
                 edge_edge_cross_squarednorm_hessian(*args))
    assert len(np.unique(kind)) == 9
    for i, e in enumerate(E):
        assert int(ipctk.edge_edge_distance_type(*e)) == kind[i]
        assert ipctk.edge_edge_distance(*e) == pytest.approx(s[i], rel=1e-12, abs=1e-14)
        np.testing.assert_allclose(ipctk.edge_edge_distance_gradient(*e), g[i], atol=1e-11)
        np.testing.assert_allclose(ipctk.edge_edge_distance_hessian(*e), H[i], atol=1e-9)
        assert ipctk.edge_edge_cross_squarednorm(*e) == pytest.approx(c[i], rel=1e-12)
        np.testing.assert_allclose(ipctk.edge_edge_cross_squarednorm_gradient(*e), gc[i], atol=1e-11)
        np.testing.assert_allclose(ipctk.edge_edge_cross_squarednorm_hessian(*e), Hc[i], atol=1e-11)
        eps = edge_edge_mollifier_threshold(*e[:, None])[0]
        assert ipctk.edge_edge_mollifier(*e, eps) == pytest.approx(mollifier(c[i], eps), rel=1e-12)


def test_cross_squarednorm_derivatives_match_finite_differences():
    args = _pair(EA_EB, 0.1)
    g, H = edge_edge_cross_squarednorm_gradient(*args)[0], edge_edge_cross_squarednorm_hessian(*args)[0]
    assert np.linalg.norm(g) > 1e-8 and np.linalg.norm(H) > 1e-8
    np.testing.assert_allclose(g, _fd(edge_edge_cross_squarednorm, args, 1e-6), atol=1e-7 * np.abs(g).max())
    np.testing.assert_allclose(H, _fd(edge_edge_cross_squarednorm_gradient, args, 1e-6), atol=1e-7 * np.abs(H).max())


@pytest.mark.parametrize("q", [0.0, 0.3, 0.999, 1.0, 2.0])
def test_mollifier_is_c1_at_the_threshold_and_its_derivatives_match(q):
    eps = 0.7
    assert mollifier(q * eps, eps) == pytest.approx((2 - q) * q if q < 1 else 1.0)
    h = 1e-7
    fd = (mollifier(q * eps + h, eps) - mollifier(q * eps - h, eps)) / (2 * h)
    assert mollifier_derivative(q * eps, eps) == pytest.approx(fd, abs=1e-6)
    if q != 1.0:                                              # m'' jumps at the threshold
        fd2 = (mollifier_derivative(q * eps + h, eps) - mollifier_derivative(q * eps - h, eps)) / (2 * h)
        assert mollifier_second_derivative(q * eps, eps) == pytest.approx(fd2, abs=1e-5)
    assert mollifier_derivative(eps, eps) == 0.0               # C1 where it reaches 1


def test_parallel_edges_fall_back_to_point_edge_regions():
    e = [np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.5, 0.1, 0]]), np.array([[1.5, 0.1, 0]])]
    assert edge_edge_distance_type(*e)[0] != EA_EB
    assert edge_edge_distance(*e)[0] == pytest.approx(0.01, rel=1e-12)
    assert np.all(np.isfinite(edge_edge_distance_hessian(*e)))
