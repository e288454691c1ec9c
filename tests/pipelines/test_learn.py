import json

import numpy as np
import pytest

from learn_fixtures import TINY_QNN, tiny_pipeline
from pipelines import learn, manifest


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("learn")
    sc, model = tiny_pipeline(out)
    return sc, model, out


def test_train_qnn_trains_both_then_reuses(tiny, monkeypatch):
    sc, model, out = tiny
    first = learn.train_qnn(sc, out, model=model, settings=TINY_QNN, verbose=False)
    assert not first.reused
    man = first.info
    assert set(man["models"]) == {"pca", "cnn"}
    assert man["kind"] == min(man["models"], key=lambda k: man["models"][k]["val_mm"])
    assert all(np.isfinite(v["val_mm"]) and v["val_mm"] > 0 for v in man["models"].values())
    mtime = first.path.stat().st_mtime_ns
    calls = []
    import qnn.train
    monkeypatch.setattr(qnn.train, "train", lambda *a, **k: calls.append(1))
    again = learn.train_qnn(sc, out, model=model, settings=TINY_QNN, verbose=False)
    assert again.reused and again.key == first.key and calls == []
    assert first.path.stat().st_mtime_ns == mtime
    # changed training code is a new key: it trains again
    real = manifest.source_digest
    monkeypatch.setattr(manifest, "source_digest",
                        lambda f: real(f) + ("changed" if str(f).endswith("qnn/models.py") else ""))

    def retrain(*a, **k):
        raise RuntimeError("retrained")
    monkeypatch.setattr(qnn.train, "train", retrain)
    with pytest.raises(RuntimeError, match="retrained"):
        learn.train_qnn(sc, out, model=model, settings=TINY_QNN, verbose=False)
    # a changed setting is a new key: it would retrain
    other = learn.QNNSettings(pca=TINY_QNN.pca, cnn=TINY_QNN.cnn, train={**TINY_QNN.train, "seed": 1})
    assert (manifest.key(manifest.LEARN_VERSION, "h", other.__dict__)
            != manifest.key(manifest.LEARN_VERSION, "h", TINY_QNN.__dict__))


def test_the_qnn_fits_the_sensitivity_where_the_dataset_has_one(tiny, tmp_path):
    import dataclasses
    import pipeline_fakes as fakes
    from pipelines import stages
    sob = learn.QNNSettings(pca=TINY_QNN.pca, cnn=TINY_QNN.cnn, kinds=("pca",),
                            train={**TINY_QNN.train, "sobolev_weight": 1.0})
    sc, model, out = tiny                          # fake physics without a sensitivity: values only, said so
    r = learn.train_qnn(sc, out, model=model, settings=sob, verbose=False)
    assert r.info["sobolev_weight"] == 0.0 and "no sensitivity dd_local" in r.message
    phys = dataclasses.replace(fakes.PHYSICS, sensitivity="pipeline_fakes:sensitivity")
    stages.dataset(sc, tmp_path, workers=0, physics=phys, progress=False)
    r = learn.train_qnn(sc, tmp_path, model=fakes.model(sc, tmp_path), settings=sob, verbose=False)
    assert r.info["sobolev_weight"] == 1.0 and "no sensitivity" not in r.message
    assert np.isfinite(r.info["models"]["pca"]["val_mm"])


def test_fit_springs_fits_train_motion_then_reuses(tiny):
    sc, model, out = tiny
    learn.train_qnn(sc, out, model=model, settings=TINY_QNN, verbose=False)
    first = learn.fit_springs(sc, out, model=model, verbose=False)
    p = learn.load_springs(first.path)
    assert p.ks.shape == (model.mesh.n_surface,) and np.all(p.ks > 0) and np.all(np.isfinite(p.kd))
    # the fit lowers the loss against the QNN target alone on the train motion
    from springs.fit import evaluate
    from qnn.infer import QNN
    m = learn.motion_data(out / sc.name / "dynamics.h5", sc.dynamics.train_motion)
    x_net = learn.qnn_positions(QNN.load(out / sc.name / "qnn" / "qnn.pt"), model, m)
    e_springs = evaluate(p, x_net, m.x_D, 1 / m.fps, m.x_D[0], np.zeros_like(m.x_D[0])).mean()
    e_qnn = np.linalg.norm(x_net - m.x_D, axis=-1).mean()
    assert e_springs < e_qnn
    mtime = first.path.stat().st_mtime_ns
    again = learn.fit_springs(sc, out, model=model, verbose=False)
    assert again.reused and first.path.stat().st_mtime_ns == mtime
    assert json.loads((out / sc.name / "springs.json").read_text())["motion"] == "sweep"


def test_fit_springs_without_train_motion_names_the_fix(tiny):
    import dataclasses
    sc, model, out = tiny
    bare = dataclasses.replace(sc, dynamics=dataclasses.replace(sc.dynamics, train_motion=""))
    with pytest.raises(ValueError, match="train_motion"):
        learn.fit_springs(bare, out, model=model, verbose=False)


def test_step_motion_holds_and_stays_in_limits():
    import pipeline_fakes as fakes
    skel = fakes.skeleton()
    kf = learn.step_motion(skel, 2.0, seed=1)
    t, v = kf.tracks["lower"]
    assert list(kf.tracks) == ["lower"] and len(t) >= 3 and t[-1] <= 2.0
    assert np.all(np.abs(v) <= np.degrees(np.abs(skel.limits[1, :, 1])) + 1e-9)
    assert np.allclose(v[1::2], v[2::2])          # every move is followed by a hold
    assert not np.allclose(learn.step_motion(skel, 2.0, seed=2).tracks["lower"][1][1], v[1])


def test_evaluation_scene_adds_distinct_train_and_test_motions(tmp_path, monkeypatch):
    import dataclasses
    import os
    import pipeline_fakes as fakes
    import tetmesh.build
    from pipelines import poses
    from learn_fixtures import tiny_scene
    sc = tiny_scene("nomotions")
    sc = dataclasses.replace(sc, dynamics=dataclasses.replace(sc.dynamics, train_motion="", test_motion=""))
    monkeypatch.setattr(tetmesh.build, "scene_model", lambda s, out, verbose=True: fakes.model(s, out))
    monkeypatch.setenv("FLESHFORGE_MOTIONS", "")
    ev = learn.evaluation_scene(sc, tmp_path)
    tr, te = ev.dynamics.train_motion, ev.dynamics.test_motion
    assert tr and te and tr != te
    assert str((tmp_path / "nomotions" / "motions").resolve()) in os.environ["FLESHFORGE_MOTIONS"]
    skel = fakes.skeleton()
    a = poses.motion(tr, skel, fps=30.0, seconds=1.0).theta
    b = poses.motion(te, skel, fps=30.0, seconds=1.0).theta
    assert a.shape == b.shape == (30, 2, 3) and np.abs(a - b).max() > 0.05
    # a scene that names both is returned unchanged
    assert learn.evaluation_scene(ev, tmp_path) is ev
