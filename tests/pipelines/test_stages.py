import json

import h5py
import numpy as np
import pytest

import pipeline_fakes as fakes
from pipelines import cluster, stages
from pipelines.store import SampleStore
from tetmesh.scene import parse


def scene(youngs=3.0e4, n=16, name="fakebar"):
    return parse({"name": name, "material": {"youngs": youngs},
                  "poses": {"random": n, "joints": ["lower"], "seed": 3}})


def run(sc, out, **kw):
    kw.setdefault("workers", 0)
    return stages.dataset(sc, out, physics=fakes.PHYSICS, progress=False, **kw)


@pytest.fixture(scope="module")
def client():
    with cluster.client(workers=2) as c:
        yield c


def test_dataset_schema_and_content(tmp_path):
    r = run(scene(), tmp_path)
    assert (r.computed, r.reused, r.failed) == (16, 0, 0)
    with h5py.File(r.path, "r") as f:
        a = dict(f.attrs)
        assert a["scene"] == "fakebar" and json.loads(a["bones"]) == ["upper", "lower"]
        assert a["surface_vertices"] == 42 and a["material.youngs"] == 3.0e4
        assert json.loads(a["settings"])["poses"]["random"] == 16
        P = len(f["theta"])
        assert f["theta"].shape == (P, 2, 3) and f["theta"].dtype == np.float64
        for k in ("x_skin", "x_qs", "d_local"):
            assert f[k].shape == (P, 42, 3) and f[k].dtype == np.float32 and f[k].chunks == (1, 42, 3)
        assert f["x_qs_volume"].shape == (P, 45, 3)
        assert f["sample_id"][()].tolist() == list(range(16)) and f["converged"][()].all()
        # d_local really is the displacement in the skinning frame: A_rot d_local = x_qs - x_skin
        d_world = np.einsum("pnij,pnj->pni", f["A_rot"][()], f["d_local"][()])
        np.testing.assert_allclose(d_world, f["x_qs"][()] - f["x_skin"][()], atol=2e-6)
        assert np.abs(f["d_local"][()]).max() > 1e-3            # the fake does displace the flesh
        assert f["surface/F"].shape[1] == 3 and f["surface/face_uv"].shape == f["surface/F"].shape
    assert stages.validate(scene(), tmp_path).ok


def test_second_run_touches_no_sample(tmp_path, monkeypatch):
    run(scene(), tmp_path)
    calls = {"load": 0, "solve": 0}
    orig = SampleStore.load
    monkeypatch.setattr(SampleStore, "load", lambda *a, **k: (calls.__setitem__("load", calls["load"] + 1), orig(*a, **k))[1])
    monkeypatch.setattr(fakes, "solve", lambda *a, **k: calls.__setitem__("solve", calls["solve"] + 1))
    r = run(scene(), tmp_path)
    assert (r.computed, r.reused) == (0, 16) and calls == {"load": 0, "solve": 0}
    assert "nothing to do" in r.message


def test_material_change_recomputes_all_and_says_so(tmp_path):
    a = run(scene(), tmp_path)
    x_a = h5py.File(a.path, "r")["x_qs"][()]
    b = run(scene(youngs=4.0e4), tmp_path)
    assert b.computed == 16 and "material.youngs: 30000.0 -> 40000.0" in b.message
    x_b = h5py.File(b.path, "r")["x_qs"][()]
    assert np.abs(x_a - x_b).max() > 1e-4
    v = stages.validate(scene(), tmp_path)       # the file now holds the 4e4 data
    assert not v.ok and "stale" in v.message and "material.youngs" in v.message
    c = run(scene(), tmp_path)                   # back to the old value: reused from the store
    assert c.computed == 0 and c.reused == 16


def test_more_poses_reuse_the_samples_whose_history_is_unchanged_and_equal_a_fresh_run(tmp_path):
    """A sample's key names the samples its start was predicted from: added poses change the
    waves, so the poses whose wave history changed are solved again, the others (here the
    first wave, from the skin) are reused, and the file is the file of a fresh run."""
    run(scene(n=12), tmp_path / "grown")
    r = run(scene(n=16), tmp_path / "grown")
    th12 = stages.poses.training_poses(scene(n=12), fakes.skeleton())
    th16 = stages.poses.training_poses(scene(n=16), fakes.skeleton())
    from pipelines.warmstart import plan
    first12 = {th12[i].tobytes() for i in plan(th12)[0]}
    kept = sum(th16[i].tobytes() in first12 for i in plan(th16)[0])
    assert 0 < kept and (r.computed, r.reused) == (16 - kept, kept)
    fresh = run(scene(n=16), tmp_path / "fresh")
    with h5py.File(r.path, "r") as a, h5py.File(fresh.path, "r") as b:
        for k in ("theta", "x_qs_volume", "stats/start"):
            np.testing.assert_array_equal(a[k][()], b[k][()])


