"""bench/dynamics.py on the procedural bar (--quick): the JSON's keys and what they mean."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

KEYS = ("frame_s", "frame_s_before", "speedup", "max_penetration", "ref_err_mm", "newton_iters_median")


def test_quick_bar_run_prints_one_json_object_last_with_the_keys(tmp_path):
    # in its own process: the bench pins numba's and BLAS's threads, which a process sets once
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "dynamics.py"), "--quick", "--json", "--settings",
                          "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert all(k in out for k in KEYS) and out["fallback"] == "procedural bar"
    assert out["speedup"] == out["frame_s_before"] / out["frame_s"]
    assert out["window"] == {"start": 3, "frames": 3} and len(out["per_frame"]["fast"]["seconds"]) == 3
    assert out["max_penetration"] == 0.0 and out["fast_vs_main_mm"] < 1e-3
    # the reference is the finest run (4 steps): each setting's error is against it, and the
    # sub-steps move the trajectory more than the tolerance does
    errs = {r["setting"]: r["ref_err_mm"] for r in out["settings"]}
    assert errs["4 steps, tol 1e-3"] < errs["2 steps"] < errs["tol 1e-05"] and out["ref_err_mm"] > 0
    # second order on the smooth swing: BDF2 is nearer than backward Euler at the same steps,
    # and the 4-step references of the two are apart by less than backward Euler at 1 step
    assert errs["BDF2"] < errs["tol 1e-05"] and 0 < out["reference_gap_mm"] < errs["tol 1e-05"]
    assert abs(out["ref_err_mm_bdf2"] - errs["BDF2"]) < 1e-9 and out["max_penetration_bdf2"] == 0.0
    # the bar's halves never come within 10 % of an edge: a wider barrier changes nothing there
    assert abs(errs["d_hat 10 % edge"] - errs["tol 1e-05"]) < 1e-9 and "d_hat 3 % edge" in errs
    assert (tmp_path / "fem" / "dynamics_settings.png").stat().st_size > 0
    assert out["contact"] == "named pairs" and out["ee_pairs"] == 0      # two bar halves that never meet


def test_whole_surface_run_models_every_surface_pair(tmp_path):
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "dynamics.py"), "--quick", "--json", "--whole-surface",
                          "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["contact"] == "whole surface" and out["fallback"] == "procedural bar"
    assert out["max_penetration"] == 0.0 and isinstance(out["ee_pairs"], int)
