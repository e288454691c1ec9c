"""Active pose selection in the dataset stage: the criterion on a synthetic ensemble, and runs
on the fake physics that must choose the same poses and write the same file bit for bit on 0
and 2 workers and after a kill and resume, choosing where the fake has a rough pose range."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import pipeline_fakes as fakes
from pipelines import stages
from pipelines.active import ACTIVE_FROM, Ensemble, disagreement, most_disputed, one_torch_thread
from pipelines.warmstart import plan
from tetmesh.scene import parse
from test_resume import assert_same_file

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
SCENE = {"name": "fakebar", "poses": {"random": 48, "joints": ["lower"], "seed": 5, "select": "active"}}
ROUGH = [0.0, 3.0, 12.0]             # a ripple of the sag where the elbow's x angle is > 0
FAKE = {"sleep": 0.0, "rough": ROUGH}
ENSEMBLE = dict(pca={"components": 4, "hidden": [32]},
                train={"max_epochs": 60, "patience": 10, "batch_size": 8, "seed": 0})
SCRIPT = f"""
import sys
sys.path[:0] = [{str(REPO)!r}, {str(HERE)!r}]
from pathlib import Path
import pipeline_fakes as fakes
from pipelines import stages
from pipelines.active import Ensemble
from tetmesh.scene import parse
if __name__ == "__main__":
    stages.dataset(parse({SCENE!r}), Path(sys.argv[1]), workers=2, physics=fakes.PHYSICS, progress=False,
                   chunk=3, ensemble=Ensemble(**{ENSEMBLE!r}))
"""


def _run(out: Path, workers=0, fake=FAKE, **kw):
    out.mkdir(parents=True, exist_ok=True)
    (out / "fake.json").write_text(json.dumps(fake))
    return stages.dataset(parse(SCENE), out, workers=workers, physics=fakes.PHYSICS, progress=False,
                          ensemble=Ensemble(**ENSEMBLE), **kw)


def _read(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return {k: f[k][()] for k in ("theta", "stats/wave", "sample_id", "stats/disagreement")} \
            | {"selection": json.loads(f.attrs["selection"])}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    r = _run(tmp_path_factory.mktemp("active"))
    assert r.complete and r.computed == 48 and "2 active wave(s)" in r.message
    return r.path


# --- the criterion ---------------------------------------------------------

def test_disagreement_is_the_mean_over_vertices_of_the_members_spread():
    """Members at mean - s u, mean, mean + s u (u a unit vector per vertex): the population
    std per vertex is s sqrt(2/3) along u, so a candidate's disagreement is that, averaged over
    its vertices; the ranking is by it, largest first, ties by index."""
    rng = np.random.default_rng(0)
    C, n = 5, 7
    s = np.array([[1.0] * n, [3.0] * n, [0.5] * n, [3.0] * n, np.linspace(0, 4, n)])      # (C, n) spreads
    u = rng.standard_normal((C, n, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    mean = rng.standard_normal((C, n, 3))
    preds = np.stack([mean + a * s[..., None] * u for a in (-1.0, 0.0, 1.0)])        # (3, C, n, 3)
    np.testing.assert_allclose(disagreement(preds), s.mean(axis=1) * np.sqrt(2 / 3), rtol=1e-12)
    assert most_disputed(preds, 3).tolist() == [1, 3, 4]          # 3 and 3 tie: the first index wins
    assert most_disputed(preds, 10).tolist() == [1, 3, 4, 0, 2]
    assert disagreement(np.repeat(mean[None], 3, axis=0)).max() < 1e-15   # agreeing members: no dispute


def test_the_ensemble_runs_on_one_torch_thread_and_restores_the_callers():
    import torch
    before, state = torch.get_num_threads(), torch.random.get_rng_state()
    with one_torch_thread():
        assert torch.get_num_threads() == 1
        torch.rand(3)
    assert torch.get_num_threads() == before and torch.equal(torch.random.get_rng_state(), state)


# --- the stage -------------------------------------------------------------

def test_active_waves_follow_the_inside_out_ones_and_store_why(reference):
    d = _read(reference)
    pool = stages.poses.training_poses(parse(SCENE), fakes.skeleton(), random=4 * 48)
    np.testing.assert_array_equal(d["theta"], pool[d["sample_id"]])
    first = np.concatenate([g for g in plan(pool[:48])])[:ACTIVE_FROM]       # the order mode's first poses
    initial = d["stats/disagreement"] != d["stats/disagreement"]              # NaN: not actively chosen
    assert sorted(d["sample_id"][initial].tolist()) == sorted(first.tolist())
    act = ~initial
    assert act.sum() == 48 - ACTIVE_FROM and (d["stats/wave"][act] >= 10).all()
    assert (d["stats/disagreement"][act] > 0).all()
    assert d["selection"]["select"] == "active" and d["selection"]["pool"] == 192
    # the active poses are not the order mode's next ones: most come from the extra draws
    order = np.concatenate(plan(pool[:48]))
    assert len(set(d["sample_id"][act]) & set(order[ACTIVE_FROM:])) < 8


def _first_active_share(d: dict) -> float:
    """The share of the first active wave's poses inside the rough range."""
    first = d["stats/wave"] == d["stats/wave"][d["stats/disagreement"] == d["stats/disagreement"]].min()
    return float(np.mean(d["theta"][first, 1, 0] > ROUGH[0]))


