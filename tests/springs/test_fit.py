import numpy as np
import pytest

from springs.closed_form import simulate
from springs.cubic import cubic_target
from springs.fit import (AdamSettings, SpringParams, evaluate, fit_adam, fit_lm, fit_problem,
                        loss_terms, loss_terms_reference, robust_fit, vertex_loss)

DT = 1 / 30


def _motion(N, n, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(N) * DT
    amp = rng.uniform(0.02, 0.1, (n, 3))
    fr = rng.uniform(0.5, 3.0, (n, 3))
    ph = rng.uniform(0, 6, (n, 3))
    return rng.normal(size=(n, 3)) + amp * np.sin(2 * np.pi * fr * t[:, None, None] + ph)


def _truth(n, seed):
    rng = np.random.default_rng(seed)
    return (np.exp(rng.uniform(np.log(30), np.log(3000), n)),
            np.exp(rng.uniform(np.log(1), np.log(100), n)))


def _data(N=45, n=24, seed=0):
    x_net = _motion(N, n, seed)
    ks, kd = _truth(n, seed + 100)
    x_D = simulate(ks, kd, cubic_target(x_net, DT)).x
    return x_net, x_D, ks, kd


def test_gradient_and_gauss_newton_match_finite_differences():
    x_net, x_D, ks, kd = _data(N=30, n=5)
    rng = np.random.default_rng(3)
    x_D = x_D + 1e-3 * rng.normal(size=x_D.shape)
    prob = fit_problem(x_net, x_D, DT)
    theta = np.stack([np.log(ks) + 0.3, np.log(kd) - 0.2], 1)
    t = loss_terms(prob, theta)
    assert np.abs(t.gradient).min() > 1e-8
    h = 1e-5
    for j in range(2):
        e = np.zeros_like(theta)
        e[:, j] = h
        fd = (vertex_loss(prob, theta + e) - vertex_loss(prob, theta - e)) / (2 * h)
        np.testing.assert_allclose(t.gradient[:, j], fd, rtol=1e-6)
    # Gauss-Newton blocks are symmetric positive definite
    np.testing.assert_allclose(t.hessian[:, 0, 1], t.hessian[:, 1, 0])
    assert np.all(np.linalg.eigvalsh(t.hessian) > 0)


def test_fused_kernel_matches_numpy_reference():
    x_net, x_D, ks, kd = _data(N=25, n=9, seed=2)
    kd[:3] = np.sqrt(4 * ks[:3]) * np.array([1.0, 1 + 1e-10, 1 - 1e-10])   # at critical
    rng = np.random.default_rng(8)
    w = rng.uniform(0, 1, 25)
    prob = fit_problem(x_net, x_D + 1e-3 * rng.normal(size=x_D.shape), DT, frame_weights=w)
    theta = np.stack([np.log(ks) + 0.1, np.log(kd)], 1)
    ref = loss_terms_reference(prob, theta)
    fused = loss_terms(prob, theta)
    assert np.abs(ref.gradient).min() > 1e-8
    np.testing.assert_allclose(fused.loss, ref.loss, rtol=1e-12)
    np.testing.assert_allclose(fused.gradient, ref.gradient, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(fused.hessian, ref.hessian, rtol=1e-10, atol=1e-14)
    idx = np.array([7, 2])
    sub = loss_terms(prob, theta[idx], idx)
    np.testing.assert_allclose(sub.gradient, ref.gradient[idx], rtol=1e-12)
    np.testing.assert_allclose(vertex_loss(prob, theta[idx], idx), ref.loss[idx], rtol=1e-12)


def test_lm_recovers_known_parameters():
    x_net, x_D, ks, kd = _data()
    res = fit_lm(x_net, x_D, DT)
    assert res.converged and res.method == "lm"
    assert res.loss_history[0] > 1e3 * max(res.loss, 1e-30)   # the grid start was not the answer
    np.testing.assert_allclose(res.params.ks, ks, rtol=1e-6)
    np.testing.assert_allclose(res.params.kd, kd, rtol=1e-6)
    assert np.all(np.diff(res.loss_history) <= 1e-15)          # monotone: LM only accepts descent


def test_adam_recovers_known_parameters():
    x_net, x_D, ks, kd = _data(N=40, n=8, seed=5)
    init = SpringParams(ks=ks * 1.6, kd=kd / 1.5)
    res = fit_adam(x_net, x_D, DT, init=init,
                   settings=AdamSettings(lr=0.05, max_iter=1500, lr_decay=0.998))
    assert res.method == "adam"
    assert res.loss < 1e-6 * res.loss_history[0]
    np.testing.assert_allclose(res.params.ks, ks, rtol=2e-2)
    np.testing.assert_allclose(res.params.kd, kd, rtol=5e-2)


def test_robust_fit_drops_corrupted_frames():
    x_net, x_D, ks, kd = _data(N=40, n=12, seed=7)
    bad = np.array([9, 17, 30, 35])
    x_bad = x_D.copy()
    x_bad[bad] += 0.05                         # a 'badly converged collision' on whole frames
    plain = fit_lm(x_net, x_bad, DT)
    rob = robust_fit(x_net, x_bad, DT, drop=0.1)
    assert set(np.flatnonzero(~rob.kept)) == set(bad)
    err_plain = np.abs(np.log(plain.params.ks / ks)).max()
    err_rob = np.abs(np.log(rob.refit.params.ks / ks)).max()
    assert err_plain > 1e-2
    assert err_rob < 1e-6


def test_fit_on_one_motion_evaluate_on_another(tmp_path):
    x_net, x_D, ks, kd = _data(N=40, n=10, seed=9)
    res = fit_lm(x_net, x_D, DT)
    other = _motion(50, 10, seed=123)
    other_D = simulate(ks, kd, cubic_target(other, DT)).x
    err = evaluate(res.params, other, other_D, DT)
    assert err.shape == (50,)
    assert err.max() < 1e-8
    wrong = evaluate(SpringParams(ks=ks * 2, kd=kd), other, other_D, DT)
    assert wrong.max() > 1e-4
    path = tmp_path / "springs.npz"
    res.params.save(path)
    back = SpringParams.load(path)
    np.testing.assert_array_equal(back.ks, res.params.ks)
    np.testing.assert_array_equal(back.kd, res.params.kd)
    np.testing.assert_allclose(back.discriminant, kd_sq(back) - 4 * back.ks)


def kd_sq(p):
    return p.kd * p.kd


def test_bad_inputs(tmp_path):
    x_net, x_D, ks, kd = _data(N=10, n=3)
    with pytest.raises(ValueError, match="must match x_net"):
        fit_lm(x_net, x_D[:-1], DT)
    with pytest.raises(ValueError, match="frame_weights"):
        fit_lm(x_net, x_D, DT, frame_weights=np.zeros(10))
    with pytest.raises(ValueError, match="vertices"):
        fit_lm(x_net, x_D, DT, init=SpringParams(ks=np.ones(2), kd=np.ones(2)))
    with pytest.raises(ValueError, match="ks must be > 0"):
        SpringParams(ks=np.array([1.0, 0.0]), kd=np.ones(2))
    with pytest.raises(ValueError, match="kd must be >= 0"):
        SpringParams(ks=np.ones(2), kd=np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="non-finite"):
        fit_lm(x_net, np.where(x_D > 0, np.nan, x_D), DT)
    with pytest.raises(ValueError, match="drop"):
        robust_fit(x_net, x_D, DT, drop=1.0)
    np.savez(tmp_path / "x.npz", ks=np.ones(2))
    with pytest.raises(ValueError, match="lacks"):
        SpringParams.load(tmp_path / "x.npz")


def test_lm_step_is_zero_where_the_2x2_system_is_singular():
    import warnings
    from springs.fit import _solve2x2
    H = np.array([[[2.0, 0.5], [0.5, 1.0]], [[0.0, 0.0], [0.0, 0.0]], [[1.0, 1.0], [1.0, 1.0]]])
    g = np.array([[1.0, -2.0], [3.0, 4.0], [1.0, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")                      # no divide-by-zero warning either
        d = _solve2x2(H, g)
    np.testing.assert_allclose(d[0], -np.linalg.solve(H[0], g[0]), rtol=1e-14)
    assert np.array_equal(d[1:], np.zeros((2, 2)))
