import json
import math

import numpy as np
import pytest

from learn_fixtures import TINY_QNN, tiny_pipeline
from pipelines import learn, report as rep

KEYS = ("scene", "tets", "lbs_err_mm", "qnn_err_mm", "springs_err_mm", "springs_gain",
        "runtime_ms_per_frame", "sim_s_per_frame")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    sc, model = tiny_pipeline(out)
    learn.train_qnn(sc, out, model=model, settings=TINY_QNN, verbose=False)
    learn.fit_springs(sc, out, model=model, verbose=False)
    path, reused = rep.report(sc, out, model=model, with_status=True)
    return sc, model, out, path, reused


def test_report_json_has_the_keys_with_finite_numbers(written):
    sc, model, out, path, reused = written
    assert not reused and path.exists()
    r = json.loads((out / sc.name / "report.json").read_text())
    for k in KEYS:
        assert k in r, k
    assert r["scene"] == sc.name and r["tets"] == model.mesh.n_tets
    for k in KEYS[2:]:
        assert isinstance(r[k], float) and math.isfinite(r[k]), (k, r[k])
    assert r["springs_gain"] == pytest.approx(1 - r["springs_err_mm"] / r["qnn_err_mm"])
    assert r["sim_s_per_frame"] == pytest.approx(0.25)
    for f in r["files"].values():
        assert (out / sc.name / "report" / f).stat().st_size > 1000
    html = path.read_text()
    assert "report/pareto.png" in html and f"{r['springs_gain']:.3f}" in html


def test_report_errors_match_an_independent_computation(written):
    sc, model, out, _, _ = written
    r = json.loads((out / sc.name / "report.json").read_text())
    m = learn.motion_data(out / sc.name / "dynamics.h5", sc.dynamics.test_motion)
    assert r["lbs_err_mm"] == pytest.approx(1000 * np.linalg.norm(m.x_skin - m.x_D, axis=-1).mean(), rel=1e-9)
    from springs.fit import evaluate
    from qnn.infer import QNN
    x_net = learn.qnn_positions(QNN.load(out / sc.name / "qnn" / "qnn.pt"), model, m)
    e = evaluate(learn.load_springs(out / sc.name / "springs.npz"), x_net, m.x_D, 1 / m.fps, m.x_D[0],
                 np.zeros_like(m.x_D[0]))
    assert r["springs_err_mm"] == pytest.approx(1000 * e.mean(), rel=1e-6)


def test_second_report_is_reused(written):
    sc, model, out, path, _ = written
    mtime = path.stat().st_mtime_ns
    again, reused = rep.report(sc, out, model=model, with_status=True)
    assert reused and again.stat().st_mtime_ns == mtime


def test_springs_gain():
    assert rep.springs_gain(0.7, 1.0) == pytest.approx(0.3)
    assert rep.springs_gain(2.0, 1.0) == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="qnn_err"):
        rep.springs_gain(1.0, 0.0)


def test_inverted_element_plain_fails_invertible_returns_to_rest():
    c = rep.inverted_element_case()
    assert c.numbers["J_start"] < 0
    assert c.standard_failed and c.numbers["plain_failed"]
    assert c.ours_succeeded and c.numbers["distance_to_rest_m"] < 1e-6


def test_explicit_euler_diverges_backward_euler_bounded():
    c = rep.explicit_step_case()
    ex = c.numbers["explicit_max_displacement_m"]
    assert c.standard_failed and (ex is None or ex > 1.0)
    assert c.ours_succeeded and c.numbers["backward_max_displacement_m"] < 0.01
    # below the explicit limit the same integrator is fine: the row is about the step size
    ok = rep.explicit_step_case(omega_h=1.5, steps=60)
    assert not ok.standard_failed


def test_newton_needs_line_search_on_large_pose_change():
    c = rep.newton_line_search_case()
    assert c.standard_failed and not c.numbers["no_ls_converged"]
    assert c.ours_succeeded and c.numbers["ls_residual"] < 1e-6


def test_skinning_row_in_report(written):
    sc, model, out, _, _ = written
    r = json.loads((out / sc.name / "report.json").read_text())
    row = [s for s in r["stability"] if s["case"].startswith("skinning")][0]
    n = row["numbers"]
    assert n["lbs_volume_error"] == pytest.approx(n["volume_lbs_m3"] / n["volume_fem_m3"] - 1)


def test_surface_volume_of_a_unit_cube():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    assert rep.surface_volume(V, F) == pytest.approx(1.0)
    assert rep.surface_volume(2 * V, F) == pytest.approx(8.0)


def test_runtime_polar_matches_svd_polar_and_refuses_reflections():
    from qnn.skin import local_frames
    rng = np.random.default_rng(0)
    M = np.eye(3) + 0.3 * rng.normal(size=(2, 50, 3, 3))
    M = M[np.linalg.det(M) > 0][None]
    R = rep.polar_rotations_newton(M)
    ref = local_frames(np.concatenate([M, np.zeros(M.shape[:-1] + (1,))], -1))
    assert np.abs(R - ref).max() < 1e-10
    assert np.abs(np.einsum("...ji,...jk->...ik", R, R) - np.eye(3)).max() < 1e-10
    with pytest.raises(ValueError, match="det <= 0"):
        rep.polar_rotations_newton(np.diag([1.0, 1.0, -1.0])[None])
