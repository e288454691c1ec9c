import html
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from learn_fixtures import TINY_QNN, tiny_pipeline
from pipelines import learn, report as rep


def _load_bench(name):
    """bench/<name>.py as a module (bench/ is scripts, not a package; on sys.path it would
    shadow the packages of the same name)."""
    import importlib.util
    path = Path(__file__).resolve().parents[2] / "bench" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


bench_stability = _load_bench("stability")

KEYS = ("scene", "tets", "lbs_err_mm", "qnn_err_mm", "springs_err_mm", "springs_gain",
        "runtime_ms_per_frame", "sim_s_per_frame")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    bench_stability.main(["--out", str(out / "fem" / "stability.json")])     # the rows the report reads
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


def test_skinning_row_in_report(written):
    sc, model, out, _, _ = written
    r = json.loads((out / sc.name / "report.json").read_text())
    row = [s for s in r["stability"] if s["case"].startswith("skinning")][0]
    n = row["numbers"]
    assert n["lbs_volume_error"] == pytest.approx(n["volume_lbs_m3"] / n["volume_fem_m3"] - 1)


def test_stability_rows_come_from_the_benchmark(written):
    """The report shows bench/stability.py's rows (then its own skinning row), read from the JSON
    the benchmark wrote; the page names the command when the rows are missing."""
    sc, model, out, path, _ = written
    r = json.loads((out / sc.name / "report.json").read_text())
    bench_rows = json.loads((out / "fem" / "stability.json").read_text())
    assert len(bench_rows) == 3 and r["stability"][:3] == bench_rows
    assert r["stability"][3]["case"].startswith("skinning")
    assert all(row["case"] in html.unescape(path.read_text()) for row in bench_rows)
    from pipelines.report import charts, page
    rows, note = charts.stability_rows(out / "nowhere")
    if not rows:                                   # the repository's out/ has none either
        assert "bench/stability.py" in note
        assert "bench/stability.py" in page.html(r | {"stability": r["stability"][3:]}, note)


def test_surface_volume_of_a_box():
    from fem.problem import box_mesh
    box = box_mesh((2, 3, 1), (1.0, 2.0, 3.0), (-0.5, 0.2, 1.0))
    assert rep.surface_volume(box.X, box.F) == pytest.approx(6.0)
    assert rep.surface_volume(2 * box.X, box.F) == pytest.approx(48.0)


def test_a_scene_chart_is_found_under_its_scene_and_named_when_missing(tmp_path):
    from pipelines.report import charts
    title = "QNN: held-out error vs the CPU-seconds of its ground truth"
    row = lambda rows: next(r for r in rows if r["title"] == title)          # noqa: E731
    dest = tmp_path / "pics"
    dest.mkdir()
    missing = row(charts.stage_charts(tmp_path / "out", dest, "arm"))
    assert missing["file"] is None and "bench/qnn_data.py --scene arm" in missing["note"]
    (tmp_path / "out" / "arm").mkdir(parents=True)
    (tmp_path / "out" / "arm" / "qnn_data_efficiency.png").write_bytes(b"png")
    found = row(charts.stage_charts(tmp_path / "out", dest, "arm"))
    assert (dest / found["file"]).read_bytes() == b"png"
    assert row(charts.stage_charts(tmp_path / "out", dest, "blob"))["file"] is None   # another scene's is not


def test_interleaved_timings_take_turns_within_each_round():
    import time
    from pipelines.report.costs import interleaved_ms
    calls = []

    def fast():
        calls.append("f")

    def slow():
        calls.append("s")
        t = time.perf_counter()
        while time.perf_counter() - t < 2e-4:
            pass

    t = interleaved_ms({"fast": fast, "slow": slow}, repeats=4, inner=3)
    assert calls == ["f", "s"] + (["f"] * 3 + ["s"] * 3) * 4        # a warm-up call each, then turns
    assert t["fast"].shape == t["slow"].shape == (4,)
    assert np.all(t["slow"] >= 0.2)           # each slow call waits 0.2 ms at least
