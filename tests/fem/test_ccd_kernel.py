"""The numba additive-CCD kernel against the numpy implementation it replaced, and its conservativeness."""
import numba
import numpy as np
import pytest

from fem.contact.ccd import _DISTANCE, _ee_sqdist, _pt_sqdist, additive_ccd, additive_ccd_times
from fem.distance import point_triangle_distance
from fem.edge_distance import edge_edge_distance


def reference_times(x, dx, eta=0.9, max_iters=200, min_distance=0.0, prune=False, kind="pt"):
    """The numpy additive_ccd_times the kernel replaced (iteration-synchronous over all pairs)."""
    out = np.ones(len(x))
    if len(x) == 0:
        return out
    dx = dx - dx.mean(axis=1, keepdims=True)                 # relative motion only
    distance, k = _DISTANCE[kind]
    speed = np.linalg.norm(dx, axis=2)
    lp = speed[:, :k].max(1) + speed[:, k:].max(1)
    idx = np.flatnonzero(lp > 0)
    x, dx, lp = x[idx].copy(), dx[idx], lp[idx]
    d = np.sqrt(distance(x[:, 0], x[:, 1], x[:, 2], x[:, 3]))
    if np.any(d <= 0):
        out[idx[d <= 0]] = 0.0
        if prune:
            return out
    xi = np.minimum(min_distance, 0.5 * d)
    gap = (1 - eta) * (d - xi)
    dfun = d - xi
    toi = np.zeros(len(x))
    result = 1.0
    active = np.flatnonzero(d > 0)
    for _ in range(max_iters):
        if active.size == 0:
            break
        tl = np.minimum(eta * dfun[active] / lp[active], 1.0 - toi[active])
        x[active] += tl[:, None, None] * dx[active]
        xa = x[active]
        dfun[active] = np.sqrt(distance(xa[:, 0], xa[:, 1], xa[:, 2], xa[:, 3])) - xi[active]
        hit = (toi[active] > 0) & (dfun[active] < gap[active])
        toi[active] += np.where(hit, 0.0, tl)
        if prune:
            result = min(result, toi[active][hit].min(initial=1.0))
        done = hit | (toi[active] >= min(result, 1.0 - 1e-12))
        active = active[~done]
    out[idx[d > 0]] = np.minimum(toi[d > 0], 1.0)
    return out


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _pt_pairs(n, rng):
    """(n, 4, 3) x, dx and (n,) colliding mask: random, colliding mid-step, far apart, rigid or
    still, sliver and degenerate triangles, point near a vertex or an edge."""
    g = rng.integers(0, 6, n)
    x = rng.uniform(-1, 1, (n, 4, 3))
    dx = rng.normal(size=(n, 4, 3)) * 10 ** rng.uniform(-4, 0.5, (n, 1, 1))
    tri = x[:, 1:]
    nrm = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    bary = rng.dirichlet(np.ones(3), n)
    foot = np.einsum("pj,pjd->pd", bary, tri)
    h = 10 ** rng.uniform(-3, -0.5, n)
    s = rng.uniform(0.1, 0.9, n)                              # time the point crosses the plane
    hit = g == 1                                              # through the face mid-step
    x[hit, 0] = foot[hit] + h[hit, None] * nrm[hit]
    dx[hit] *= 1e-3
    dx[hit, 0] -= (h[hit] / s[hit])[:, None] * nrm[hit]
    far = g == 2                                              # never close
    x[far, 0] += 10.0
    dx[far] *= 1e-2
    still = g == 3                                            # no relative motion (l_p = 0 or round-off)
    dx[still] = np.where(rng.random(still.sum()) < 0.5, 0.0, 1.0)[:, None, None] * dx[still][:, :1]
    sliver = g == 4                                           # near-degenerate and degenerate triangles
    lam = np.where(rng.random(sliver.sum()) < 0.5, 0.5, 0.5 + 1e-7 * rng.normal(size=sliver.sum()))
    x[sliver, 3] = x[sliver, 1] + lam[:, None] * (x[sliver, 2] - x[sliver, 1]) + 1e-9 * rng.normal(size=(sliver.sum(), 3))
    near = g == 5                                             # close to a vertex or an edge, moving in
    corner = rng.integers(0, 3, near.sum())
    mid = 0.5 * (tri[near, corner] + tri[near, (corner + 1) % 3])
    base = np.where(rng.random(near.sum())[:, None] < 0.5, tri[near, corner], mid)
    off = _unit(rng.normal(size=(near.sum(), 3))) * h[near, None]
    x[near, 0] = base + off
    dx[near] *= 1e-3
    dx[near, 0] -= off / s[near, None]
    return x, dx, hit


