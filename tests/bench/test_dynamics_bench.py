"""bench/dynamics.py on the procedural bar (--quick): the JSON's keys and what they mean."""
import json

from test_stability import _load_bench

dyn = _load_bench("dynamics")

KEYS = ("frame_s", "frame_s_before", "speedup", "max_penetration", "ref_err_mm", "newton_iters_median")


def test_quick_bar_run_prints_one_json_object_last_with_the_keys(tmp_path, capsys, monkeypatch):
    from pipelines.cluster import THREAD_ENV
    for k, v in THREAD_ENV.items():          # the bench pins them: restored after the test
        monkeypatch.setenv(k, v)
    res = dyn.main(["--quick", "--json", "--settings", "--out", str(tmp_path)])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert all(k in out for k in KEYS) and out["fallback"] == "procedural bar"
    assert out["speedup"] == out["frame_s_before"] / out["frame_s"]
    assert out["window"] == {"start": 3, "frames": 3} and len(out["per_frame"]["fast"]["seconds"]) == 3
    assert out["max_penetration"] == 0.0 and out["fast_vs_main_mm"] < 1e-3
    # the reference is the finest run: each setting's error is against it, 4 steps the smallest
    errs = {r["setting"]: r["ref_err_mm"] for r in out["settings"]}
    assert errs["4 steps, tol 1e-5"] < errs["2 steps"] < errs["tol 1e-05"] and out["ref_err_mm"] > 0
    assert (tmp_path / "fem" / "dynamics_settings.png").stat().st_size > 0
    assert res["frame_s"] == out["frame_s"]