def test_the_first_active_wave_goes_to_the_rough_pose_range(reference):
    """About half the pool lies in the rough range; the first active wave is all there (the
    next ones, with that range sampled, turn to the corners the inside-out waves left out)."""
    pool = stages.poses.training_poses(parse(SCENE), fakes.skeleton(), random=4 * 48)
    share = float(np.mean(pool[:, 1, 0] > ROUGH[0]))
    assert _first_active_share(_read(reference)) > 0.9 and share < 0.6


def test_a_smooth_fake_does_not_choose_that_range(tmp_path):
    """The choice follows the feature: without it the same run does not crowd into that range."""
    assert _first_active_share(_read(_run(tmp_path, fake=dict(FAKE, rough=None)).path)) < 0.6


def test_active_run_on_two_workers_writes_the_same_file(tmp_path, reference):
    r = _run(tmp_path, workers=2, chunk=2)
    assert r.computed == 48
    assert_same_file(r.path, reference)
    again = _run(tmp_path)                      # the choices are kept: nothing is trained again
    assert again.computed == 0 and again.message.startswith("reused 48/48")


def _kill_when(tmp_path, name: str, ready) -> Path:
    out = tmp_path / name
    out.mkdir()
    (out / "fake.json").write_text(json.dumps(dict(FAKE, sleep=0.05)))
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(out)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    q = out / "fakebar" / "quasistatic"
    t0 = time.time()
    while not ready(len(list((q / "samples").glob("*.npz"))) if (q / "samples").exists() else 0,
                    len(list((q / "selection").glob("*.json"))) if (q / "selection").exists() else 0):
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.time() - t0 < 180, "the kill point was not reached within 180 s"
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return out


# while the first ensemble trains (every inside-out sample stored, no choice yet), right after
# the first choice is stored, in the middle of the second active wave
POINTS = {"training_the_first_ensemble": lambda n, s: n >= ACTIVE_FROM and s == 0,
          "first_choice_stored": lambda n, s: s >= 1,
          "mid_second_active_wave": lambda n, s: n >= 40}


@pytest.mark.parametrize("point", POINTS)
def test_sigkill_then_resume_chooses_and_writes_the_same(tmp_path, reference, point):
    out = _kill_when(tmp_path, point, POINTS[point])
    done = len(list((out / "fakebar" / "quasistatic" / "samples").glob("*.npz")))
    assert done < 48 and not (out / "fakebar" / "quasistatic.h5").exists()
    r = _run(out)
    assert r.complete and r.reused == done and r.computed == 48 - done
    assert_same_file(r.path, reference)
    assert stages.validate(parse(SCENE), out).ok
