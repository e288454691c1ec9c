import numpy as np
import pytest
import trimesh

from qnn.config import TrainConfig
from qnn.data import DatasetError
from qnn.train import (closed_surface_inside, evaluate, interpenetration_counts, joint_selection,
                       loss_curve_png, pose_split, train)

LOSS_GOAL = 0.03      # normalised L2 loss (targets have unit variance per channel)


def test_split_is_disjoint_seeded_and_80_10_10():
    s = pose_split(200, seed=3)
    assert (len(s.train), len(s.val), len(s.test)) == (160, 20, 20)
    allx = np.concatenate([s.train, s.val, s.test])
    assert len(np.unique(allx)) == 200
    assert np.array_equal(pose_split(200, seed=3).test, s.test)
    assert not np.array_equal(pose_split(200, seed=4).test, s.test)
    with pytest.raises(DatasetError, match="at least 3 poses"):
        pose_split(2)


def test_joint_selection_order_and_errors():
    names, idx = joint_selection(("a", "b", "c"), requested=("c", "a"))
    assert names == ("c", "a") and idx.tolist() == [2, 0]
    assert joint_selection(("a", "b"), dataset_joints=("b",))[1].tolist() == [1]
    with pytest.raises(DatasetError, match=r"joints \['z'\] are not bones"):
        joint_selection(("a", "b"), requested=("z",))


def test_training_drives_the_loss_below_the_goal(trained):
    h = trained.history
    assert h["val"][0] > 10 * LOSS_GOAL           # it started far from the goal
    assert min(h["val"]) < LOSS_GOAL, (trained.kind, min(h["val"]))
    assert h["val"][trained.best_epoch] == min(h["val"])


def test_qnn_beats_skinning_on_held_out_poses(trained, bar_data):
    ev = evaluate(trained.model, bar_data, trained.joint_index, trained.split.test)
    assert ev.frame == "world" and ev.poses == len(trained.split.test)
    assert ev.lbs.mean_mm > 1.0
    assert ev.qnn.mean_mm < 0.3 * ev.lbs.mean_mm, (trained.kind, ev)
    assert ev.qnn.mean_mm <= ev.qnn.p95_mm <= ev.qnn.max_mm


def test_training_is_reproducible_and_stops_early(bar_data):
    from qnn_helpers import SMALL_PCA
    cfg = TrainConfig(max_epochs=400, patience=2, progress=False, batch_size=32, lr=3e-2, seed=5)
    a, b = train(bar_data, "pca", SMALL_PCA, cfg), train(bar_data, "pca", SMALL_PCA, cfg)
    assert a.history["val"] == b.history["val"]
    assert len(a.history["val"]) < 400                 # early stopping fired
    assert len(a.history["val"]) - 1 - a.best_epoch == 2


def test_loss_curve_png(trained, tmp_path):
    p = loss_curve_png(trained.history, tmp_path / "loss.png")
    assert p.stat().st_size > 5000 and p.read_bytes()[:4] == b"\x89PNG"


def test_interpenetration_counts_vertices_inside_a_closed_surface():
    box = trimesh.creation.box(extents=(1, 1, 1))
    pts = np.array([[0.0, 0, 0], [0.2, 0.1, 0], [2, 0, 0]])
    n_box = len(box.vertices)
    X = np.concatenate([box.vertices, pts])[None].repeat(2, 0)
    X[1, n_box:] += np.array([3.0, 0, 0])               # pose 2: points moved out
    counts = interpenetration_counts(X, np.arange(n_box, n_box + 3), closed_surface_inside(box.faces))
    assert counts.tolist() == [2, 0]


def test_divergence_is_reported_with_the_fix(bar_data):
    from qnn_helpers import SMALL_PCA
    with pytest.raises(FloatingPointError, match="lower TrainConfig.lr"):
        train(bar_data, "pca", SMALL_PCA, TrainConfig(max_epochs=5, progress=False, lr=1e30))