def _ee_pairs(n, rng):
    """(n, 4, 3) x, dx and (n,) colliding mask: random, crossing mid-step, far apart, rigid or
    still, near-parallel and parallel edges approaching, end points close to the other edge."""
    g = rng.integers(0, 6, n)
    x = rng.uniform(-1, 1, (n, 4, 3))
    dx = rng.normal(size=(n, 4, 3)) * 10 ** rng.uniform(-4, 0.5, (n, 1, 1))
    ua = x[:, 1] - x[:, 0]
    ub = _unit(rng.normal(size=(n, 3))) * rng.uniform(0.2, 2, (n, 1))
    nrm = _unit(np.cross(ua, ub))
    h = 10 ** rng.uniform(-3, -0.5, n)
    s = rng.uniform(0.1, 0.9, n)
    a, b = rng.uniform(0.05, 0.95, (2, n))
    cb = x[:, 0] + a[:, None] * ua + h[:, None] * nrm
    hit = g == 1                                              # edge b crosses edge a mid-step
    x[hit, 2] = cb[hit] - b[hit, None] * ub[hit]
    x[hit, 3] = cb[hit] + (1 - b[hit, None]) * ub[hit]
    dx[hit] *= 1e-3
    dx[hit, 2:] -= (h[hit] / s[hit])[:, None, None] * nrm[hit][:, None]
    far = g == 2
    x[far, 2:] += 10.0
    dx[far] *= 1e-2
    still = g == 3
    dx[still] = np.where(rng.random(still.sum()) < 0.5, 0.0, 1.0)[:, None, None] * dx[still][:, :1]
    par = g == 4                                              # (near-)parallel, offset sideways, approaching
    m = par.sum()
    angle = np.array([0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-3])[rng.integers(0, 6, m)]
    side = _unit(np.cross(ua[par], rng.normal(size=(m, 3))))
    tilt = _unit(np.cross(ua[par], side))
    dirn = ua[par] + angle[:, None] * np.linalg.norm(ua[par], axis=1, keepdims=True) * tilt
    shift = rng.uniform(-1.5, 1.5, (m, 1)) * ua[par]          # overlapping or end-to-end
    x[par, 2] = x[par, 0] + shift + h[par, None] * side
    x[par, 3] = x[par, 2] + dirn * rng.uniform(0.3, 1.5, (m, 1))
    dx[par] *= 1e-3
    dx[par, 2:] -= (h[par] / s[par])[:, None, None] * side[:, None]
    near = g == 5                                             # an end point of b close to edge a
    x[near, 2] = x[near, 0] + a[near, None] * ua[near] + h[near, None] * nrm[near]
    x[near, 3] = x[near, 2] + ub[near]
    dx[near] *= 1e-3
    dx[near, 2] -= (h[near] / s[near])[:, None] * nrm[near]
    return x, dx, hit


def _pairs(kind, n=3000, seed=0):
    rng = np.random.default_rng(seed + (kind == "ee"))
    return (_pt_pairs if kind == "pt" else _ee_pairs)(n, rng)


@numba.njit
def _map_sqdist(x, ee):
    out = np.empty(x.shape[0])
    for p in range(x.shape[0]):
        out[p] = _ee_sqdist(x[p]) if ee else _pt_sqdist(x[p])
    return out


def _numpy_sqdist(x, kind):
    return _DISTANCE[kind][0](x[:, 0], x[:, 1], x[:, 2], x[:, 3])


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_scalar_distances_match_numpy(kind):
    x, dx, _ = _pairs(kind, 6000, seed=3)
    for y in (x, x + 0.5 * dx, x + dx):
        ref = _numpy_sqdist(y, kind)
        np.testing.assert_allclose(_map_sqdist(y, kind == "ee"), ref, rtol=1e-13, atol=1e-28)


@pytest.mark.parametrize("kind", ["pt", "ee"])
@pytest.mark.parametrize("min_distance, eta, max_iters", [(0.0, 0.9, 200), (1e-3, 0.9, 200), (0.05, 0.5, 200),
                                                           (0.0, 0.9, 3)])