def test_corrupted_sample_is_recomputed(tmp_path):
    r = run(scene(), tmp_path)
    files = sorted((tmp_path / "fakebar" / "quasistatic" / "samples").glob("*.npz"))
    victim = files[3]
    victim.write_bytes(victim.read_bytes()[:100])
    r.path.unlink()
    r2 = run(scene(), tmp_path)
    assert (r2.computed, r2.corrupted) == (1, 1) and "corrupted" in r2.message
    assert (tmp_path / "fakebar" / "quasistatic" / "corrupt" / victim.name).exists()
    assert stages.validate(scene(), tmp_path).ok


def test_corrupted_h5_reported_then_rebuilt_without_solves(tmp_path):
    r = run(scene(), tmp_path)
    stages.dynamics(scene(), tmp_path, workers=0, physics=fakes.PHYSICS, progress=False)
    r.path.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)
    v = stages.validate(scene(), tmp_path)
    assert not v.ok and "corrupted" in v.problems[0] and "quasistatic.h5" in v.problems[0]
    assert any("dynamics.h5" in c for c in v.checked)       # the rest is still checked (and fine)
    r2 = run(scene(), tmp_path)
    assert (r2.computed, r2.reused) == (0, 16)
    assert stages.validate(scene(), tmp_path).ok


def test_unconverged_samples_are_not_ground_truth(tmp_path):
    (tmp_path / "fake.json").write_text(json.dumps({"fail_above": 0.3}))
    th = stages.poses.training_poses(scene(), fakes.skeleton())
    n_bad = int((th[:, 1, 2] > 0.3).sum())
    assert 0 < n_bad < 16
    r = run(scene(), tmp_path)
    assert r.failed == n_bad and "failed" in r.message
    with h5py.File(r.path, "r") as f:
        assert len(f["theta"]) == 16 - n_bad and f["converged"][()].all()
        assert sorted(f["failed/sample_id"][()].tolist()) == np.flatnonzero(th[:, 1, 2] > 0.3).tolist()
        assert (f["failed/stats/iterations"][()] > 0).all()
    assert len(list((tmp_path / "fakebar" / "quasistatic" / "failed").glob("*.npz"))) == n_bad
    assert stages.validate(scene(), tmp_path).ok
    assert run(scene(), tmp_path).computed == 0                 # failures are remembered, not retried


def test_unmeshable_scene_is_a_clear_error(tmp_path):
    (tmp_path / "fake.json").write_text(json.dumps({"unmeshable": True}))
    with pytest.raises(ValueError, match="tetgen failed"):
        run(scene(), tmp_path)


def test_warm_starts_save_iterations(tmp_path):
    """Waves (pipelines.warmstart): the pose nearest rest starts from the skin, the next ones
    from the nearest solved pose until there are enough to fit, the rest from predictions over
    every pose solved before them, which start closer than the neighbour."""
    r = run(scene(n=32), tmp_path, chunk=8)
    with h5py.File(r.path, "r") as f:
        it, warm, start = f["stats/iterations"][()], f["stats/warm"][()], f["stats/start"][()].astype(str)
    assert (start == "skin").sum() == 1 and (start == "neighbour").sum() == 6    # 3 angles: 7 to fit
    assert (start == "predicted").sum() == 25 and warm.sum() == 31
    assert it[start == "predicted"].mean() < 0.9 * it[start == "neighbour"].mean()
    assert it[start == "neighbour"].mean() <= it[start == "skin"].mean()


def test_dask_run_equals_serial_run(tmp_path, client):
    a = run(scene(), tmp_path / "serial", chunk=4)
    b = run(scene(), tmp_path / "dask", chunk=4, scheduler=client.scheduler.address)
    assert b.computed == 16
    fa, fb = h5py.File(a.path, "r"), h5py.File(b.path, "r")
    np.testing.assert_array_equal(fa["x_qs_volume"][()], fb["x_qs_volume"][()])


