import numpy as np
import pytest

from springs.closed_form import simulate, transition
from springs.sensitivity import trajectory_sensitivity, transition_derivatives

KS = 50.0


def _kd(D, ks=KS):
    return np.sqrt(4.0 * ks + D)


@pytest.mark.parametrize("D", [-1e4 + 1.0, -190.0, -1e-6, -1e-10, 0.0, 1e-10, 1e-6, 190.0, 1e4])
def test_trajectory_derivatives_match_finite_differences(D, random_target):
    ks = KS if 4 * KS + D > 0 else -D / 4 + 1.0
    target = random_target(N=8, n=2, seed=2)
    rng = np.random.default_rng(4)
    x0 = target.c[0] + 0.01 * rng.normal(size=(2, 3))
    v0 = 0.1 * rng.normal(size=(2, 3))
    kd = _kd(D, ks)
    ksv, kdv = np.full(2, ks), np.full(2, kd)
    s = trajectory_sensitivity(ksv, kdv, target, x0, v0)
    np.testing.assert_allclose(s.x, simulate(ksv, kdv, target, x0, v0).x, atol=1e-14)
    for exact_x, exact_v, which, k in ((s.dx_dks, s.dv_dks, 0, ks), (s.dx_dkd, s.dv_dkd, 1, kd)):
        assert np.abs(exact_x).max() > 1e-8 and np.abs(exact_v).max() > 1e-8
        h = 1e-4 * k
        args = [[ksv + h, kdv], [ksv - h, kdv]] if which == 0 else [[ksv, kdv + h], [ksv, kdv - h]]
        plus, minus = (simulate(a, b, target, x0, v0) for a, b in args)
        fd_x = (plus.x - minus.x) / (2 * h)
        fd_v = (plus.v - minus.v) / (2 * h)
        assert np.abs(fd_x - exact_x).max() <= 2e-6 * np.abs(exact_x).max()
        assert np.abs(fd_v - exact_v).max() <= 2e-6 * np.abs(exact_v).max()


@pytest.mark.parametrize("z", [0.0, 1e-12, -1e-12, 0.5, -0.5, 1.0 - 1e-9, 1.0 + 1e-9,
                               -1.0 - 1e-9, 30.0, -3.5])
def test_transition_derivatives_match_finite_differences(z):
    w = 0.1
    ks = 400.0
    kd = np.sqrt(4 * ks + 4 * z / w ** 2)
    d = transition_derivatives(ks, kd, w)
    for name in ("f11", "f12", "f21", "f22"):
        for h, exact, f_plus, f_minus in (
                (1e-4 * ks, getattr(d.d_ks, name),
                 transition(ks + 1e-4 * ks, kd, w), transition(ks - 1e-4 * ks, kd, w)),
                (1e-4 * kd, getattr(d.d_kd, name),
                 transition(ks, kd + 1e-4 * kd, w), transition(ks, kd - 1e-4 * kd, w))):
            fd = (getattr(f_plus, name) - getattr(f_minus, name)) / (2 * h)
            assert abs(exact) > 1e-8
            assert abs(fd - exact) <= 1e-6 * abs(exact)


def test_derivatives_continuous_across_critical():
    """dF/dθ from both sides of kd² = 4ks converge to the critical value."""
    w = 0.05
    crit = transition_derivatives(KS, _kd(0.0), w)
    for D in (1e-9, -1e-9):
        d = transition_derivatives(KS, _kd(D), w)
        for part in ("d_ks", "d_kd"):
            for name in ("f11", "f12", "f21", "f22"):
                a = getattr(getattr(d, part), name)
                b = getattr(getattr(crit, part), name)
                assert abs(a - b) <= 1e-9 * max(abs(b), 1e-12)
