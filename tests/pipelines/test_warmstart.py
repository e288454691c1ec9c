"""Wave warm starts: solve order, wave sizes, the displacement predictor."""
import numpy as np
import pytest

import pipeline_fakes as fakes
from pipelines.tasks import local_displacement, skin_frames, start_from_displacement, warm_start
from pipelines.warmstart import (MAX_GRADIENT_POSES, SEED, DisplacementPredictor, history_digest, plan,
                                 solve_order, wave_starts, waves)
from tetmesh.scene import parse


def test_solve_order_goes_inside_out():
    th = np.random.default_rng(1).uniform(-1, 1, size=(60, 2, 3))
    o = solve_order(th)
    assert sorted(o.tolist()) == list(range(60))
    r = np.linalg.norm(th.reshape(60, -1), axis=1)[o]
    assert np.all(np.diff(r) >= 0) and o[0] == int(np.argmin(r[np.argsort(o)]))
    assert len(solve_order(np.zeros((0, 2, 3)))) == 0


def test_waves_double_from_the_seed_and_count_reused_samples():
    sizes = [len(w) for w in waves(np.arange(100), 0, 8)]
    assert sizes == [8, 8, 16, 32, 36]
    assert [len(w) for w in waves(np.arange(100), 50, 8)] == [50, 50]   # a resumed run
    assert np.array_equal(np.concatenate(waves(np.arange(30), 0, 8)), np.arange(30))
    assert waves(np.arange(0), 0, 8) == []
    assert [len(w) for w in waves(np.arange(100), 0, 8, growth=1.5)] == [8, 8, 8, 12, 18, 27, 19]
    assert [len(w) for w in waves(np.arange(40), 20, 8, growth=1.5)] == [10, 15, 15]   # resumed
    with pytest.raises(ValueError, match="growth"):
        waves(np.arange(10), 0, 8, growth=1.0)


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    sc = parse({"name": "fakebar", "poses": {"random": 0, "joints": ["lower"]}})
    return fakes.model(sc, tmp_path_factory.mktemp("fake"))


def _poses(n, seed):
    th = np.zeros((n, 2, 3))
    th[:, 1] = np.random.default_rng(seed).uniform(-0.8, 0.8, size=(n, 3))
    return th


def test_predictor_interpolates_the_local_displacement_field(fake):
    train, test = _poses(40, 0), _poses(10, 1)
    sol = np.stack([fakes._target(fake, t)[1] for t in train])
    p = DisplacementPredictor(train, _local(fake, train, sol))
    assert list(p.columns) == [3, 4, 5]                  # only the angles that vary
    # at a solved pose it returns that solution
    x_back = start_from_displacement(fake, train[3], p.predict(train[3:4])[0])
    assert np.abs(x_back - sol[3]).max() < 1e-8
    # between solved poses it is far closer than carrying the nearest neighbour's displacement
    err_p, err_nn, err_skin = [], [], []
    for t in test:
        truth = fakes._target(fake, t)[1]
        j = int(np.argmin(np.linalg.norm((train - t).reshape(40, -1), axis=1)))
        err_p.append(np.abs(start_from_displacement(fake, t, p.predict(t[None])[0]) - truth).max())
        err_nn.append(np.abs(warm_start(fake, t, train[j], sol[j]) - truth).max())
        err_skin.append(np.abs(skin_frames(fake, t)[0] - truth).max())
    assert np.median(err_nn) > 1e-4                        # the field is not trivial
    assert np.median(err_p) < 0.2 * np.median(err_nn) and np.median(err_p) < 0.1 * np.median(err_skin)


def test_predictor_declines_with_too_few_poses(fake):
    th = _poses(6, 2)                                      # 3 varying angles need >= 7 poses
    more = np.concatenate([th, _poses(4, 3)])
    D = _local(fake, more, np.stack([fakes._target(fake, t)[1] for t in more]))
    assert DisplacementPredictor(th, D[:6]).predict(th[:1]) is None
    assert DisplacementPredictor(th[:0], D[:0]).predict(th[:1]) is None
    assert DisplacementPredictor(more, D).predict(th[:1]) is not None


def _local(model, thetas, xs):
    return np.stack([local_displacement(model, t, x) for t, x in zip(thetas, xs)])