def test_a_segment_that_fails_ends_its_motion_and_the_converged_frames_are_published(tmp_path):
    sc = scene()
    th = stages.poses.motion("sweep", fakes.skeleton(), fps=30.0, seconds=2.0, joints=sc.poses.joints).theta
    thr = float(th[:, 1, 2].max()) * 0.9
    first = int(np.argmax(th[:, 1, 2] > thr))
    assert first >= 10                                        # not in the first segment
    (tmp_path / "fake.json").write_text(json.dumps({"dyn_fail_above": thr}))
    run = lambda: stages.dynamics(sc, tmp_path, workers=0, physics=fakes.PHYSICS, progress=False,
                                  segment_frames=10)
    r = run()
    ok = first            # the segments before it and its own frames before the failed one
    assert first % 10                                         # ... which is not a segment's first
    assert r.failed == 1 and f"published frames 0-{ok - 1} of 60" in r.message
    assert "fake: no convergence" in r.message                # the reason is kept and said
    with h5py.File(r.path, "r") as f:
        assert f["sweep/x_D"].shape == (ok, 42, 3) and f["sweep/stats/converged"][()].all()
        assert json.loads(f.attrs["truncated_motions"])["sweep"]["frames"] == ok
        assert not str(f.attrs["scene_hash"]).startswith("incomplete")
    assert not [p for p in stages.validate(sc, tmp_path).problems if "dynamics" in p]
    r2 = run()                                                # not retried, nothing recomputed
    assert r2.computed == 0 and "nothing to do" in r2.message


def test_dynamics_segments_resume_and_reuse(tmp_path, client):
    sc = scene()
    r = stages.dynamics(sc, tmp_path, workers=0, physics=fakes.PHYSICS, progress=False, segment_frames=10)
    assert r.computed == 6 and r.failed == 0                   # 2 s at 30 fps = 60 frames
    with h5py.File(r.path, "r") as f:
        g = f["sweep"]
        assert g["x_D"].shape == (60, 42, 3) and g["theta"].shape == (60, 2, 3)
        np.testing.assert_allclose(g["t"][()], np.arange(60) / 30)
        full = g["x_D"][()]
        assert np.abs(full - g["x_skin"][()]).max() > 1e-4   # dynamics lag the skin
    seg = sorted((tmp_path / "fakebar" / "dynamics" / "samples").glob("*.npz"), key=lambda p: p.stat().st_mtime)
    for p in seg[3:]:                              # lose the last three segments
        p.unlink()
    r.path.unlink()
    r2 = stages.dynamics(sc, tmp_path, scheduler=client.scheduler.address, physics=fakes.PHYSICS,
                         progress=False, segment_frames=10)
    assert (r2.computed, r2.reused) == (3, 3)
    with h5py.File(r2.path, "r") as f:
        np.testing.assert_allclose(f["sweep/x_D"][()], full, atol=1e-6)
    assert stages.dynamics(sc, tmp_path, workers=0, physics=fakes.PHYSICS, progress=False,
                           segment_frames=10).computed == 0


def test_filtered_training_poses_are_kept_and_redrawn_only_when_their_inputs_change(tmp_path, monkeypatch):
    import dataclasses
    sc = scene()
    sc = dataclasses.replace(sc, poses=dataclasses.replace(sc.poses, random=6, max_skin_penetration=0.01))
    model = fakes.model(sc, tmp_path)
    calls = []

    def accept(th):
        calls.append(len(th))
        return th[:, 1, 2] > 0.0
    monkeypatch.setattr(stages.training, "pose_filter", lambda scene, model, depths=None: accept)
    a = stages.training_thetas(sc, model, tmp_path)
    assert len(calls) >= 1 and (a[:, 1, 2] > 0).all() and a.shape == (6, 2, 3)
    n = len(calls)
    assert np.array_equal(stages.training_thetas(sc, model, tmp_path), a) and len(calls) == n   # kept
    sc2 = dataclasses.replace(sc, poses=dataclasses.replace(sc.poses, seed=5))
    b = stages.training_thetas(sc2, model, tmp_path)                 # another seed: redrawn
    assert len(calls) > n and not np.array_equal(a, b)
    (tmp_path / "poses.npz").write_bytes(b"not an npz")               # unreadable: redrawn, no error
    assert np.array_equal(stages.training_thetas(sc2, model, tmp_path), b)


