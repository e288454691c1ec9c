"""The stability table's physics (bench/stability.py): the standard method fails, ours does not."""
import json
import sys
from pathlib import Path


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


stab = _load_bench("stability")


def test_inverted_element_plain_fails_invertible_returns_to_rest():
    c = stab.inverted_element_case()
    assert c.numbers["J_start"] < 0
    assert c.standard_failed and c.numbers["plain_failed"]
    assert c.ours_succeeded and c.numbers["distance_to_rest_m"] < 1e-6


def test_explicit_euler_diverges_backward_euler_bounded():
    c = stab.explicit_step_case()
    ex = c.numbers["explicit_max_displacement_m"]
    assert c.standard_failed and (ex is None or ex > 1.0)
    assert c.ours_succeeded and c.numbers["backward_max_displacement_m"] < 0.01
    # below the explicit limit the same integrator is fine: the row is about the step size
    ok = stab.explicit_step_case(omega_h=1.5, steps=60)
    assert not ok.standard_failed


def test_newton_needs_line_search_on_large_pose_change():
    c = stab.newton_line_search_case()
    assert c.standard_failed and not c.numbers["no_ls_converged"]
    assert c.ours_succeeded and c.numbers["ls_residual"] < 1e-6


def test_bench_writes_the_rows_and_a_json_last_line(tmp_path, capsys):
    dest = tmp_path / "fem" / "stability.json"
    assert stab.main(["--json", "--out", str(dest)]) == 0
    rows = json.loads(dest.read_text())
    assert [r["case"] for r in rows] == [c.case for c in stab.stability_cases()]
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"] == rows
