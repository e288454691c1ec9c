import numpy as np
import pytest

from springs.closed_form import simulate
from springs.integrators import integrate


@pytest.mark.parametrize("method, order", [("explicit_euler", 1), ("symplectic_euler", 1),
                                           ("backward_euler", 1), ("rk4", 4)])
def test_convergence_order(method, order, random_target):
    target = random_target(N=6, n=3, dt=0.05, seed=21, scale=0.02)
    ks, kd = 400.0, 5.0
    exact = simulate(ks, kd, target).x
    subs = np.array([8, 16, 32, 64])
    errs = np.array([np.abs(integrate(method, ks, kd, target, int(m)).x - exact).max()
                     for m in subs])
    assert errs.min() > 1e-13          # not already at rounding: the slope is measurable
    slope = np.polyfit(np.log(1.0 / subs), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.25


def test_explicit_methods_diverge_at_a_large_step_closed_form_exact(ivp, random_target):
    target = random_target(N=30, n=2, dt=0.1, seed=4, scale=0.02)
    ks, kd = 1000.0, 0.5                 # ω h = 3.16 > 2: beyond symplectic Euler's limit
    assert np.sqrt(ks) * target.dt > 2.0
    x0 = target.c[0] + 0.01
    exact = simulate(ks, kd, target, x0).x
    ref = ivp(ks, kd, target, x0, target.b[0] / target.dt)
    assert np.abs(exact - ref).max() <= 1e-10 * np.abs(ref).max()
    amp = np.abs(exact - target.samples).max()
    for method in ("explicit_euler", "symplectic_euler"):
        x = integrate(method, ks, kd, target, 1, x0).x
        dev = np.abs(x - target.samples).max(axis=(1, 2))
        assert dev[-1] > 1e6 * amp                 # blown up...
        assert dev[-1] > 10 * dev[len(dev) // 2]   # ...and still growing
    be = integrate("backward_euler", ks, kd, target, 1, x0).x
    assert np.abs(be - target.samples).max() < 10 * amp      # stable, if inaccurate


def test_symplectic_euler_stable_below_the_limit(random_target):
    target = random_target(N=30, n=2, dt=0.05, seed=4, scale=0.02)
    ks = 1000.0                          # ω h = 1.58 < 2
    x0 = target.c[0] + 0.01
    exact = simulate(ks, 0.5, target, x0).x
    amp = np.abs(exact - target.samples).max()
    x = integrate("symplectic_euler", ks, 0.5, target, 1, x0).x
    dev = np.abs(x - target.samples).max(axis=(1, 2))
    assert dev.max() < 20 * amp                         # bounded (inaccurate near the limit)
    assert dev[-10:].max() < 3 * dev[:10].max() + amp   # and not growing


def test_bad_arguments(random_target):
    target = random_target()
    with pytest.raises(ValueError, match="method must be"):
        integrate("leapfrog", 1.0, 1.0, target)
    with pytest.raises(ValueError, match="substeps"):
        integrate("rk4", 1.0, 1.0, target, 0)
    with pytest.raises(ValueError, match="ks must be > 0"):
        integrate("rk4", -1.0, 1.0, target)
