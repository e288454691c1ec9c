"""The stage charts and the stability rows the benchmarks wrote, found in ``out/`` (or the
repository's ``out/``) and collected next to the report."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

STAGE_CHARTS = (
    ("quasistatic: resolution x tolerance", ("fem/qs_time_vs_accuracy.png",),
     "python3 bench/quasistatic_chart.py"),
    ("integrators: error vs cost", ("springs/error_vs_cost.png",), "python3 bench/springs.py"),
    ("integrators: large-step stability", ("springs/stability.png",), "python3 bench/springs.py"),
    ("dynamics: symplectic vs backward Euler", ("fem/stability_dynamics.png",),
     "python3 bench/dynamics.py --quick --stability"),
    ("dynamics: cost vs error of the solver settings", ("fem/dynamics_settings.png",),
     "python3 bench/dynamics.py --settings"),
    ("QNN models: error vs time", ("qnn/error_vs_time.png",), "python3 bench/qnn.py"),
    ("QNN: held-out error vs the CPU-seconds of its ground truth", ("{scene}/qnn_data_efficiency.png",),
     "python3 bench/qnn_data.py --scene {scene}"),
)
#: the scene-independent stability rows (``bench/stability.py``)
STABILITY = (("fem/stability.json",), "python3 bench/stability.py")


def chart_path(out: Path, rels, scene: str = "") -> Path | None:
    """The first of the relative paths ``rels`` (``{scene}`` filled in) found under ``out`` or
    the repository's ``out/``."""
    rels = [rel.format(scene=scene) for rel in rels]
    return next((r / rel for r in (Path(out), REPO / "out") for rel in rels if (r / rel).exists()), None)


def charts_found(out: Path, scene: str = "") -> list:
    """(path, mtime) of each stage chart and of the stability rows found: a new or redrawn one
    refreshes the report."""
    found = [chart_path(out, rels, scene) for _, rels, _ in STAGE_CHARTS] + [chart_path(out, STABILITY[0])]
    return [(str(p), p.stat().st_mtime_ns) if p else None for p in found]


def stage_charts(out: Path, dest: Path, scene: str = "") -> list[dict]:
    """Copy the stage charts found in ``out/`` (or the repo's ``out/``) next to the report."""
    rows = []
    for title, rels, cmd in STAGE_CHARTS:
        found = chart_path(out, rels, scene)
        if found is None:
            rows.append({"title": title, "file": None, "note": f"not generated (run `{cmd.format(scene=scene)}`)"})
            continue
        name = "stage_" + "_".join(found.parts[-2:])
        shutil.copyfile(found, dest / name)
        rows.append({"title": title, "file": name, "note": f"from {found}"})
    return rows


def stability_rows(out: Path) -> tuple[list[dict], str]:
    """The rows ``bench/stability.py`` wrote (``STABILITY``) and where they came from; no rows
    and a note naming the command when it has not run."""
    found = chart_path(out, STABILITY[0])
    if found is None:
        return [], f"not generated (run `{STABILITY[1]}`; make charts does)"
    return json.loads(found.read_text()), f"from {found}"
