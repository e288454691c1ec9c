"""The dataset stage's active selection: it solves the budget, its first waves are the spread
run's, a selected wave is the recorded ensemble choice, and a lost record is chosen again the
same (so a run that crashed mid-selection resumes to the uninterrupted file)."""
import json
import shutil

import h5py
import numpy as np
import pytest

import pipeline_fakes as fakes
from pipelines import stages
from pipelines.store import SampleStore
from pipelines.warmstart import SEED
from test_resume import assert_same_file
from tetmesh.scene import parse


def scene(select="active", n=24, candidates=3):
    return parse({"name": "fakebar", "poses": {"random": n, "joints": ["lower"], "seed": 3, "select": select,
                                               "candidates": candidates}})


def run(sc, out, **kw):
    kw.setdefault("workers", 0)
    return stages.dataset(sc, out, physics=fakes.PHYSICS, progress=False, **kw)


def _ids(path):
    with h5py.File(path, "r") as f:
        return f["sample_id"][()], f["theta"][()]


@pytest.fixture(scope="module")
def active(tmp_path_factory):
    out = tmp_path_factory.mktemp("active")
    r = run(scene(), out)
    assert r.complete and r.computed == 24
    return out, r.path


def test_the_budget_is_solved_from_the_pool_with_the_spread_runs_first_waves(active, tmp_path):
    out, path = active
    ids, theta = _ids(path)
    spread_ids, spread_theta = _ids(run(scene("spread"), tmp_path).path)
    assert np.array_equal(spread_ids, np.arange(24))
    assert len(ids) == 24 and len(set(ids)) == 24 and ids.max() < 72
    pool = stages.training_thetas(scene(), fakes.model(scene(), out), out / "fakebar", random=72)
    np.testing.assert_array_equal(theta, pool[ids])
    np.testing.assert_array_equal(pool[:24], spread_theta)           # prefix-stable draws: the spread poses
    first = np.concatenate(stages.quasistatic.wave_plan(pool, np.arange(24), "active")[0])
    assert len(first) == SEED + 8 and set(first) <= set(ids)
    recs = [json.loads(p.read_text()) for p in (out / "fakebar" / "quasistatic" / "selection").glob("*.json")]
    assert len(recs) == 1 and recs[0]["criterion"] == "ensemble disagreement"
    assert recs[0]["trained_on"] == 16 and recs[0]["candidates"] == 72 - 16
    assert sorted(recs[0]["poses"]) == sorted(set(ids) - set(first))
    d = recs[0]["disagreement_mm"]
    assert all(a >= b for a, b in zip(d, d[1:])) and d[-1] > 0      # the most disputed first


def test_a_recorded_choice_is_reused_and_a_lost_or_garbled_one_is_chosen_again_the_same(active, tmp_path, monkeypatch):
    src, path = active
    rec = json.loads(next((src / "fakebar" / "quasistatic" / "selection").glob("*.json")).read_text())
    for case in ("recorded", "lost", "garbled"):
        out = tmp_path / case
        shutil.copytree(src, out)
        store = SampleStore(out / "fakebar" / "quasistatic")
        (out / "fakebar" / "quasistatic.h5").unlink()
        ids, _ = _ids(path)
        sel = [k for k in store.stored_keys() if int(store.load(k)["stats"]["sample_id"]) in rec["poses"]]
        assert len(sel) == 8
        for k in sel[:3]:                             # a crash in the selected wave: three not stored
            store.path(k).unlink()
        sel_dir = out / "fakebar" / "quasistatic" / "selection"
        if case == "lost":                            # and the crash came before the choice was written
            shutil.rmtree(sel_dir)
        elif case == "garbled":                       # a record that is not k new poses is chosen again
            next(sel_dir.glob("*.json")).write_text(json.dumps({"poses": [0, 0, 1, 2, 3, 4, 5, 6]}))
        else:                                         # a recorded choice does not train again
            import qnn.active
            monkeypatch.setattr(qnn.active, "disagreement", lambda *a, **k: pytest.fail("trained again"))
        r = run(scene(), out)
        assert r.complete and r.computed == 3 and r.reused == 21
        assert_same_file(r.path, path)
        monkeypatch.undo()


def test_too_few_solved_poses_fall_back_to_inside_out(tmp_path):
    (tmp_path / "fake.json").write_text(json.dumps({"fail_above": -10.0}))    # nothing converges
    r = run(scene(n=20), tmp_path)
    assert r.failed == 20 and r.complete
    rec = [json.loads(p.read_text()) for p in (tmp_path / "fakebar" / "quasistatic" / "selection").glob("*.json")]
    assert rec and all(x["criterion"].startswith("inside out") and x["disagreement_mm"] is None for x in rec)


def test_two_workers_train_the_ensemble_to_the_same_choice(active, tmp_path):
    _, path = active
    r = run(scene(), tmp_path, workers=2)
    assert r.complete and r.computed == 24
    assert_same_file(r.path, path)
