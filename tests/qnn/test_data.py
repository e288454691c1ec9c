import json

import h5py
import numpy as np
import pytest

from qnn.data import DatasetError, load_quasistatic, write_quasistatic
from qnn.synthetic import BONES


def _copy(src, dst, edit):
    """Copy a dataset file and apply edit(h5py.File) to the copy."""
    with open(src, "rb") as a, open(dst, "wb") as b:
        b.write(a.read())
    with h5py.File(dst, "r+") as f:
        edit(f)
    return dst


def test_reads_back_what_was_written(bar_path, bar_data):
    d = bar_data
    assert d.scene == "bar-synthetic" and d.bones == BONES and d.joints == BONES
    assert d.theta.shape == (160, 2, 3) and d.x_skin.shape == (160, d.n_vertices, 3)
    assert d.qs_solve_s == 2.5 and d.A_rot.shape == (160, d.n_vertices, 3, 3)
    assert np.abs(d.d_local).max() > 1e-3          # a real displacement, not zeros
    # x_qs = x_skin + A d_local holds in the file
    dw = np.einsum("pnij,pnj->pni", d.A_rot, d.d_local)
    assert np.allclose(d.x_skin + dw, d.x_qs, atol=1e-6)


def test_unconverged_samples_are_dropped(bar_path, tmp_path):
    def edit(f):
        c = f["converged"][()]
        c[[3, 7]] = False
        f["converged"][...] = c
        f["x_qs"][3] = np.nan                      # NaN only in a dropped sample: fine
    d = load_quasistatic(_copy(bar_path, tmp_path / "c.h5", edit))
    assert d.n_poses == 158 and d.dropped == 2
    assert 3 not in d.sample_id and 7 not in d.sample_id


@pytest.mark.parametrize("field,value,named", [
    ("scene", "arm", "scene: dataset is 'bar-synthetic', model is 'arm'"),
    ("rig", "game_engine", "rig: dataset is 'procedural-two-bone', model is 'game_engine'"),
])
def test_dataset_of_another_scene_or_rig_is_refused(bar_path, field, value, named):
    with pytest.raises(DatasetError, match=named):
        load_quasistatic(bar_path, **{field: value})


def test_dataset_with_other_bones_is_refused(bar_path):
    with pytest.raises(DatasetError, match="bones: dataset has 2 bones, model 3"):
        load_quasistatic(bar_path, bones=("upper", "lower", "hand"))


def test_wrong_joint_count_is_refused(bar_path, tmp_path):
    def edit(f):
        f.attrs["bones"] = json.dumps(["upper", "lower", "hand"])
    with pytest.raises(DatasetError, match=r"theta must be \(P, 3, 3\).*joint count"):
        load_quasistatic(_copy(bar_path, tmp_path / "j.h5", edit))


@pytest.mark.parametrize("key", ["theta", "d_local", "x_skin"])
def test_nan_in_converged_data_is_refused(bar_path, tmp_path, key):
    def edit(f):
        a = f[key][()]
        a[5].flat[0] = np.nan
        f[key][...] = a
    with pytest.raises(DatasetError, match=rf"NaN/inf in {key} of 1 converged samples \(sample_id \[5\]\)"):
        load_quasistatic(_copy(bar_path, tmp_path / "n.h5", edit))


def test_missing_pieces_are_named(tmp_path):
    with pytest.raises(DatasetError, match="make dataset"):
        load_quasistatic(tmp_path / "absent.h5")
    p = write_quasistatic(tmp_path / "m.h5", scene="s", rig="r", bones=["a"], theta=np.zeros((3, 1, 3)),
                          x_skin=np.zeros((3, 3, 3)), x_qs=np.zeros((3, 3, 3)), d_local=np.zeros((3, 3, 3)),
                          uv=np.zeros((3, 2)), face_uv=np.array([[0, 1, 2]]), F=np.array([[0, 1, 2]]))
    with h5py.File(p, "r+") as f:
        del f["surface/uv"]
    with pytest.raises(DatasetError, match="'surface/uv' missing"):
        load_quasistatic(p)


def test_reads_the_pipeline_writer_layout(bar_data, tmp_path):
    """The file the dataset stage publishes (pipelines.store.write_h5): extra
    groups (/stats, /failed), all-True converged, empty joints list."""
    from pipelines.store import write_h5
    d = bar_data
    P, n = d.theta.shape[0], d.n_vertices
    attrs = {"scene": "bar", "rig": "game_engine", "bones": json.dumps(list(d.bones)), "joints": "[]",
             "surface_vertices": n, "code_version": "abc", "scene_hash": "h", "qs_solve_s": 1.5,
             "schema": "fleshforge.quasistatic/1"}
    root = {"theta": (d.theta, np.float64), "x_skin": (d.x_skin, np.float32), "x_qs": (d.x_qs, np.float32),
            "d_local": (d.d_local, np.float32), "A_rot": (d.A_rot, np.float32),
            "converged": (np.ones(P, bool), bool), "sample_id": (np.arange(P) * 2, np.int64)}
    surface = {"F": (d.F, np.int64), "source": (np.arange(n), np.int64), "uv": (d.uv, np.float64),
               "face_uv": (d.face_uv, np.int64)}
    p = write_h5(tmp_path / "quasistatic.h5", attrs, {"": root, "stats": {"seconds": (np.ones(P), np.float64)},
                                                       "surface": surface, "failed": {"sample_id": (np.zeros(0), np.int64)}})
    got = load_quasistatic(p, scene="bar", rig="game_engine", bones=d.bones)
    assert got.joints == () and got.qs_solve_s == 1.5 and got.sample_id[-1] == 2 * (P - 1)
    assert np.array_equal(got.d_local, d.d_local)
