import numpy as np
import pytest

from springs.closed_form import simulate
from springs.cubic import cubic_target
from springs.runtime import FrameStepper, run, step_coefficients, window_to_cubic


def _case(N=12, n=50, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3)) + np.cumsum(0.02 * rng.normal(size=(N, n, 3)), axis=0)
    ks = np.exp(rng.uniform(np.log(10), np.log(5000), n))
    kd = np.exp(rng.uniform(np.log(0.1), np.log(150), n))
    kd[:5] = np.sqrt(4 * ks[:5])        # some exactly critical
    return x, ks, kd


def test_window_matrix_is_hermite_with_central_slopes():
    M = window_to_cubic()
    np.testing.assert_allclose(M, [[-0.5, 1.5, -1.5, 0.5],
                                   [1.0, -2.5, 2.0, -0.5],
                                   [-0.5, 0.0, 0.5, 0.0],
                                   [0.0, 1.0, 0.0, 0.0]], atol=1e-15)


def test_stepper_reproduces_reference_including_end_intervals():
    x, ks, kd = _case()
    dt = 1 / 30
    ref = simulate(ks, kd, cubic_target(x, dt))
    st = FrameStepper(ks, kd, dt)
    out = run(st, x)
    xs, vs = out.x, out.v
    np.testing.assert_allclose(out.times, ref.times)
    scale = np.abs(ref.x).max()
    assert np.abs(xs - ref.x).max() <= 1e-12 * scale
    assert np.abs(vs - ref.v).max() <= 1e-10 * np.abs(ref.v).max()
    st32 = FrameStepper(ks, kd, dt, np.float32)
    x32 = run(st32, x).x
    err32 = np.abs(x32 - ref.x).max() / scale
    assert 1e-9 < err32 < 1e-5           # float32 is float32: visible but small


def test_numba_and_numpy_paths_agree_in_place():
    x, ks, kd = _case(N=4)
    st = FrameStepper(ks, kd, 0.02)
    w = [np.ascontiguousarray(x[i]) for i in range(4)]
    xa, va = x[1].copy(), np.zeros_like(x[1])
    xb, vb = xa.copy(), va.copy()
    ida = id(xa)
    st.advance(xa, va, *w)
    st.advance_numpy(xb, vb, *w)
    assert id(xa) == ida and np.abs(xa - x[1]).max() > 1e-6
    np.testing.assert_allclose(xa, xb, rtol=0, atol=1e-13)
    np.testing.assert_allclose(va, vb, rtol=0, atol=1e-11)


def test_constant_target_is_a_fixed_point_and_coefficients_shape():
    K = step_coefficients(np.array([5.0, 500.0]), np.array([0.0, 80.0]), 0.1)
    assert K.shape == (2, 10)
    st = FrameStepper([5.0, 500.0], [0.0, 80.0], 0.1)
    p = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, 6.0]])
    x, v = p.copy(), np.zeros_like(p)
    st.advance(x, v, p, p, p, p)
    np.testing.assert_allclose(x, p, atol=1e-15)
    np.testing.assert_allclose(v, 0.0, atol=1e-15)
    assert st.bytes_per_frame() == 2 * 8 * 34


# (ks, kd): under-, critically, over-, extremely overdamped (the blob vertex), ks -> 0, kd -> 0
REGIMES = [(2500.0, 2.0), (50.0, np.sqrt(200.0)), (400.0, 90.0), (2.7e-4, 1094.0),
           (1e-8, 300.0), (1e-10, 1.0), (50.0, 0.0), (50.0, 1e-12)]


@pytest.mark.parametrize("ks, kd", REGIMES)
def test_stepper_and_closed_form_match_solve_ivp_in_every_regime(ks, kd, ivp):
    N, dt = 61, 1 / 30                                  # 60 frames at 30 fps
    t = dt * np.arange(N)[:, None, None]
    rng = np.random.default_rng(2)
    x = 0.05 * np.sin(2 * np.pi * rng.uniform(0.5, 3, (2, 3)) * t + rng.uniform(0, 6, (2, 3)))
    target = cubic_target(x, dt)
    x0 = x[0] + np.array([[0.01, -0.02, 0.0], [0.0, 0.0, 0.0]])
    v0 = target.b[0] / dt + np.array([[0.0, 0.3, -0.1], [0.0, 0.0, 0.0]])
    ks_, kd_ = np.full(2, ks), np.full(2, kd)
    ref = ivp(ks_, kd_, target, x0, v0)
    exact = simulate(ks_, kd_, target, x0, v0).x
    fast = run(FrameStepper(ks_, kd_, dt), x, x0, v0).x
    assert np.abs(exact - x).max() > 1e-3             # the spring does not just sit on the target
    assert np.abs(exact - ref).max() <= 1e-11          # metres, on a 5 cm motion
    assert np.abs(fast - ref).max() <= 1e-11
    assert np.abs(fast - exact).max() <= 1e-12
