"""The main job: a scene end to end, reusing whatever is up to date.

mesh → weights → quasistatic dataset → dynamic sequences (train + test
motion) → QNN training → spring fitting → evaluation + report. Every stage is
content-keyed and prints either what it computed or ``reused``; a second run
with nothing changed only checks keys.
"""
from __future__ import annotations

import time
from pathlib import Path

from tetmesh.scene import Scene, load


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
    t0 = time.perf_counter()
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
    q = train_qnn(scene, out, model=model, settings=qnn_settings or QNNSettings())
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
    print(f"[demo] {scene.name}: done in {said['seconds']:.1f} s"
          + (" — reused everything, nothing recomputed" if every else "")
          + f"; report: {path}")
    return said
