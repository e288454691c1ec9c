"""Time against accuracy of the quasistatic solve: mesh resolution x Newton tolerance.

Problem: the procedural bending bar (fem.problem.bending_bar, a 4x1x1 cantilever under a
dead end load, large deflection). Accuracy: relative error of the tip displacement (centroid
of the end face) against a fine reference mesh solved to 1e-11. Each point is one solve
(median seconds of --repeats). Writes out/fem/qs_time_vs_accuracy.png.

    python3 bench/quasistatic_chart.py [--json] [--quick]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import argparse  # noqa: E402
import json  # noqa: E402

import numpy as np  # noqa: E402

from fem.newton import NewtonSettings, newton  # noqa: E402
from fem.problem import bending_bar  # noqa: E402

OUT = Path(__file__).resolve().parent.parent / "out" / "fem" / "qs_time_vs_accuracy.png"


def tip(p, x) -> np.ndarray:
    """(3,) displacement of the end-face centroid."""
    end = np.abs(p.mesh.X[:, 0] - 4.0) < 1e-9
    return (x.reshape(-1, 3)[end] - p.mesh.X[end]).mean(axis=0)


def solve(cells, tol, repeats):
    p = bending_bar(cells, load=0.02)
    times, res = [], None
    for _ in range(repeats):
        res = newton(p.potential, p.x0, p.fixed, NewtonSettings(tol=tol, max_iters=100))
        times.append(res.stats.seconds)
    return p, res, float(np.median(times))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--quick", action="store_true", help="coarser sweep (CI smoke run)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    resolutions = [(8, 2, 2), (16, 4, 4), (24, 6, 6)] + ([] if a.quick else [(32, 8, 8)])
    ref_cells = (24, 6, 6) if a.quick else (40, 10, 10)
    tols = [1e-2, 3e-3, 1e-3, 1e-4, 1e-6, 1e-8]
    solve(resolutions[0], 1e-6, 1)                       # warm-up: numba compile
    pr, rr, tr = solve(ref_cells, 1e-11, 1)
    ref = tip(pr, rr.x)
    print(f"reference: {pr.mesh.n_tets} tets, tip displacement {ref.round(5).tolist()}, {tr:.1f} s")
    rows = []
    print(f"{'tets':>7}{'tol':>9}{'iters':>7}{'seconds':>9}{'tip error':>11}")
    for cells in resolutions:
        for tol in tols:
            p, res, sec = solve(cells, tol, a.repeats)
            err = float(np.linalg.norm(tip(p, res.x) - ref) / np.linalg.norm(ref))
            rows.append(dict(tets=p.mesh.n_tets, tol=tol, iterations=res.stats.iterations, seconds=sec, error=err))
            print(f"{p.mesh.n_tets:>7}{tol:>9.0e}{res.stats.iterations:>7}{sec:>9.3f}{err:>11.2e}")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for tets in sorted({r["tets"] for r in rows}):
        pts = [r for r in rows if r["tets"] == tets]
        ax.loglog([r["seconds"] for r in pts], [r["error"] for r in pts], "o-", label=f"{tets} tets")
        for r in pts:
            ax.annotate(f"{r['tol']:.0e}", (r["seconds"], r["error"]), fontsize=6, alpha=0.7,
                        xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("solve time (s, median)")
    ax.set_ylabel("relative tip-displacement error")
    ax.set_title(f"Quasistatic bending bar: resolution x Newton tolerance\n(reference {pr.mesh.n_tets} tets, tol 1e-11)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(a.out, dpi=130)
    print(f"wrote {a.out}")
    if a.json:
        print(json.dumps(dict(reference_tets=pr.mesh.n_tets, reference_s=tr, points=rows, png=str(a.out))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
