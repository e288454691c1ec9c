"""Point-triangle squared distance triads: regions, IPC Toolkit agreement, finite differences."""
import numpy as np
import pytest

from fem.distance import (PT, point_triangle_distance, point_triangle_distance_gradient,
                          point_triangle_distance_hessian, point_triangle_distance_type, psd_projection)

TRI = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# one point per Voronoi region (code -> point), offset off the plane by `h`
REGION_POINTS = {0: [-0.3, -0.2], 1: [1.4, -0.1], 2: [-0.1, 1.3], 3: [0.5, -0.4],
                 4: [0.7, 0.7], 5: [-0.4, 0.5], 6: [0.2, 0.3]}


def _pair(region, h, scale=1.0, seed=0):
    """A point in `region` at height h over TRI, the whole pair rotated, scaled and moved."""
    rng = np.random.default_rng(seed + region)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    p = np.array(REGION_POINTS[region] + [h])
    shift = rng.normal(size=3)
    pts = (np.vstack([p, TRI]) @ q.T + shift) * scale
    return [pts[i:i + 1] for i in range(4)]


def _fd_gradient(args, eps):
    x = np.concatenate([a.ravel() for a in args])
    f = lambda y: point_triangle_distance(*[y[3 * i:3 * i + 3][None] for i in range(4)])[0]
    return np.array([(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(12)])


def _fd_hessian(args, eps):
    x = np.concatenate([a.ravel() for a in args])
    g = lambda y: point_triangle_distance_gradient(*[y[3 * i:3 * i + 3][None] for i in range(4)])[0]
    return np.array([(g(x + eps * e) - g(x - eps * e)) / (2 * eps) for e in np.eye(12)])


@pytest.mark.parametrize("region", range(7))
def test_region_classification(region):
    args = _pair(region, 0.1)
    assert point_triangle_distance_type(*args)[0] == region


@pytest.mark.parametrize("region", range(7))
@pytest.mark.parametrize("h", [0.3, 1e-2, 1e-4])
def test_derivatives_match_finite_differences(region, h):
    args = _pair(region, h)
    g = point_triangle_distance_gradient(*args)[0]
    H = point_triangle_distance_hessian(*args)[0]
    assert np.linalg.norm(g) > 1e-8 and np.linalg.norm(H) > 1e-8
    eps = 1e-6 * max(h, 1e-3)
    np.testing.assert_allclose(g, _fd_gradient(args, eps), atol=1e-6 * (1 + np.abs(g).max()))
    np.testing.assert_allclose(H, _fd_hessian(args, eps), atol=1e-5 * (1 + np.abs(H).max()))
    np.testing.assert_allclose(H, H.T, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-6, 1e-3, 1.0, 1e3])
def test_distance_scales_quadratically_and_is_rigid_invariant(scale):
    for region in range(7):
        ref = point_triangle_distance(*_pair(region, 0.2))[0]
        assert point_triangle_distance(*_pair(region, 0.2, scale))[0] == pytest.approx(ref * scale ** 2, rel=1e-9)


def test_agrees_with_ipc_toolkit():
    import ipctk
    rng = np.random.default_rng(3)
    p, t = rng.normal(size=(300, 3)), rng.normal(size=(300, 3, 3))
    args = (p, t[:, 0], t[:, 1], t[:, 2])
    kind = point_triangle_distance_type(*args)
    s, g, H = (point_triangle_distance(*args), point_triangle_distance_gradient(*args),
               point_triangle_distance_hessian(*args))
    assert len(np.unique(kind)) == 7
    for i in range(len(p)):
        a = (p[i], t[i, 0], t[i, 1], t[i, 2])
        assert int(ipctk.point_triangle_distance_type(*a)) == kind[i]
        assert ipctk.point_triangle_distance(*a) == pytest.approx(s[i], rel=1e-12, abs=1e-14)
        np.testing.assert_allclose(ipctk.point_triangle_distance_gradient(*a), g[i], atol=1e-12)
        np.testing.assert_allclose(ipctk.point_triangle_distance_hessian(*a), H[i], atol=1e-10)


def test_face_region_distance_is_plane_distance():
    args = _pair(PT, 0.37)
    assert point_triangle_distance(*args)[0] == pytest.approx(0.37 ** 2, rel=1e-12)


def test_psd_projection_clamps_only_negative_part():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 12, 12))
    A = A + A.transpose(0, 2, 1)
    P = psd_projection(A)
    assert np.linalg.eigvalsh(A).min() < -1          # really indefinite input
    assert np.linalg.eigvalsh(P).min() > -1e-10
    B = A @ A.transpose(0, 2, 1)                      # already PSD: unchanged
    np.testing.assert_allclose(psd_projection(B), B, atol=1e-9)


def test_a_degenerate_triangle_is_measured_to_its_segment_not_its_first_corner():
    """A collinear triangle has no face region: a point beside it is nearest to its edges
    (here 0.1 from the segment), where a zero-area "inside" test read it as t0 (2.0 away)."""
    from fem.contact.ccd import _pt_sqdist
    p, t0, t1, t2 = (np.array([[2.0, 0.1, 0.0]]), np.zeros((1, 3)), np.array([[2.0, 0.0, 0.0]]),
                     np.array([[1.0, 0.0, 0.0]]))
    assert point_triangle_distance_type(p, t0, t1, t2)[0] != PT
    assert point_triangle_distance(p, t0, t1, t2)[0] == pytest.approx(0.01, rel=1e-12)
    assert _pt_sqdist(np.vstack([p, t0, t1, t2])) == pytest.approx(0.01, rel=1e-12)
