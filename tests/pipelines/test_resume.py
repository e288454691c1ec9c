"""kill -9 a generation run at several points, resume it, compare with an uninterrupted run;
the same comparison across worker counts. The fake solver is bistable (a start from the skin
lands in another equilibrium), so a pose that got another kind of start shows; and every array
is compared bit for bit, so a start that differed in the last bit shows too."""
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
from tetmesh.scene import parse

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
SCENE = {"name": "fakebar", "poses": {"random": 24, "joints": ["lower"], "seed": 5, "compare_every": 3}}
FAKE = {"sleep": 0.05, "bistable": 0.01}
SCRIPT = f"""
import sys
sys.path[:0] = [{str(REPO)!r}, {str(HERE)!r}]
from pathlib import Path
import pipeline_fakes as fakes
from pipelines import stages
from tetmesh.scene import parse
if __name__ == "__main__":
    if sys.argv[2:] == ["die_in_publish"]:       # SIGKILL while quasistatic.h5 is being written
        import os, signal
        from pipelines import store
        real = store.publish
        store.publish = lambda tmp, path: (os.kill(os.getpid(), signal.SIGKILL) if path.name ==
                                           "quasistatic.h5" else real(tmp, path))
    stages.dataset(parse({SCENE!r}), Path(sys.argv[1]), workers=2, physics=fakes.PHYSICS,
                   progress=False, chunk=3)
"""
# timings differ between any two runs; the digest and the median solve time are made of them
TIMING = {"stats/seconds", "stats/sensitivity_seconds", "failed/stats/seconds", "selection/seconds"}


def _arrays(path: Path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
        out["attrs"] = {k: str(v) for k, v in f.attrs.items() if k not in ("digest", "qs_solve_s")}
    return {k: v for k, v in out.items() if k not in TIMING}


def assert_same_file(a: Path, b: Path) -> None:
    """Every array (and attribute) of two published files equal, bit for bit, timings aside."""
    A, B = _arrays(a), _arrays(b)
    assert sorted(A) == sorted(B)
    for k in A:
        if k == "attrs":
            assert A[k] == B[k]
        else:
            np.testing.assert_array_equal(A[k], B[k], err_msg=k)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("clean")
    (d / "fake.json").write_text(json.dumps(FAKE))
    r = stages.dataset(parse(SCENE), d, workers=0, physics=fakes.PHYSICS, progress=False)
    assert r.computed == 24 and r.complete
    with h5py.File(r.path, "r") as f:
        start = f["stats/start"][()].astype(str)
        multi = f["stats/multi_equilibrium"][()]
    assert (start == "skin").sum() == 1 and (start == "neighbour").sum() == 6      # too few to fit
    assert (start == "predicted").sum() == 17
    assert 0 < multi.sum()               # the check sees the fake's second equilibrium
    return r.path


def _kill_when(tmp_path, name: str, ready) -> Path:
    out = tmp_path / name
    out.mkdir()
    (out / "fake.json").write_text(json.dumps(FAKE))
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(out)] + (["die_in_publish"] if ready is None else []),
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if ready is None:                            # it kills itself
        proc.wait()
        return out
    samples = out / "fakebar" / "quasistatic" / "samples"
    t0 = time.time()
    while not ready(out, len(list(samples.glob("*.npz"))) if samples.exists() else 0):
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.time() - t0 < 90, "the kill point was not reached within 90 s"
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)          # the driver, its scheduler and both workers
    proc.wait()
    return out


# waves (pipelines.warmstart.plan): 8 of one pose, then 8 and 8. Before any sample is stored
# (the stage holds its lock), among the single-pose waves, between the 8-pose waves (the first's
# 8 stored, the next solve sleeps, so none of the second is), in the middle of the last wave
POINTS = {"before_first_sample": lambda out, n: (out / "fakebar" / ".lock").exists() and n == 0,
          "single_pose_waves": lambda out, n: n >= 3,
          "between_waves": lambda out, n: n >= 16,
          "mid_wave": lambda out, n: n >= 19,
          "while_writing_the_h5": None}