def _field(th, N=40, seed=2):
    """A smooth nonlinear (N, 3) field of 4 angles and its exact gradient (4, N, 3)."""
    rng = np.random.default_rng(seed)
    a, B, C = rng.standard_normal((N * 3,)), rng.standard_normal((4, N * 3)), rng.standard_normal((4, N * 3))
    t = th.reshape(len(th), -1)[:, :4]
    D = a + t @ B + np.sin(t) @ C
    J = B[None] + np.cos(t)[:, :, None] * C[None]
    return D.reshape(len(th), N, 3), J.reshape(len(th), 4, N, 3)


def test_gradient_enhanced_predictor_is_exact_on_linear_fields_and_better_on_smooth_ones():
    rng = np.random.default_rng(4)
    th = np.zeros((60, 3, 3))
    th[:, :2].reshape(60, -1)[:, :4] = rng.uniform(-1, 1, (60, 4))      # angles 0-3 vary
    cols = np.arange(4)
    # a linear field: reproduced exactly from two poses (the linear tail + pseudo-points)
    rngl = np.random.default_rng(5)
    a, B = rngl.standard_normal(30), rngl.standard_normal((4, 30))
    lin = (a + th.reshape(60, -1)[:, :4] @ B).reshape(60, 10, 3)
    g = [(B.reshape(4, 10, 3), cols)] * 2
    p = DisplacementPredictor(th[:2], lin[:2], gradients=g)
    assert p.gradient_enhanced and np.abs(p.predict(th[10:20]) - lin[10:20]).max() < 1e-8
    assert DisplacementPredictor(th[:2], lin[:2]).predict(th[10:20]) is None   # no plain fit from 2
    # a smooth nonlinear field from 24 poses: the gradients cut the error (0.031 against 0.055)
    D, J = _field(th)
    err = {}
    for ge in (False, True):
        grads = [(J[i], cols) for i in range(24)] if ge else None
        pr = DisplacementPredictor(th[:24], D[:24], min_per_dim=1, gradients=grads).predict(th[30:])
        err[ge] = float(np.sqrt(((pr - D[30:]) ** 2).mean()))
    assert err[True] < 0.7 * err[False], err
    # a pose without a gradient enters with its value; the others' gradients still count
    grads = [(J[i], cols) for i in range(24)]
    grads[3] = None
    one = DisplacementPredictor(th[:24], D[:24], min_per_dim=1, gradients=grads)
    miss = float(np.sqrt(((one.predict(th[30:]) - D[30:]) ** 2).mean()))
    assert one.gradient_enhanced and miss < 0.7 * err[False] and abs(miss - err[True]) < 0.2 * err[True], (miss, err)
    assert not DisplacementPredictor(th[:12], D[:12], min_per_dim=1, gradients=[None] * 12).gradient_enhanced
    # a gradient of another mesh (stale store) is an error that names the fix
    bad = [(J[i][:, :-1], cols) for i in range(12)]
    with pytest.raises(ValueError, match="another mesh"):
        DisplacementPredictor(th[:12], D[:12], gradients=bad)


def test_plan_is_a_continuation_from_rest_then_growing_waves():
    th = np.random.default_rng(2).uniform(-1, 1, size=(40, 2, 3))
    g = plan(th)
    assert [len(w) for w in g] == [1] * SEED + [8, 8, 12, 4]
    assert np.array_equal(np.concatenate(g), solve_order(th))
    assert [w.tolist() for w in plan(th)] == [w.tolist() for w in g]      # nothing else enters
    assert plan(np.zeros((0, 2, 3))) == []


def test_history_digest_is_a_function_of_the_set_of_keys():
    assert history_digest(["b", "a"]) == history_digest(["a", "b", "a"]) != history_digest(["a"])
    assert history_digest([]) != history_digest([""])


