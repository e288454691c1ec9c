"""The deformer bundle, its torch-free runtime and the USD results, on the tiny pipeline."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from learn_fixtures import TINY_QNN, tiny_pipeline
from pipelines import export, learn
from pipelines.runtime import BundleError, Deformer, errors_mm

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    sc, model = tiny_pipeline(out)
    learn.train_qnn(sc, out, model=model, settings=TINY_QNN, verbose=False)
    learn.fit_springs(sc, out, model=model, verbose=False)
    ev = export.evaluation(sc, out, model)
    paths = export.export_scene(sc, out, out / "exp", model=model)
    return ev, paths


def test_runtime_reproduces_the_in_process_evaluation(exported):
    ev, paths = exported
    d = Deformer(paths["deformer"].parent)
    ref = d.reference()
    play = d.play(ref["theta"], ref["root_translation"], ref["x_D"][0])
    e = ev.errors
    assert np.abs(play.skinning - ev.motion.x_skin).max() < 1e-7           # (stored as float32)
    assert np.abs(e.x["qnn"] - e.x["skinning"]).max() > 1e-4          # the QNN moves the surface
    assert np.abs(play.qnn - e.x["qnn"]).max() <= 1e-5                # ONNX vs torch
    assert np.abs(e.x["springs"] - e.x["qnn"]).max() > 1e-5          # the springs lag behind
    assert np.abs(play.springs - e.x["springs"]).max() <= 2e-5
    fast = d.play(ref["theta"], ref["root_translation"], ref["x_D"][0], stepper=True)
    assert np.abs(fast.springs - play.springs).max() <= 2e-5          # the per-frame fast path
    got = errors_mm(play, ref["x_D"])
    for k, v in d.manifest["expected"].items():
        assert got[k.removesuffix("_err_mm")] == pytest.approx(v, abs=1e-3)
        assert v == pytest.approx(float(e.per_frame_mm[k.removesuffix("_err_mm")].mean()))


def test_bundle_manifest_lists_its_files_with_hashes_and_the_rig(exported):
    ev, paths = exported
    m = json.loads(paths["deformer"].read_text())
    assert m["bones"] == list(ev.model.skeleton.names) and m["fps"] == ev.motion.fps
    assert m["n_vertices"] == ev.model.mesh.n_surface and set(m["files"]) == set(m["sha256"])
    a = np.load(paths["deformer"].parent / m["files"]["arrays"])
    assert np.array_equal(a["ks"], ev.params.ks) and np.array_equal(a["kd"], ev.params.kd)
    assert a["rest"].shape == (m["n_vertices"], 3)


def test_runtime_does_not_import_torch(exported):
    _, paths = exported
    code = ("import sys; from pipelines.runtime import main; main([sys.argv[1], '--json']); "
            "assert 'torch' not in sys.modules, 'torch was imported'")
    r = subprocess.run([sys.executable, "-c", code, str(paths["deformer"].parent)], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    for k, v in got["expected"].items():
        assert got[k] == pytest.approx(v, abs=1e-3)


def test_runtime_refuses_a_directory_without_a_manifest(tmp_path):
    with pytest.raises(BundleError, match="no manifest.json: write the bundle"):
        Deformer(tmp_path)


def test_usd_results_read_back_with_four_variants(exported):
    ev, paths = exported
    got = export.read_usd_points(paths["usd"])
    pos, _ = export.results_positions(ev)
    assert list(got) == list(export.VARIANTS)
    for k in export.VARIANTS:
        assert got[k].shape == pos[k].shape
        assert np.abs(got[k] - pos[k]).max() <= 1e-6
    assert np.abs(got["qnn_springs"] - got["ground_truth"]).max() > 1e-5    # distinct prims


def test_usd_refuses_mismatched_variants(tmp_path):
    with pytest.raises(ValueError, match="one shape"):
        export.write_results_usd(tmp_path / "x.usda", np.zeros((1, 3), int), 30.0,
                                 {"a": np.zeros((2, 3, 3)), "b": np.zeros((3, 3, 3))})


def test_export_needs_the_trained_pieces(tmp_path):
    from learn_fixtures import tiny_scene
    with pytest.raises(FileNotFoundError, match="run `python -m pipelines demo"):
        export.evaluation(tiny_scene(), tmp_path, model=object())


def test_runtime_polar_rotations_match_the_svd_frames_and_refuse_reflections():
    from qnn.skin import local_frames
    from pipelines.runtime import polar_rotations
    from tetmesh.rig import euler_xyz
    rng = np.random.default_rng(0)
    R = euler_xyz(rng.uniform(-3, 3, (200, 3)))
    M = R @ (np.eye(3) + 0.2 * rng.uniform(-1, 1, (200, 3, 3)))        # rotations times a stretch
    got = polar_rotations(M)
    assert np.abs(got - R).max() > 1e-3                                    # not the input rotations
    assert np.abs(got - local_frames(M)).max() < 1e-12
    with pytest.raises(BundleError, match="det <= 0"):
        polar_rotations(-np.eye(3)[None])