@pytest.mark.parametrize("point", POINTS)
def test_sigkill_then_resume_writes_the_uninterrupted_file(tmp_path, reference, point):
    out = _kill_when(tmp_path, point, POINTS[point])
    samples = out / "fakebar" / "quasistatic" / "samples"
    done = sorted(samples.glob("*.npz")) if samples.exists() else []
    assert len(done) < 24 or point == "while_writing_the_h5"
    assert not (out / "fakebar" / "quasistatic.h5").exists()
    if point == "while_writing_the_h5":          # the half-written file is a temporary one
        assert list((out / "fakebar").glob(".quasistatic.h5.*.tmp"))
    for p in done:                               # every visible sample is complete
        with np.load(p) as z:
            assert z["x"].shape == (45, 3) and str(z["key"]) == p.stem
    resumed = stages.dataset(parse(SCENE), out, workers=0, physics=fakes.PHYSICS, progress=False)
    assert resumed.complete and resumed.reused == len(done) and resumed.computed == 24 - len(done)
    assert_same_file(resumed.path, reference)
    assert stages.validate(parse(SCENE), out).ok
    assert not list((out / "fakebar").glob(".*.tmp"))      # what the killed run left is cleaned up


@pytest.mark.parametrize("workers,chunk", [(1, None), (2, None), (2, 1)])
def test_any_worker_count_and_task_size_writes_the_same_file(tmp_path, reference, workers, chunk):
    (tmp_path / "fake.json").write_text(json.dumps(dict(FAKE, sleep=0)))
    r = stages.dataset(parse(SCENE), tmp_path, workers=workers, chunk=chunk, physics=fakes.PHYSICS,
                       progress=False)
    assert r.computed == 24
    assert_same_file(r.path, reference)


DYN_SCRIPT = f"""
import sys
sys.path[:0] = [{str(REPO)!r}, {str(HERE)!r}]
from pathlib import Path
import pipeline_fakes as fakes
from pipelines import stages
from tetmesh.scene import parse
if __name__ == "__main__":
    stages.dynamics(parse({SCENE!r}), Path(sys.argv[1]), workers=2, physics=fakes.PHYSICS, progress=False,
                    segment_frames=10)
"""


def test_dynamics_sigkilled_mid_motion_and_resumed_equals_uninterrupted(tmp_path):
    sc = parse(SCENE)
    clean = stages.dynamics(sc, tmp_path / "clean", workers=0, physics=fakes.PHYSICS, progress=False,
                            segment_frames=10)
    out = tmp_path / "killed"
    out.mkdir()
    (out / "fake.json").write_text(json.dumps({"sleep": 0.3}))     # per segment
    script = tmp_path / "dyn.py"
    script.write_text(DYN_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(out)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    segs = out / "fakebar" / "dynamics" / "samples"
    t0 = time.time()
    while (len(list(segs.glob("*.npz"))) if segs.exists() else 0) < 2:
        assert proc.poll() is None and time.time() - t0 < 90, "the run ended or stalled before the kill"
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    stored = len(list(segs.glob("*.npz")))
    assert 2 <= stored < 6 and not (out / "fakebar" / "dynamics.h5").exists()
    (out / "fake.json").write_text("{}")
    again = stages.dynamics(sc, out, workers=0, physics=fakes.PHYSICS, progress=False, segment_frames=10)
    assert again.complete and (again.computed, again.reused) == (6 - stored, stored)
    assert_same_file(again.path, clean.path)


def test_real_fem_in_this_process_and_on_two_workers_gives_the_same_bits(tmp_path):
    """The real solver on a coarse procedural bar: a serial run (``--workers 0``, in this
    process, one thread like a worker) and a run on two Dask workers with one-pose tasks."""
    import shutil
    sc = parse({"name": "coarsebar", "character": {"source": "procedural", "shape": "bar", "resolution": 12},
                "mesh": {"max_volume": 1.5e-5, "radius_edge": 1.6}, "pins": {"radius_scale": 0.4},
                "poses": {"random": 10, "seed": 0}})
    a = stages.dataset(sc, tmp_path / "a", workers=0, progress=False)
    (tmp_path / "b" / "coarsebar").mkdir(parents=True)
    for f in (tmp_path / "a" / "coarsebar").glob("*.npz"):     # the built model, not rebuilt
        shutil.copy(f, tmp_path / "b" / "coarsebar" / f.name)
    env = os.environ.get("PYTHONPATH", "")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO), env]) if env else str(REPO)   # workers: this tree
    try:
        b = stages.dataset(sc, tmp_path / "b", workers=2, chunk=1, progress=False)
    finally:
        os.environ["PYTHONPATH"] = env
    assert a.computed == b.computed == 10 and a.failed == 0
    with h5py.File(a.path, "r") as f:
        assert (f["stats/start"][()] != b"skin").sum() >= 2      # warm starts were used
    assert_same_file(a.path, b.path)
