import numpy as np
import pytest

from qnn.data import DatasetError
from qnn.infer import QNN


@pytest.fixture(scope="module")
def bundles(trained_pca, trained_cnn, bar_data, bar_skin, tmp_path_factory):
    d = tmp_path_factory.mktemp("bundles")
    out = {}
    for r in (trained_pca, trained_cnn):
        q = QNN.from_training(r, bar_data, skin=bar_skin, metrics={"note": "test"})
        out[r.kind] = (q, QNN.load(q.save(d / f"{r.kind}.pt")))
    return out


@pytest.mark.parametrize("kind", ["pca", "cnn"])
def test_checkpoint_round_trips_to_identical_outputs(bundles, bar_data, kind):
    q, q2 = bundles[kind]
    th = bar_data.theta[:7]
    a, b = q.d_local(th), q2.d_local(th)
    assert np.abs(a).max() > 1e-4
    assert np.array_equal(a, b)
    assert np.array_equal(q.x_net(th), q2.x_net(th))
    assert (q2.scene, q2.rig, q2.bones, q2.joints, q2.kind) == (q.scene, q.rig, q.bones, q.joints, q.kind)
    assert q2.model_config == q.model_config and q2.train_config == q.train_config
    assert q2.metrics == {"note": "test"} and q2.code_version == q.code_version
    assert np.array_equal(q2.model.mean.numpy(), q.model.mean.numpy())


@pytest.mark.parametrize("kind", ["pca", "cnn"])
def test_x_net_is_skinning_plus_world_displacement(bundles, bar_data, kind):
    q = bundles[kind][1]
    lbs = np.linalg.norm(bar_data.x_skin - bar_data.x_qs, axis=-1).mean(1)
    idx = np.argsort(lbs)[-5:]                               # the most bent poses
    th = bar_data.theta[idx]
    x = q.x_net(th)
    assert x.shape == (5, bar_data.n_vertices, 3)
    # close to the quasistatic truth, much closer than skinning alone
    e_net = np.linalg.norm(x - bar_data.x_qs[idx], axis=-1).mean()
    e_lbs = np.linalg.norm(bar_data.x_skin[idx] - bar_data.x_qs[idx], axis=-1).mean()
    assert e_net < 0.5 * e_lbs
    # an external transforms callable gives the same answer
    x2 = q.x_net(th, transforms=q.skin.transforms, rest=q.skin.V)
    assert np.allclose(x, x2)


def test_bad_poses_are_refused(bundles):
    q = bundles["pca"][1]
    with pytest.raises(ValueError, match="theta has 3 joints but the model's rig 'procedural-two-bone' has 2"):
        q.d_local(np.zeros((4, 3, 3)))
    bad = np.zeros((4, 2, 3))
    bad[2, 1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN/inf in 1 poses"):
        q.x_net(bad)


def test_dataset_of_another_scene_is_refused(bundles, bar_data):
    from dataclasses import replace
    q = bundles["cnn"][1]
    q.check_dataset(bar_data)
    with pytest.raises(DatasetError, match="scene: dataset is 'arm', model is 'bar-synthetic'"):
        q.check_dataset(replace(bar_data, scene="arm"))
    with pytest.raises(DatasetError, match="rig: dataset is 'default'"):
        q.check_dataset(replace(bar_data, rig="default"))


def test_missing_bundle_says_how_to_fix(tmp_path):
    with pytest.raises(FileNotFoundError, match="train one first"):
        QNN.load(tmp_path / "nope.pt")
