"""Timings of paths that must stay interactive (the unit tests check their results, not their speed).

    python3 bench/fast_paths.py [--json] [--runs 5]

- ``rasterise_s``: ``qnn.uvmap.rasterise`` of a ~31k-triangle UV layout at 128 px;
- ``obj_parse_s``: parsing anny's base OBJ (``tetmesh.character.read_obj``), uncached;
- ``demo_reuse_s``: a second ``demo`` of the tiny fake-physics scene with nothing changed
  (only the content-key checks run).

Median of ``--runs`` runs each, against the goals in ``GOALS`` (seconds); prints a table, and
with ``--json`` one JSON object as the last line.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

GOALS = {"rasterise_s": 3.0, "obj_parse_s": 1.0, "demo_reuse_s": 30.0}


def median_seconds(fn, runs: int) -> float:
    ts = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def rasterise_s(runs: int) -> float:
    from qnn import uvmap
    from qnn.synthetic import bar_surface
    s = bar_surface(110)                              # ~31k triangles
    return median_seconds(lambda: uvmap.rasterise(s.uv, s.face_uv, 128), runs)


def obj_parse_s(runs: int) -> float:
    from tetmesh import character
    path = character.anny_data_dir() / "3dobjs" / "base.obj"
    return median_seconds(lambda: character.read_obj(path), runs)


def demo_reuse_s(runs: int) -> float:
    sys.path.insert(0, str(ROOT / "tests" / "pipelines"))       # the tiny scene and fake physics
    import pipeline_fakes as fakes
    from learn_fixtures import TINY_QNN, tiny_scene
    from pipelines.demo import demo
    sc = tiny_scene("tinydemo")
    with tempfile.TemporaryDirectory() as out:
        run = (lambda: demo(sc, Path(out), workers=0, progress=False, physics=fakes.PHYSICS, qnn_settings=TINY_QNN))
        run()                                                    # computes everything once
        return median_seconds(run, runs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)
    res = {name: fn(args.runs) for name, fn in (("rasterise_s", rasterise_s), ("obj_parse_s", obj_parse_s),
                                                ("demo_reuse_s", demo_reuse_s))}
    print(f"{'path':14s} {'seconds':>9s} {'goal':>6s}")
    for k, v in res.items():
        print(f"{k:14s} {v:9.3f} {GOALS[k]:6.1f}  {'ok' if v < GOALS[k] else 'SLOW'}")
    if args.json:
        print(json.dumps(res | {"goals": GOALS}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
