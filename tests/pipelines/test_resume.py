"""kill -9 a generation run mid-way, resume it, compare with an uninterrupted run."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

import pipeline_fakes as fakes
from pipelines import stages
from tetmesh.scene import parse

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
SCENE = {"name": "fakebar", "poses": {"random": 32, "joints": ["lower"], "seed": 5}}
SCRIPT = f"""
import sys
sys.path[:0] = [{str(REPO)!r}, {str(HERE)!r}]
from pathlib import Path
import pipeline_fakes as fakes
from pipelines import stages
from tetmesh.scene import parse
if __name__ == "__main__":
    stages.dataset(parse({SCENE!r}), Path(sys.argv[1]), workers=2, physics=fakes.PHYSICS,
                   progress=False, chunk=4)
"""


def test_sigkill_mid_run_then_resume_matches_uninterrupted(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    for d in (killed, clean):
        d.mkdir()
        (d / "fake.json").write_text(json.dumps({"sleep": 0.1}))
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(killed)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples = killed / "fakebar" / "quasistatic" / "samples"
    t0 = time.time()
    while len(list(samples.glob("*.npz"))) < 8:
        assert proc.poll() is None, "the run ended before it could be killed"
        assert time.time() - t0 < 60, "no samples appeared within 60 s"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)          # the driver, its scheduler and both workers
    proc.wait()
    time.sleep(0.3)
    done = sorted(samples.glob("*.npz"))
    assert 8 <= len(done) < 32
    assert not (killed / "fakebar" / "quasistatic.h5").exists()
    for p in done:                               # every visible sample is complete
        with np.load(p) as z:
            assert z["x"].shape == (45, 3) and str(z["key"]) == p.stem

    sc = parse(SCENE)
    resumed = stages.dataset(sc, killed, workers=0, physics=fakes.PHYSICS, progress=False, chunk=4)
    assert resumed.reused >= len(done) and resumed.computed == 32 - resumed.reused
    ref = stages.dataset(sc, clean, workers=0, physics=fakes.PHYSICS, progress=False, chunk=4)
    assert ref.computed == 32
    with h5py.File(resumed.path, "r") as a, h5py.File(ref.path, "r") as b:
        assert a["sample_id"][()].tolist() == list(range(32))          # no gaps, no duplicates
        for k in ("theta", "x_qs", "x_qs_volume", "d_local"):
            np.testing.assert_array_equal(a[k][()], b[k][()])          # bit-identical
    assert stages.validate(sc, killed).ok
