import numpy as np
import pytest

from springs.closed_form import (SERIES_RADIUS, damped_basis, simulate, trajectory_at,
                                 transition)

KS = 50.0
# kd² − 4ks values: both sides of critical damping down to 1e-10, and far from it
DISCRIMINANTS = [-1e4, -190.0, -1e-2, -1e-6, -1e-10, 0.0, 1e-10, 1e-6, 1e-2, 1e4]


def _kd(D, ks=KS):
    return np.sqrt(4.0 * ks + D)


def _state(target, seed=1):
    rng = np.random.default_rng(seed)
    shape = target.c[0].shape
    return target.c[0] + 0.02 * rng.normal(size=shape), rng.normal(size=shape)


@pytest.mark.parametrize("D", DISCRIMINANTS)
def test_matches_solve_ivp(D, ivp, random_target):
    target = random_target(seed=3)
    x0, v0 = _state(target)
    ks = max(KS, -D / 4 + 1.0)           # D = -1e4 needs a stiffer spring (kd² >= 0)
    kd = _kd(D, ks)
    assert abs((kd * kd - 4 * ks) - D) <= 1e-12 * 4 * ks
    traj = simulate(np.full(3, ks), np.full(3, kd), target, x0, v0)
    ref = ivp(ks, kd, target, x0, v0)
    scale = np.abs(ref).max()
    assert np.abs(traj.x - ref).max() <= 1e-10 * scale
    # the start state is carried: motion is not trivially the target
    assert np.abs(traj.x - target.samples).max() > 1e-3


def test_stiff_underdamped_and_mixed_vertices_match_solve_ivp(ivp, random_target):
    target = random_target(n=4, seed=5)
    x0, v0 = _state(target)
    ks = np.array([2500.0, 50.0, 400.0, 1.0])
    kd = np.array([2.0, np.sqrt(200.0), 90.0, 0.0])    # under, critical, over, undamped
    traj = simulate(ks, kd, target, x0, v0)
    ref = ivp(ks, kd, target, x0, v0)
    assert np.abs(traj.x - ref).max() <= 1e-10 * np.abs(ref).max()
    for i in range(4):      # vectorised result equals one vertex at a time
        one = simulate(ks[i:i + 1], kd[i:i + 1], _slice(target, i), x0[i:i + 1], v0[i:i + 1])
        np.testing.assert_allclose(one.x[:, 0], traj.x[:, i], rtol=0, atol=1e-14)


def _slice(target, i):
    from springs.cubic import CubicTarget
    return CubicTarget(target.q[:, i:i + 1], target.a[:, i:i + 1], target.b[:, i:i + 1],
                       target.c[:, i:i + 1], target.dt, target.t0)


@pytest.mark.parametrize("D", [-190.0, 0.0, 1e4])
def test_position_and_velocity_continuous_across_intervals(D, random_target):
    target = random_target(N=5, seed=7)
    x0, v0 = _state(target)
    kd = _kd(D)
    eps = 1e-7
    knots = target.times[1:-1]
    before = trajectory_at(KS, kd, target, knots - eps, x0, v0)
    after = trajectory_at(KS, kd, target, knots + eps, x0, v0)
    at = simulate(KS, kd, target, x0, v0)
    # jumps are O(eps) with the slope the velocity predicts (no reset at knots)
    np.testing.assert_allclose(after.x - before.x, 2 * eps * at.v[1:-1], atol=1e-11)
    assert np.abs(after.v - before.v).max() < 1e-4
    # sub-frame positions integrate to the velocities (central difference inside intervals)
    t = np.linspace(0.004, target.times[-1] - 0.004, 23)
    h = 1e-5
    fd = (trajectory_at(KS, kd, target, t + h, x0, v0).x
          - trajectory_at(KS, kd, target, t - h, x0, v0).x) / (2 * h)
    v = trajectory_at(KS, kd, target, t, x0, v0).v
    assert np.abs(fd - v).max() <= 1e-6 * np.abs(v).max()
    # and sub-frame evaluation at the knots is the recurrence's state
    np.testing.assert_allclose(trajectory_at(KS, kd, target, target.times, x0, v0).x,
                               at.x, atol=1e-12)


def test_regimes_meet_critical_continuously(random_target):
    target = random_target(seed=11)
    x0, v0 = _state(target)
    crit = simulate(KS, _kd(0.0), target, x0, v0).x
    deltas = np.array([1e-2, 1e-4, 1e-6, 1e-8])
    for sign in (+1.0, -1.0):
        gaps = np.array([np.abs(simulate(KS, _kd(sign * d), target, x0, v0).x - crit).max()
                         for d in deltas])
        assert gaps[0] > 1e-9                        # the perturbation is visible...
        ratios = gaps[:-1] / gaps[1:]                # ...and vanishes linearly in D
        np.testing.assert_allclose(ratios, 100.0, rtol=0.05)


@pytest.mark.parametrize("z_edge", [SERIES_RADIUS, -SERIES_RADIUS])
def test_series_and_closed_forms_agree_at_the_switch(z_edge):
    w = 0.1
    ks = 300.0
    # choose kd so that z = (w/2)²(kd² − 4ks) sits just inside / outside |z| = 1
    kd = np.sqrt(4 * ks + 4 * z_edge * np.array([1 - 1e-12, 1 + 1e-12]) / w ** 2)
    b = damped_basis(ks, kd, w)
    for arr in (b.ec, b.es, b.et):
        assert abs(arr[0] - arr[1]) < 1e-12 * abs(arr[0])
    # against the textbook forms away from the series
    r = np.sqrt(abs(z_edge))
    e = np.exp(-0.5 * kd[1] * w)
    C, S = (np.cosh(r), np.sinh(r) / r) if z_edge > 0 else (np.cos(r), np.sin(r) / r)
    np.testing.assert_allclose([b.ec[1], b.es[1], b.et[1]],
                               [e * C, e * S, e * (C - S) / z_edge], rtol=1e-11)


def test_transition_determinant_and_stiff_overdamped_is_finite():
    ks = np.array([10.0, 50.0, 1e6, 1e3])
    kd = np.array([0.0, np.sqrt(200.0), 1e5, 3.0])
    w = 0.2
    f = transition(ks, kd, w)
    # Abel: det F = exp(−kd w)
    np.testing.assert_allclose(f.f11 * f.f22 - f.f12 * f.f21, np.exp(-kd * w), rtol=1e-10,
                               atol=1e-15)
    assert np.all(np.isfinite([f.f11, f.f12, f.f21, f.f22]))
    # stiff, heavily damped spring hugs the target; cosh would overflow here
    assert 0.25 * w * w * (kd[2] ** 2 - 4 * ks[2]) > 1e7


@pytest.mark.parametrize("ks, kd, match", [
    (0.0, 1.0, "ks must be > 0"),
    (-1.0, 1.0, "ks must be > 0"),
    (1.0, -0.1, "kd must be >= 0"),
    (np.nan, 1.0, "non-finite"),
    (np.ones(2), 1.0, r"\(n,\)"),
])
def test_bad_parameters(ks, kd, match, random_target):
    with pytest.raises(ValueError, match=match):
        simulate(ks, kd, random_target())


def test_bad_state(random_target):
    target = random_target()
    with pytest.raises(ValueError, match="x0 must be"):
        simulate(1.0, 1.0, target, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        simulate(1.0, 1.0, target, None, np.full((3, 3), np.inf))
