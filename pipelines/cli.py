"""Command line: ``fleshforge <stage> --scene NAME`` (or ``python -m pipelines``).

Every stage is a Python function; this module only parses arguments, calls
it, and turns the project's own errors into a one-line message and exit
code 2 (a traceback is for bugs, not for bad input).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from tetmesh.scene import SceneError


def _scene_args(p: argparse.ArgumentParser, workers: bool = False) -> None:
    p.add_argument("--scene", default="bar", help="scene name in scenes/ or a path to a .toml (default: bar)")
    p.add_argument("--out", type=Path, default=Path("out"), help="output root; results go to OUT/<scene>/ (default: out)")
    if workers:
        p.add_argument("--workers", type=int, default=2, help="local Dask workers (default: 2)")
        p.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler (overrides --workers)")


def _cmd_mesh(a):
    from tetmesh.build import mesh_stage
    mesh_stage(a.scene, a.out)


def _cmd_weights(a):
    from tetmesh.build import scene_model
    scene_model(a.scene, a.out)


def _finished(rep) -> int:
    """Print a stage's report; exit code 1 when a task failed or samples are missing."""
    print(rep.message)
    if not rep.complete:
        print("fleshforge: error: the run is incomplete (a task failed or samples are missing); "
              "fix the error above and rerun to resume", file=sys.stderr)
        return 1
    return 0


def _cmd_dataset(a):
    from pipelines import stages
    from tetmesh.scene import load
    return _finished(stages.dataset(load(a.scene), a.out, workers=a.workers, scheduler=a.scheduler))


def _cmd_dynamics(a):
    from pipelines import stages
    from tetmesh.scene import load
    return _finished(stages.dynamics(load(a.scene), a.out, workers=a.workers, scheduler=a.scheduler))


def _cmd_validate(a):
    from pipelines import stages
    from tetmesh.scene import load
    rep = stages.validate(load(a.scene), a.out)
    print(rep.message if hasattr(rep, "message") else rep)
    return 0 if getattr(rep, "ok", True) else 1


def _cmd_train(a):
    from pipelines.learn import QNNSettings, evaluation_scene, train_qnn
    from tetmesh.scene import load
    sc = load(a.scene)
    train_qnn(evaluation_scene(sc, a.out), a.out, settings=QNNSettings.for_scene(sc))


def _cmd_springs(a):
    from pipelines.learn import evaluation_scene, fit_springs
    from tetmesh.scene import load
    fit_springs(evaluation_scene(load(a.scene), a.out), a.out)


def _cmd_report(a):
    from pipelines.report import report
    report(a.scene, a.out)


def _cmd_demo(a):
    from pipelines.demo import demo
    demo(a.scene, a.out, workers=a.workers, scheduler=a.scheduler)


def _per_region(fn):
    """A stage on a multi-region scene runs on each of its regions in turn (worst exit code)."""
    def run(a):
        from tetmesh.scene import load
        sc = load(a.scene)
        if not sc.regions:
            return fn(a)
        codes = []
        for r in sc.regions:
            print(f"[{a.command}] region '{r.region_name}' -> {Path(a.out) / r.name}")
            codes.append(fn(argparse.Namespace(**(vars(a) | {"scene": r}))) or 0)
        return max(codes)
    return run


COMMANDS = {
    "mesh": (_cmd_mesh, "surface -> region cut -> tetgen -> OUT/<scene>/mesh.{npz,vtu} + quality report", False),
    "weights": (_cmd_weights, "Laplace-propagated skinning weights + bone pins -> OUT/<scene>/model.npz, .vtu, picture", False),
    "dataset": (_cmd_dataset, "quasistatic training pairs -> OUT/<scene>/quasistatic.h5 (only stale samples recomputed)", True),
    "dynamics": (_cmd_dynamics, "backward-Euler sequences with contact -> OUT/<scene>/dynamics.h5", True),
    "validate": (_cmd_validate, "check the scene's datasets: schema, shapes, finiteness, convergence flags", False),
    "train": (_cmd_train, "QNN (PCA+MLP and CNN, the better on validation kept) -> OUT/<scene>/qnn/", False),
    "springs": (_cmd_springs, "per-vertex springs fitted on the train motion -> OUT/<scene>/springs.npz", False),
    "report": (_cmd_report, "evaluation on the test motion -> OUT/<scene>/report.{html,json} + PNGs", False),
    "demo": (_cmd_demo, "the main job end to end on a scene, reusing what is up to date", True),
}


def _check_args(a) -> None:
    """Bad options as one-line errors naming the option and the fix, before any work."""
    out = Path(a.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is not a directory; pass a directory (it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".fleshforge-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"--out {out} is not writable ({e.strerror}); pass a directory you can write to") from None
    if getattr(a, "workers", 0) < 0:
        raise ValueError(f"--workers {a.workers}: pass 0 (run in this process) or more")
    if getattr(a, "scheduler", None):
        from pipelines.cluster import scheduler_address
        scheduler_address(a.scheduler)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleshforge", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="STAGE")
    for name, (fn, help_, workers) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        _scene_args(sp, workers)
        sp.set_defaults(fn=fn if name == "demo" else _per_region(fn))
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        _check_args(args)
        rc = args.fn(args)
    except (SceneError, ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"fleshforge {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fleshforge {args.command}: interrupted; completed samples are kept, run again to resume",
              file=sys.stderr)
        return 130
    return int(rc or 0)
