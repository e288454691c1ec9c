"""Active selection: the spread is the members' standard deviation, it grows away from the
solved poses, the selection is reproducible on any torch thread count, ties go by index."""
import numpy as np
import torch

from qnn.active import disagreement, ensemble_predictions, member_splits, most_disputed, spread
from qnn.config import TrainConfig
from qnn.data import load_quasistatic
from qnn.synthetic import bar_dataset

PCA = {"components": 8, "hidden": [32, 32]}
TRAIN = TrainConfig(max_epochs=80, patience=15, batch_size=16, lr=3e-3, progress=False)


def test_spread_is_the_mean_norm_of_the_members_standard_deviation():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(4, 5, 3))
    a = np.array([0.0, 1.0, 2.0, 3.0])                 # per-candidate half-spread along x
    off = np.zeros((4, 5, 3))
    off[..., 0] = a[:, None]
    p = np.stack([base + off, base - off])             # two members, +-a: std = a on every vertex
    np.testing.assert_allclose(spread(p), a, atol=1e-12)
    p[0, 2, 0] += np.array([0.0, 0.0, 2.0])            # one vertex of candidate 2 moves by 2 in z: std (0, 0, 1)
    np.testing.assert_allclose(spread(p)[2], (4 * 2.0 + np.hypot(2.0, 1.0)) / 5, atol=1e-12)


def test_most_disputed_takes_the_largest_first_and_breaks_ties_by_index():
    s = np.array([0.1, 0.5, 0.3, 0.5, 0.0])
    assert most_disputed(s, 3).tolist() == [1, 3, 2]
    assert most_disputed(s, 9).tolist() == [1, 3, 2, 0, 4]
    assert most_disputed(s, 0).tolist() == []


def test_member_splits_hold_out_their_own_poses():
    sp = member_splits(20, 3)
    for s in sp:
        assert len(s.val) == 3 and len(s.train) == 17 and not set(s.val) & set(s.train)
    assert len({tuple(s.val) for s in sp}) == 3


def test_members_disagree_more_away_from_the_solved_poses(tmp_path):
    data = load_quasistatic(bar_dataset(tmp_path / "bar.h5", poses=400, resolution=10))
    bend = np.abs(data.theta[:, 1, 1:]).max(axis=1)
    near, far = np.flatnonzero(bend < 0.45), np.flatnonzero(bend > 0.9)
    trained, inside = near[:24], near[24:36]
    s = disagreement(data.subset(trained), data.theta[np.r_[inside, far[:12]]], PCA, TRAIN)
    assert s[12:].mean() > 1.5 * s[:12].mean()           # extrapolated bends are where the data is missing
    pick = most_disputed(s, 12)
    assert (pick >= 12).sum() >= 10


def test_the_ensemble_is_the_same_on_any_thread_count(tmp_path):
    data = load_quasistatic(bar_dataset(tmp_path / "bar.h5", poses=40, resolution=8))
    cand = data.theta[20:]
    torch.set_num_threads(2)
    a = ensemble_predictions(data.subset(np.arange(20)), cand, PCA, TRAIN)
    torch.set_num_threads(1)
    b = ensemble_predictions(data.subset(np.arange(20)), cand, PCA, TRAIN)
    assert a.shape == (3, 20, data.n_vertices, 3)
    np.testing.assert_array_equal(a, b)
    assert spread(a).min() > 0
