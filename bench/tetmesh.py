"""Benchmark of the tetrahedralization stage on the MakeHuman body.

Measures (median of ``--runs`` runs each, same process):
- the whole body (``scenes/body.toml`` settings with ``max_volume`` =
  ``--max-volume``, default 1e-6 m^3, chosen for >= 100k tets): TetGen
  through ``tetrahedralize`` against the bare TetGen CLI on the same input
  (the wrapper's overhead ratio), and the ``-d`` self-intersection check;
- the Laplace weight propagation of every weighted bone (factor once, all
  bones as right-hand sides) against one bone alone (what factoring once buys);
- the ``arm`` scene's region of interest: cut + cap, then TetGen.

``python3 bench/tetmesh.py [--json] [--runs 5]``; with ``--json`` the last
stdout line is one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from tetmesh.character import load_anny  # noqa: E402
from tetmesh.quality import quality  # noqa: E402
from tetmesh.scene import load  # noqa: E402
from tetmesh.surface import region_surface  # noqa: E402
from tetmesh.tetgen import (TetgenSettings, self_intersections, tetgen_binary,  # noqa: E402
                            tetrahedralize, write_smesh)
from tetmesh.weights import harmonic_extension, laplacian, propagate_weights  # noqa: E402

GOALS = {"tetgen_s": 5.0, "weights_s": 5.0}
#: the body at >= 100k tets with margin (coarser than the body scene's own 5e-7)
BODY_MAX_VOLUME = 1e-6


CPU = {}   # name -> median CPU seconds (this process + its children: TetGen)


def cpu_seconds() -> float:
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + c.ru_utime + c.ru_stime


def timed(f, runs: int, name: str = ""):
    """(median wall seconds, last result) of ``runs`` calls of ``f()``; the median
    CPU seconds go to ``CPU[name]`` (the machine is shared: wall time is noisy)."""
    ts, cs, out = [], [], None
    for _ in range(runs):
        t0, c0 = time.perf_counter(), cpu_seconds()
        out = f()
        ts.append(time.perf_counter() - t0)
        cs.append(cpu_seconds() - c0)
    if name:
        CPU[name] = statistics.median(cs)
    return statistics.median(ts), out


def settings(scene, check=False, max_volume=None) -> TetgenSettings:
    m = scene.mesh
    return TetgenSettings(max_volume=m.max_volume if max_volume is None else max_volume,
                          radius_edge=m.radius_edge,
                          min_dihedral=m.min_dihedral, check_intersections=check)


def bare_tetgen(V, F, s: TetgenSettings, runs: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        write_smesh(Path(tmp) / "b.smesh", V, F)
        cmd = [tetgen_binary(), s.switches(), "b.smesh"]
        t, _ = timed(lambda: subprocess.run(cmd, cwd=tmp, capture_output=True, check=True), runs)
    return t


def measure(runs: int, max_volume: float = BODY_MAX_VOLUME) -> dict:
    r = {}
    body = load("body")
    ch = load_anny(body.character.rig)
    s = settings(body, max_volume=max_volume)
    r["tetgen_s"], mesh = timed(lambda: tetrahedralize(ch.V, ch.F, s), runs, "tetgen_cpu_s")
    r["tetgen_cli_s"] = bare_tetgen(ch.V, ch.F, s, runs)
    r["tetgen_wrapper_ratio"] = r["tetgen_s"] / r["tetgen_cli_s"]
    r["self_intersect_s"], faces = timed(lambda: self_intersections(ch.V, ch.F), 1)
    r["self_intersecting_faces"] = int(len(faces))
    q = quality(mesh)
    r.update(body_tets=mesh.n_tets, body_nodes=mesh.n_nodes, body_max_volume=s.max_volume,
             min_dihedral_deg=q["min_dihedral_deg"], radius_edge_max=q["radius_edge_max"],
             inverted=q["inverted"])

    r["weights_s"], (W, ws) = timed(lambda: propagate_weights(mesh, ch.W), runs, "weights_cpu_s")
    r["weights_bones"] = int((np.abs(ch.W).max(axis=0) > 0).sum())
    r["weights_solver"] = ws.solver
    r["min_weight_raw"], r["min_weight"], r["weight_sum_err"] = ws.min_weight_raw, ws.min_weight, ws.max_sum_err
    r["laplacian_s"], K = timed(lambda: laplacian(mesh), runs)
    one = ch.W[:mesh.n_surface, int(np.argmax(ch.W.sum(axis=0)))]
    r["weights_one_bone_s"], _ = timed(lambda: harmonic_extension(mesh, one), runs)
    r["weights_all_vs_one_ratio"] = r["weights_s"] / r["weights_one_bone_s"]

    arm = load("arm")
    r["roi_cut_s"], surf = timed(lambda: region_surface(ch, arm.region.bones, arm.region.threshold), runs)
    r["roi_tetgen_s"], roi = timed(lambda: tetrahedralize(surf.V, surf.F, settings(arm)), runs)
    r.update(roi_tets=roi.n_tets, roi_nodes=roi.n_nodes, roi_cap_nodes=int(surf.cap.sum()),
             roi_min_dihedral_deg=quality(roi)["min_dihedral_deg"])
    r.update(CPU)
    r["load_average_1min"] = os.getloadavg()[0]
    r["runs"] = runs
    r["goals_met"] = all(r[k] <= v for k, v in GOALS.items())
    r["goals_met_cpu"] = all(CPU[k.replace("_s", "_cpu_s")] <= v for k, v in GOALS.items())
    return r


def table(r: dict) -> str:
    rows = [
        ("body tets / nodes", f"{r['body_tets']} / {r['body_nodes']}  (max_volume {r['body_max_volume']:g})"),
        ("tetgen (wrapper)", f"{r['tetgen_s']:.2f} s wall, {r['tetgen_cpu_s']:.2f} s CPU  "
                             f"(goal <= {GOALS['tetgen_s']:g} s; load average {r['load_average_1min']:.1f})"),
        ("tetgen (bare CLI)", f"{r['tetgen_cli_s']:.2f} s  -> wrapper x{r['tetgen_wrapper_ratio']:.2f}"),
        ("tetgen -d check", f"{r['self_intersect_s']:.2f} s  ({r['self_intersecting_faces']} faces)"),
        ("min dihedral", f"{r['min_dihedral_deg']:.2f} deg  (radius-edge max {r['radius_edge_max']:.3g}, "
                         f"{r['inverted']} inverted)"),
        ("weights, all bones", f"{r['weights_s']:.2f} s wall, {r['weights_cpu_s']:.2f} s CPU for "
                               f"{r['weights_bones']} bones ({r['weights_solver']}; "
                               f"goal <= {GOALS['weights_s']:g} s)"),
        ("weights, one bone", f"{r['weights_one_bone_s']:.2f} s  -> all/one x{r['weights_all_vs_one_ratio']:.2f}"),
        ("laplacian assembly", f"{r['laplacian_s']:.2f} s"),
        ("min weight", f"{r['min_weight_raw']:.3g} raw -> {r['min_weight']:.3g} clamped; "
                       f"max |sum-1| {r['weight_sum_err']:.1e}"),
        ("arm ROI", f"{r['roi_tets']} tets, {r['roi_cap_nodes']} cap nodes; cut {r['roi_cut_s']:.2f} s, "
                    f"tetgen {r['roi_tetgen_s']:.2f} s"),
    ]
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--runs", type=int, default=5, help="timed runs per measurement (median)")
    ap.add_argument("--max-volume", type=float, default=BODY_MAX_VOLUME,
                    help="TetGen -a bound for the body, m^3 (default %(default)g)")
    a = ap.parse_args(argv)
    r = measure(max(1, a.runs), a.max_volume)
    print(table(r))
    if a.json:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