def test_wave_starts_skin_then_neighbour_then_prediction(fake):
    wave = _poses(3, 7)
    starts, src = wave_starts(wave, np.zeros((0, 2, 3)), np.zeros((0, 45, 3)), [])
    assert src == ["skin"] * 3 and starts == [None] * 3
    hist = _poses(3, 8)
    D = np.stack([local_displacement(fake, t, fakes.solve(fake, t)[0]) for t in hist])
    starts, src = wave_starts(wave, hist, D, [None] * 3)       # 3 poses: too few to fit 3 angles
    near = np.argmin(np.linalg.norm(wave.reshape(3, 1, -1) - hist.reshape(1, 3, -1), axis=2), axis=1)
    assert src == ["neighbour"] * 3
    for s, j in zip(starts, near):
        np.testing.assert_array_equal(s, D[j].astype(np.float32))
    hist = _poses(20, 9)
    D = np.stack([local_displacement(fake, t, fakes.solve(fake, t)[0]) for t in hist])
    starts, src = wave_starts(wave, hist, D, [None] * 20)
    assert src == ["predicted"] * 3 and all(s.dtype == np.float32 and s.shape == (45, 3) for s in starts)


def test_starts_use_the_sampled_angles_when_motion_frames_move_others():
    # 40 random poses over the 4 sampled angles, then 6 frames of a motion that also moves 8
    # angles the random poses hold at zero (and the field does not depend on): a fit over every
    # varying angle has 6 poses to place 12 new directions and extrapolates far outside the data
    rng = np.random.default_rng(7)
    th = np.zeros((60, 4, 3))
    th.reshape(60, -1)[:, :4] = rng.uniform(-1, 1, (60, 4))
    clip = th[40:].reshape(20, -1)
    clip[:, 4:12] = np.linspace(0, 1, 20)[:, None] * rng.uniform(-1, 1, 8)[None] + 0.05 * rng.standard_normal((20, 8))
    D, J = _field(th)
    cols = np.arange(4)
    hist = np.r_[0:40, 40:60:3]
    test = np.setdiff1d(np.arange(40, 60), hist)
    grads = [(J[i], cols) for i in hist]
    starts, src = wave_starts(th[test], th[hist], D[hist], grads, max_gradient_poses=len(hist))
    err = np.abs(np.stack(starts) - D[test]).max(axis=(1, 2))
    skin = np.abs(D[test]).max(axis=(1, 2))
    assert src == ["predicted"] * len(test) and np.all(err < 0.3 * skin), (err, skin)
    # over every varying angle (what the stage did before) the same history extrapolates badly
    every = DisplacementPredictor(th[hist], D[hist], gradients=grads).predict(th[test])
    assert np.abs(every - D[test]).max(axis=(1, 2)).max() > skin.max()        # worse than no start
    # the explicit columns give the same fit (every history pose's gradients)
    same = DisplacementPredictor(th[hist], D[hist], gradients=grads, columns=cols).predict(th[test])
    assert np.allclose(same, np.stack(starts), atol=1e-6)
    # the gradients of only the 8 history poses nearest the wave: still far closer than the skin
    few, _ = wave_starts(th[test], th[hist], D[hist], grads, max_gradient_poses=8)
    err8 = np.abs(np.stack(few) - D[test]).max(axis=(1, 2))
    assert np.all(err8 < 0.5 * skin) and not np.allclose(np.stack(few), np.stack(starts), atol=1e-6)
    # the default takes the MAX_GRADIENT_POSES nearest, fewer than this history's
    assert MAX_GRADIENT_POSES < len(hist)
    capped, _ = wave_starts(th[test], th[hist], D[hist], grads)
    assert np.all(np.abs(np.stack(capped) - D[test]).max(axis=(1, 2)) < 0.3 * skin)


def test_skin_frames_are_the_polar_rotations_and_fall_back_to_the_svd_for_a_reflecting_blend(fake):
    from types import SimpleNamespace as NS
    from tetmesh.skinning import polar_rotations
    th = _poses(1, 4)[0]
    T = fake.skin_transforms(th[None])[0]
    xs, R = skin_frames(fake, th)
    assert np.abs(R - polar_rotations(T[:, :, :3])).max() < 1e-12 and np.abs(R - np.eye(3)).max() > 1e-3
    flipped = T.copy()
    flipped[0, :, :3] = np.diag([1.0, 1.0, -1.0])          # det < 0: no rotation by Newton's iteration
    odd = NS(skin_transforms=lambda t: flipped[None], mesh=fake.mesh)
    _, R2 = skin_frames(odd, th)
    np.testing.assert_array_equal(R2, polar_rotations(flipped[:, :, :3]))
    assert np.linalg.det(R2[0]) == pytest.approx(1.0)