def test_a_changed_assembler_rewrites_the_file_from_the_stored_samples(tmp_path, monkeypatch):
    """The HDF5 content hash covers the code that assembles it: after a change of that code
    the file is written again from the stored samples, and no sample is recomputed."""
    r1 = run(scene(), tmp_path)
    assert "nothing to do" in run(scene(), tmp_path).message
    from pipelines import manifest
    real = manifest.source_digest
    monkeypatch.setattr(manifest, "source_digest",
                        lambda p: real(p) + ("x" if p.name == "assemble.py" else ""))
    r2 = run(scene(), tmp_path)
    assert r2.computed == 0 and r2.reused == 16 and "nothing to do" not in r2.message
    with h5py.File(r1.path, "r") as f:
        assert f["x_qs_volume"].shape[0] == 16
    assert "nothing to do" in run(scene(), tmp_path).message


def test_samples_store_their_sensitivity_and_later_waves_fit_it(tmp_path, monkeypatch):
    import dataclasses
    from pipelines import warmstart
    from pipelines.warmstart import DisplacementPredictor
    fits = []

    class Spy(DisplacementPredictor):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            fits.append(self.gradient_enhanced)
    monkeypatch.setattr(warmstart, "DisplacementPredictor", Spy)
    phys = dataclasses.replace(fakes.PHYSICS, sensitivity="pipeline_fakes:sensitivity")
    r = stages.dataset(scene(n=16), tmp_path, physics=phys, progress=False, workers=0)
    assert r.computed == 16
    store = SampleStore(tmp_path / "fakebar" / "quasistatic")
    smp = [store.load(p.stem) for p in sorted((store.root / "samples").glob("*.npz"))]
    assert len(smp) == 16 and all(s["dD_dtheta"].shape == (2, len(s["x"]), 3) for s in smp)
    assert np.array_equal(smp[0]["dD_columns"], [0, 4]) and "sensitivity_seconds" in smp[0]["stats"]
    assert fits and all(fits)          # every wave after the first fitted the gradients
    # without a sensitivity the samples hold none and the fits are plain
    fits.clear()
    stages.dataset(scene(n=16), tmp_path / "plain", physics=fakes.PHYSICS, progress=False, workers=0)
    assert fits and not any(fits)


def test_the_published_file_carries_the_sensitivity_with_a_mask_where_a_sample_has_none(tmp_path):
    import dataclasses
    import h5py
    from pipelines.store import verify_h5
    phys = dataclasses.replace(fakes.PHYSICS, sensitivity="pipeline_fakes:partial_sensitivity")
    r = stages.dataset(scene(n=16), tmp_path, physics=phys, progress=False, workers=0)
    store = SampleStore(tmp_path / "fakebar" / "quasistatic")
    with h5py.File(r.path, "r") as f:
        P, n = f["d_local"].shape[:2]
        dd, cols, has = f["dd_local"][()], f["sens_columns"][()], f["has_sens"][()]
        theta = f["theta"][()]
        assert f["dd_local"].fletcher32 and f["dd_local"].chunks == (1, 2, n, 3)
    assert dd.shape == (P, 2, n, 3) and P == 16 and np.array_equal(cols, [0, 4])
    assert np.array_equal(has, theta[:, 1, 2] <= 0) and 0 < has.sum() < P   # kept, masked
    assert np.all(dd[~has] == 0) and np.all(dd[has, 0] == 1) and np.all(dd[has, 1] == -1)
    assert verify_h5(r.path) is None and stages.validate(scene(n=16), tmp_path).ok
    with h5py.File(r.path, "r+") as f:                 # a NaN derivative is found by validate
        f["dd_local"][int(np.flatnonzero(has)[0]), 1, 0, 0] = np.nan
    v = stages.validate(scene(n=16), tmp_path)
    assert not v.ok and "content digest mismatch" in v.message
    with h5py.File(r.path, "r+") as f:
        from pipelines.store import _digest
        f.attrs["digest"] = _digest(f)
    v = stages.validate(scene(n=16), tmp_path)
    assert not v.ok and "non-finite dd_local in samples" in v.message
    assert len(store.stored_keys()) == 16
    # without a sensitivity the file has none of the three arrays
    plain = stages.dataset(scene(n=16), tmp_path / "plain", physics=fakes.PHYSICS, progress=False, workers=0)
    with h5py.File(plain.path, "r") as f:
        assert not {"dd_local", "sens_columns", "has_sens"} & set(f)