def test_kernel_times_match_numpy(kind, min_distance, eta, max_iters):
    x, dx, hit = _pairs(kind)
    x[:5, 0] = x[:5, 2]                                       # a few touching, moving pairs (time 0)
    dx[:5] = np.sin(np.arange(60.0)).reshape(5, 4, 3)
    x0 = x.copy()
    ref = reference_times(x, dx, eta, max_iters, min_distance, kind=kind)
    got = additive_ccd_times(x, dx, eta, max_iters, min_distance, kind=kind)
    assert np.array_equal(x, x0)
    assert np.all(got[:5] == 0)
    assert (got == 1).sum() > 500 and ((got > 0) & (got < 1)).sum() > 500   # both outcomes exercised
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["pt", "ee"])
@pytest.mark.parametrize("min_distance", [0.0, 1e-3])
def test_pruned_minimum_matches_numpy(kind, min_distance):
    x, dx, _ = _pairs(kind, seed=7)
    full = reference_times(x, dx, min_distance=min_distance, kind=kind)
    assert additive_ccd(x, dx, min_distance=min_distance, kind=kind) == pytest.approx(full.min(), rel=0, abs=1e-15)
    rng = np.random.default_rng(11)
    for size in (1, 2, 5, 20, 100, 400):                      # small sets: the minimum is not always one pair
        for _ in range(8):
            sel = rng.choice(len(x), size, replace=False)
            ref = reference_times(x[sel], dx[sel], min_distance=min_distance, kind=kind)
            pruned_ref = reference_times(x[sel], dx[sel], min_distance=min_distance, prune=True, kind=kind)
            got = additive_ccd(x[sel], dx[sel], min_distance=min_distance, kind=kind)
            assert got == pytest.approx(ref.min(), rel=0, abs=1e-15)
            assert got == pytest.approx(pruned_ref.min(), rel=0, abs=1e-15)
            pruned = additive_ccd_times(x[sel], dx[sel], min_distance=min_distance, prune=True, kind=kind)
            assert np.all(pruned <= np.maximum(ref, pruned.min()))   # pruned pairs stop early, never late


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_sliding_pairs_end_just_below_the_step_end(kind):
    # constant distance 0.1, l_p = v: n steps of 0.9 * 0.1 / v reach 1 - margin, one more reaches 1
    n = np.array([1, 2, 3, 7])[:, None]
    margin = np.array([1e-5, 1e-7, 1e-9, 1e-11, 1e-13])[None]
    v = (0.9 * 0.1 * n / (1 - margin)).ravel()
    dx = np.zeros((len(v), 4, 3))
    if kind == "pt":                                          # point gliding over a large triangle
        base = np.array([[0, 0, 0.1], [-10, -10, 0], [10, -10, 0], [-10, 10, 0.0]])
        dx[:, 0, 0] = v
    else:                                                     # edge b gliding along itself over edge a
        base = np.array([[-10, 0, 0], [10, 0, 0], [0, -10, 0.1], [0, 10, 0.1]])
        dx[:, 2:, 1] = v[:, None]
    x = np.repeat(base[None], len(v), axis=0)
    ref = reference_times(x, dx, kind=kind)
    t = additive_ccd_times(x, dx, kind=kind)
    np.testing.assert_allclose(t, ref, rtol=0, atol=1e-12)
    assert np.all(t > 1 - 1e-12) and np.any(t < 1)            # stopped within 1e-12 of the end


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_touching_pair_with_prune_returns_zero(kind):
    x, dx, _ = _pairs(kind, 50)
    x[17, 0] = x[17, 2]
    dx[17] = np.sin(np.arange(12.0)).reshape(4, 3)
    t = additive_ccd_times(x, dx, prune=True, kind=kind)
    np.testing.assert_array_equal(t, reference_times(x, dx, prune=True, kind=kind))
    assert t[17] == 0 and additive_ccd(x, dx, kind=kind) == 0


@pytest.mark.parametrize("kind", ["pt", "ee"])
@pytest.mark.parametrize("min_distance", [0.0, 1e-3, 0.05])
def test_kernel_is_conservative(kind, min_distance):
    eta = 0.9
    x, dx, hit = _pairs(kind, seed=5)
    t = additive_ccd_times(x, dx, eta, min_distance=min_distance, kind=kind)
    col = hit & (t < 1)
    assert col.sum() > 300
    d0 = np.sqrt(_numpy_sqdist(x[col], kind))
    xi = np.minimum(min_distance, 0.5 * d0)
    d = np.sqrt(_numpy_sqdist(x[col] + t[col, None, None] * dx[col], kind))
    assert np.all(d > 0)
    assert np.all(d >= xi + (1 - eta) * (d0 - xi) - 1e-12)


def test_empty_and_unknown_kind():
    z = np.zeros((0, 4, 3))
    assert additive_ccd_times(z, z).shape == (0,) and additive_ccd(z, z, kind="ee") == 1.0
    with pytest.raises(KeyError):
        additive_ccd_times(np.zeros((1, 4, 3)), np.ones((1, 4, 3)), kind="tt")
