"""Damaged or deleted data is never reused, bad input is a one-line error, failure is not success.
Every test writes the damage itself."""
import json
import os

import h5py
import numpy as np
import pytest

import pipeline_fakes as fakes
from pipelines import cli, stages
from pipelines.stages.common import local_workers
from pipelines.store import StoreError, _digest
from tetmesh.io import LockedError, locked
from tetmesh.scene import SceneError, load, parse


def scene(n=12, **poses):
    return parse({"name": "fakebar", "poses": {"random": n, "joints": ["lower"], "seed": 3, **poses}})


def run(sc, out, **kw):
    return stages.dataset(sc, out, workers=0, physics=fakes.PHYSICS, progress=False, **kw)


@pytest.fixture
def published(tmp_path):
    r = run(scene(), tmp_path)
    with h5py.File(r.path, "r") as f:
        ref = {k: f[k][()] for k in ("x_qs", "x_qs_volume", "A_rot", "d_local")}
    return r.path, ref


def _same(path, ref):
    with h5py.File(path, "r") as f:
        for k, v in ref.items():
            np.testing.assert_array_equal(f[k][()], v, err_msg=k)


def test_garbage_in_the_file_is_found_by_validate_and_repaired_by_a_rerun(tmp_path, published):
    path, ref = published
    with h5py.File(path, "r") as f:
        ds = f["x_qs_volume"]
        offset, size = ds.id.get_chunk_info(2).byte_offset, ds.id.get_chunk_info(2).size
    with open(path, "r+b") as fh:               # NaN over one sample's chunk, behind HDF5's back
        fh.seek(offset)
        fh.write(np.full(size // 4, np.nan, np.float32).tobytes())
    v = stages.validate(scene(), tmp_path)
    assert not v.ok and "damaged" in v.message and "rerun `fleshforge dataset" in v.message
    r = run(scene(), tmp_path)
    assert r.computed == 0 and "rewrote a damaged quasistatic.h5" in r.message
    assert stages.validate(scene(), tmp_path).ok
    _same(path, ref)


def test_values_changed_through_hdf5_fail_the_digest_and_are_repaired(tmp_path, published):
    path, ref = published
    with h5py.File(path, "r+") as f:            # HDF5 recomputes the chunk checksums; the digest stays
        f["x_qs"][1] = np.nan
        f["x_skin"][2] += 0.5
    v = stages.validate(scene(), tmp_path)
    assert not v.ok and "content digest mismatch" in v.message
    assert "nothing to do" not in run(scene(), tmp_path).message
    assert stages.validate(scene(), tmp_path).ok
    _same(path, ref)


@pytest.mark.parametrize("name,damage,needle", [
    ("x_qs_volume", lambda a: a.__setitem__((3, 5, 0), np.nan), "non-finite x_qs_volume in samples [3]"),
    ("A_rot", lambda a: a.__setitem__((4, 0), 2 * np.eye(3)), "A_rot is not a rotation in samples [4]"),
    ("stats/residual", lambda a: a.__setitem__(5, np.inf), "non-finite stats/residual in samples [5]"),
])
def test_validate_checks_every_array(tmp_path, published, name, damage, needle):
    path, _ = published
    with h5py.File(path, "r+") as f:            # a file written with these values (digest refreshed)
        a = f[name][()]
        damage(a)
        f[name][...] = a
        f.attrs["digest"] = _digest(f)
    v = stages.validate(scene(), tmp_path)
    assert not v.ok and needle in v.message


def test_a_deleted_sample_is_recomputed_not_reported_reused(tmp_path, published):
    path, ref = published
    victim = sorted((tmp_path / "fakebar" / "quasistatic" / "samples").glob("*.npz"))[5]
    victim.unlink()
    r = run(scene(), tmp_path)
    assert (r.computed, r.reused) == (1, 11) and victim.exists()
    _same(path, ref)


def test_a_second_run_on_the_directory_is_refused_naming_the_first(tmp_path):
    with locked(tmp_path / "fakebar", "fleshforge dataset"):
        with pytest.raises(LockedError, match=f"pid {os.getpid()}"):
            run(scene(), tmp_path)
    assert run(scene(), tmp_path).computed == 12


def test_two_scene_files_with_one_name_never_share_outputs(tmp_path):
    toml = '[poses]\nrandom = 4\njoints = ["lower"]\n'
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text('name = "twin"\n' + toml)
    b.write_text('name = "twin"\n' + toml.replace("4", "5"))
    run(load(a), tmp_path / "out")
    with pytest.raises(StoreError, match=r"b.toml is named 'twin', but .* holds the results of .*a.toml"):
        run(load(b), tmp_path / "out")
    assert run(load(a), tmp_path / "out").reused == 4            # the owner still runs


def test_an_empty_dataset_is_an_error():
    with pytest.raises(SceneError, match=r"no training poses; set \[poses\] random > 0"):
        run(scene(n=0), "/tmp/unused-i15-empty")


def test_multi_equilibrium_poses_are_recorded_and_counted(tmp_path):
    (tmp_path / "fake.json").write_text(json.dumps({"bistable": 0.01}))
    r = run(scene(n=16, compare_every=1), tmp_path)
    with h5py.File(r.path, "r") as f:
        th, start = f["theta"][()], f["stats/start"][()].astype(str)
        cmp, multi, e = f["stats/compared"][()], f["stats/multi_equilibrium"][()], f["stats/energy"][()]
        other = f["stats/other_energy"][()]
    assert np.array_equal(cmp, start != "skin")              # every offered start also solved from the skin
    assert np.array_equal(multi, cmp & (th[:, 1, 2] > 0))   # where the fake has a second equilibrium
    assert 0 < multi.sum() < cmp.sum() and np.isfinite(e).all() and np.isfinite(other[cmp]).all()
    v = stages.validate(scene(n=16, compare_every=1), tmp_path)
    assert v.ok and v.multi_equilibrium == multi.sum()
    assert f"multi-equilibrium poses: {multi.sum()} of {cmp.sum()} solved from both starts" in v.message


@pytest.fixture
def fake_cli(monkeypatch, tmp_path):
    monkeypatch.setenv("FLESHFORGE_PHYSICS", "pipeline_fakes:PHYSICS")
    p = tmp_path / "fakebar.toml"
    p.write_text('name = "fakebar"\n[poses]\nrandom = 6\njoints = ["lower"]\n')
    return p


def test_the_cli_exits_non_zero_when_a_task_failed(fake_cli, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "fake.json").write_text(json.dumps({"raise_dir": str(tmp_path / "raised")}))
    assert cli.main(["dataset", "--scene", str(fake_cli), "--out", str(out), "--workers", "0"]) == 1
    assert "incomplete" in capsys.readouterr().err
    assert cli.main(["dataset", "--scene", str(fake_cli), "--out", str(out), "--workers", "0"]) == 0


@pytest.mark.parametrize("args,needle", [
    (["--scene", "{tmp}"], "is a directory: pass a scene name"),
    (["--out", "{tmp}/file"], "--out {tmp}/file is not a directory"),
    (["--scheduler", "localhost:eighty"], "--scheduler 'localhost:eighty' is not a scheduler address"),
    (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler tcp://127.0.0.1:1: no Dask scheduler answered"),
    (["--workers", "-1"], "--workers -1: pass 0"),
])
def test_bad_options_are_one_line_errors_naming_the_option(fake_cli, tmp_path, capsys, args, needle):
    (tmp_path / "file").write_text("")
    argv = ["dataset", "--scene", str(fake_cli), "--out", str(tmp_path / "o")]
    argv += [a.format(tmp=tmp_path) for a in args]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert needle.format(tmp=tmp_path) in err and len(err.strip().splitlines()) == 1


def test_more_workers_than_cores_are_capped_saying_so(capsys):
    cores = len(os.sched_getaffinity(0))
    assert local_workers(cores + 998) == cores
    assert f"--workers {cores + 998} is more than the {cores} core(s) here: using {cores}" in capsys.readouterr().err
    assert local_workers(1) == 1
