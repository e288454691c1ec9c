import numpy as np
import pytest

from springs.cubic import cubic_target


def _samples(N=7, n=4, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(N, n, 3)), axis=0)


def test_interpolates_samples_and_is_c1():
    x = _samples()
    dt = 0.04
    t = cubic_target(x, dt, t0=1.0)
    assert t.q.shape == (6, 4, 3)
    np.testing.assert_allclose(t.position(t.times), x, atol=1e-13)
    np.testing.assert_allclose(t.samples, x, atol=1e-13)
    # velocity continuous at interior knots: evaluate interval i at s=1 and i+1 at s=0
    v_end = (3 * t.q + 2 * t.a + t.b) / dt
    v_start = t.b / dt
    np.testing.assert_allclose(v_end[:-1], v_start[1:], atol=1e-12)
    # and equal to the central difference (Eq. 3)
    np.testing.assert_allclose(v_start[1:], 0.5 * (x[2:] - x[:-2]) / dt, atol=1e-12)


def test_one_sided_at_first_and_last_interval():
    x = _samples()
    dt = 0.1
    t = cubic_target(x, dt)
    np.testing.assert_allclose(t.velocity(0.0)[0], (x[1] - x[0]) / dt, atol=1e-12)
    np.testing.assert_allclose(t.velocity(t.times[-1])[0], (x[-1] - x[-2]) / dt, atol=1e-12)


def test_reproduces_lines_everywhere_and_quadratics_inside():
    tt = np.arange(6) * 0.5
    line = (2.0 + 3.0 * tt)[:, None, None] * np.ones((1, 2, 3))
    t = cubic_target(line, 0.5)
    ts = np.linspace(0, 2.5, 41)
    np.testing.assert_allclose(t.position(ts)[:, 0, 0], 2.0 + 3.0 * ts, atol=1e-12)
    np.testing.assert_allclose(t.velocity(ts)[:, 0, 0], 3.0, atol=1e-12)
    quad = (tt ** 2)[:, None, None] * np.ones((1, 1, 3))
    tq = cubic_target(quad, 0.5)
    inner = np.linspace(0.5, 1.95, 17)  # intervals 1..3 use central slopes only
    np.testing.assert_allclose(tq.position(inner)[:, 0, 0], inner ** 2, atol=1e-12)
    np.testing.assert_allclose(tq.acceleration(inner)[:, 0, 0], 2.0, atol=1e-10)
    # the one-sided end interval is not exact for a quadratic: the treatment is real
    assert abs(tq.position(0.25)[0, 0, 0] - 0.0625) > 1e-3


def test_two_samples_give_a_line():
    x = np.stack([np.zeros((1, 3)), np.ones((1, 3))])
    t = cubic_target(x, 1.0)
    np.testing.assert_allclose(t.position([0.3])[0, 0], 0.3, atol=1e-14)


@pytest.mark.parametrize("bad, match", [
    (np.zeros((1, 2, 3)), "at least two samples"),
    (np.zeros((4, 2)), r"\(N, n, 3\)"),
    (np.zeros((4, 2, 2)), r"\(N, n, 3\)"),
    (np.array([[[0.0, 0, 0]], [[np.nan, 0, 0]]]), "non-finite"),
])
def test_bad_samples(bad, match):
    with pytest.raises(ValueError, match=match):
        cubic_target(bad, 0.1)


def test_bad_dt_and_times():
    x = _samples()
    with pytest.raises(ValueError, match="dt must be"):
        cubic_target(x, 0.0)
    t = cubic_target(x, 0.1)
    with pytest.raises(ValueError, match="times must lie"):
        t.position(1.0)
