"""The main job: a scene end to end, reusing whatever is up to date.

mesh → weights → quasistatic dataset → dynamic sequences (train + test
motion) → QNN training → spring fitting → evaluation + report. Every stage is
content-keyed and prints either what it computed or ``reused``; a second run
with nothing changed only checks keys.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from tetmesh.scene import Scene, SceneError, load


def demo(scene: str | Scene, out: Path = Path("out"), workers: int = 2, scheduler: str | None = None,
         progress: bool = True, *, physics=None, qnn_settings=None) -> dict:
    """Run every stage of ``scene`` in order.

    physics : ``pipelines.tasks.Physics`` of the data stages (default: the real
        FEM; tests pass a fake); qnn_settings : ``pipelines.learn.QNNSettings``.

    Returns
    -------
    dict stage -> {'reused': bool, 'seconds': float, 'message': str}, plus
    'report' -> the report.html path and 'seconds' the total wall time.
    """
    from pipelines import stages
    from pipelines.learn import QNNSettings, evaluation_scene, fit_springs, train_qnn
    from pipelines.report import report
    from pipelines.tasks import Physics, default_physics, model_of
    from tetmesh.build import load_model
    out = Path(out)
    scene = scene if isinstance(scene, Scene) else load(scene)
    if scene.regions:                   # a whole character: each region end to end, then composed
        return character_demo(scene, out, workers, scheduler, progress, physics=physics, qnn_settings=qnn_settings)
    t0 = time.perf_counter()
    token = start_run(out / scene.name)
    said: dict = {}

    def record(name, t, reused, message):
        said[name] = {"reused": bool(reused), "seconds": time.perf_counter() - t, "message": message}
        print(f"[demo] {name}: {'reused' if reused else 'computed'} ({said[name]['seconds']:.1f} s)")

    t = time.perf_counter()
    physics = physics or default_physics()
    real = physics.model == Physics().model
    reused = load_model(scene, out) is not None if real else True
    model = model_of(physics, scene, out)
    record("model", t, reused, f"{model.mesh.n_tets} tets, {model.mesh.n_nodes} nodes")
    scene = evaluation_scene(scene, out)
    print(f"[demo] motions: train '{scene.dynamics.train_motion}', test '{scene.dynamics.test_motion}'")

    for name, stage in (("dataset", stages.dataset), ("dynamics", stages.dynamics)):
        t = time.perf_counter()
        rep = stage(scene, out, workers=workers, scheduler=scheduler, progress=progress, physics=physics)
        print(rep.message)
        if rep.task_failures or "missing" in rep.message:
            raise RuntimeError(f"{name} stage incomplete: {rep.message}; run the demo again to resume")
        record(name, t, rep.computed == 0 and not rep.corrupted, rep.message)

    t = time.perf_counter()
    q = train_qnn(scene, out, model=model, settings=qnn_settings or QNNSettings.for_scene(scene))
    record("qnn", t, q.reused, q.message)
    t = time.perf_counter()
    s = fit_springs(scene, out, model=model)
    record("springs", t, s.reused, s.message)
    t = time.perf_counter()
    path, rep_reused = report(scene, out, model=model, with_status=True)
    record("report", t, rep_reused, str(path))
    said["report_path"] = str(path)
    said["seconds"] = time.perf_counter() - t0
    every = all(v["reused"] for v in said.values() if isinstance(v, dict))
    stamp_run(out / scene.name, token, said["seconds"], every)
    print(f"[demo] {scene.name}: done in {said['seconds']:.1f} s"
          + (" — reused everything, nothing recomputed" if every else "")
          + f"; report: {path}")
    return said


def character_demo(scene: str | Scene, out: Path = Path("out"), workers: int = 2, scheduler: str | None = None,
                   progress: bool = True, *, physics=None, qnn_settings=None) -> dict:
    """Run every region of a multi-region scene end to end, then the character report.

    Returns the per-region ``pipelines.demo.demo`` records under 'regions', the report path
    under 'report_path' and the total wall time under 'seconds'."""
    from pipelines.character import character_report, check_motions, cut_error, qs_motion_error, region_models
    from pipelines.store import claim_output, stage_lock
    out = Path(out)
    scene = scene if isinstance(scene, Scene) else load(scene)
    if not scene.regions:
        raise SceneError(f"scene '{scene.name}' has no [[regions]]: run it with pipelines.demo")
    t0 = time.perf_counter()
    d = out / scene.name
    d.mkdir(parents=True, exist_ok=True)
    claim_output(d, scene)
    token = start_run(d)
    models = region_models(scene, out, physics)
    check_motions(scene, models, out)
    print(f"[character] {scene.name}: {len(models)} regions, "
          + ", ".join(f"{r.region_name} {models[r.name].mesh.n_tets} tets" for r in scene.regions))
    per = {}
    for r in scene.regions:
        print(f"[character] region '{r.region_name}'")
        per[r.region_name] = demo(r, out, workers=workers, scheduler=scheduler, progress=progress,
                                   physics=physics, qnn_settings=qnn_settings)
    for r in scene.regions:
        t = time.perf_counter()
        c = cut_error(r, out, models[r.name], physics=physics)
        if c["cut_err_mm"] is None:
            print(f"[character] cut error of '{r.region_name}' not measured: {c['error']}")
        else:
            print(f"[character] cut error of '{r.region_name}': mean {c['cut_err_mm']:.3g} mm, max "
                  f"{c['cut_err_max_mm']:.3g} mm over {c['vertices']} vertices, {c['poses']} poses "
                  f"(grown: {c['grown_tets']} tets) ({time.perf_counter() - t:.1f} s)")
        t = time.perf_counter()
        q = qs_motion_error(r, out, models[r.name], physics=physics)
        print(f"[character] QNN at quasistatic solves of {len(q['frames'])} test-motion frames of "
              f"'{r.region_name}': {q['qnn_qs_motion_err_mm']:.3g} mm (skinning {q['lbs_qs_motion_err_mm']:.3g} mm) "
              f"({time.perf_counter() - t:.1f} s)")
    with stage_lock(d, "character report"):
        path, reused = character_report(scene, out, models)
    every = reused and all(v["reused"] for run in per.values() for v in run.values() if isinstance(v, dict))
    seconds = time.perf_counter() - t0
    stamp_run(d, token, seconds, every)
    print(f"[character] {scene.name}: done in {seconds:.1f} s"
          + (" — reused everything, nothing recomputed" if every else "") + f"; report: {path}")
    return {"regions": per, "report_path": str(path), "seconds": seconds}


#: the file under OUT/<scene>/ listing the demo's completed runs
RUNS = "runs.json"


def _runs(d: Path) -> list:
    try:
        return json.loads((Path(d) / RUNS).read_text())
    except (OSError, ValueError):
        return []


def start_run(d: Path) -> str:
    """Note in ``d/runs.json`` that a run started (a run killed before it ends stays so marked);
    returns the run's token for ``stamp_run``."""
    from pipelines.store import atomic_write_text
    Path(d).mkdir(parents=True, exist_ok=True)
    runs = _runs(d)
    token = f"{time.time():.6f}-{os.getpid()}"
    runs.append({"token": token, "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "seconds": None})
    atomic_write_text(Path(d) / RUNS, json.dumps(runs, indent=1))
    return token


def record_run(d: Path, token: str, seconds: float, reused: bool) -> list:
    """Complete the run ``token`` in ``d/runs.json`` with its wall seconds and whether it reused
    everything; returns every run recorded."""
    from pipelines.store import atomic_write_text
    runs = _runs(d)
    mine = next((r for r in runs if r.get("token") == token), None)
    if mine is None:
        mine = {"token": token}
        runs.append(mine)
    mine |= {"seconds": float(seconds), "reused_everything": bool(reused)}
    atomic_write_text(Path(d) / RUNS, json.dumps(runs, indent=1))
    return runs


def first_run_seconds(runs: list) -> tuple[float, int]:
    """The wall time of the first completed run that computed something, and how many runs were
    started before it and never completed (killed: their work was resumed by it)."""
    done = [i for i, r in enumerate(runs) if r.get("seconds") is not None]
    first = next((i for i in done if not runs[i]["reused_everything"]), done[0])
    return float(runs[first]["seconds"]), sum(r.get("seconds") is None for r in runs[:first])


def stamp_run(d: Path, token: str, seconds: float, reused: bool) -> None:
    """Record this run and write ``first_run_s`` (with ``first_run_resumed``: killed runs before
    it), ``this_run_s`` and ``runs`` into ``d/report.json`` (not part of its key: the report is
    still reused when its inputs are)."""
    from pipelines.store import atomic_write_text
    runs = record_run(d, token, seconds, reused)
    first, killed = first_run_seconds(runs)
    rj = Path(d) / "report.json"
    r = json.loads(rj.read_text())
    r |= {"first_run_s": first, "first_run_resumed": killed, "this_run_s": float(seconds),
          "runs": sum(x.get("seconds") is not None for x in runs)}
    atomic_write_text(rj, json.dumps(r, indent=1))
