"""The main job's report: ``OUT/<scene>/report.html`` + ``report.json`` + PNGs.

Everything shown is read from files the pipeline wrote (``dynamics.h5``,
``quasistatic.h5``, ``qnn/``, ``springs.npz``, the stage charts and
``fem/stability.json`` of ``bench/stability.py``) or measured live here (cost per
frame); nothing is typed in by hand. This module only orchestrates: ``evaluate``
(errors, gains, the skinning row), ``costs``, ``figures``, ``scope``, ``charts``,
``page`` (the Jinja2 template) and ``key`` (the cache key).

- evaluation on the scene's TEST motion (the springs are fitted on the TRAIN
  motion; the QNN only ever sees quasistatic poses): per-frame mean vertex error (mm) against the
  backward-Euler ground truth of skinning, skinning + QNN, skinning + QNN +
  springs (closed-form update from rest, paper Eq. 7-13);
- cost per frame (ms, median of repeated runs in this process) of each, and the
  full simulation's s/frame from the dynamics stats;
- the stability table: small problems where a standard method fails and what
  ours does instead (``bench/stability.py``, plus the skinning row of this scene);
- what the scene modelled and left out, with the whole-body estimate.

``report.json`` holds every number; ``report(...)`` is cached on the content
keys of its inputs (a second call with nothing changed reuses the files).
"""
from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path

import numpy as np

from pipelines import manifest

from .charts import stage_charts, stability_rows
from .costs import frame_costs, median_ms
from .evaluate import MotionErrors, motion_errors, skinning_row, springs_gain, surface_volume
from .figures import error_pictures, pareto, save, up_front
from .key import REPORT_VERSION, inputs_key
from .page import html
from .scope import scope

__all__ = ["report", "frame_costs", "median_ms", "MotionErrors", "motion_errors", "skinning_row",
           "springs_gain", "surface_volume", "scope", "inputs_key", "REPORT_VERSION"]

#: test-motion frames drawn coloured by error
PICTURE_FRAMES = 3


def report(scene, out: Path = Path("out"), model=None, with_status: bool = False, force: bool = False):
    """Evaluate the scene's pipeline outputs on its TEST motion and write the report.

    Returns the path of ``OUT/<scene>/report.html`` (with ``with_status``: a
    tuple (path, reused)). Reuses the files when the inputs' keys are unchanged.
    """
    from pipelines.learn import evaluation_scene, load_springs, motion_data, qnn_dir
    from qnn.infer import QNN
    from tetmesh.scene import Scene, load
    scene = scene if isinstance(scene, Scene) else load(scene)
    out = Path(out)
    scene = evaluation_scene(scene, out)
    d = out / scene.name
    html_path, json_path = d / "report.html", d / "report.json"
    key = inputs_key(scene, out)
    old = manifest.read_json(json_path)
    if not force and old and old.get("key") == key and html_path.exists():
        print(f"[report] {scene.name}: reused ({html_path})")
        return (html_path, True) if with_status else html_path

    t0 = time.perf_counter()
    if model is None:
        from tetmesh.build import scene_model
        model = scene_model(scene, out, verbose=False)
    pics = d / "report"
    pics.mkdir(parents=True, exist_ok=True)
    qman = manifest.read_json(qnn_dir(scene.name, out) / "manifest.json")
    sman = manifest.read_json(d / "springs.json")
    if not qman or not sman:
        raise FileNotFoundError(f"{d}: run the qnn and springs stages first (python3 -m pipelines demo)")
    qnn = QNN.load(qnn_dir(scene.name, out) / "qnn.pt")
    params = load_springs(d / "springs.npz")
    test = motion_data(d / "dynamics.h5", scene.dynamics.test_motion)
    train = motion_data(d / "dynamics.h5", scene.dynamics.train_motion)
    ev, ev_train = motion_errors(model, qnn, params, test), motion_errors(model, qnn, params, train)
    err = {k: float(v.mean()) for k, v in ev.per_frame_mm.items()}
    cost = frame_costs(model, qnn, params, test.theta)
    sim_s = ev.sim_s_per_frame
    from qnn.train import pose_split
    from qnn.config import TrainConfig
    tcfg = TrainConfig.from_dict(dict(qnn.train_config.to_dict()))
    P = int(manifest.read_json(qnn_dir(scene.name, out) / "manifest.json")["poses"])
    test_idx = pose_split(P, tcfg.fractions, tcfg.seed).test
    rows, note = stability_rows(out)
    rows = rows + [skinning_row(model, qnn, d / "quasistatic.h5", np.asarray(test_idx, np.int64))]
    sc = scope(model, out, sim_s)
    import h5py
    from pipelines.stages.validate import multi_equilibrium
    with h5py.File(d / "quasistatic.h5", "r") as f:
        multi, compared = multi_equilibrium(f)
        dataset = {"poses": int(f["x_qs"].shape[0]), "multi_equilibrium": multi, "compared": compared}

    # pictures
    from springs.plots import error_curves_png, param_heatmap_png
    up, front = up_front(model)
    N = len(ev.t)
    frames = sorted({int(i) for i in np.linspace(N // 5, N - 1, PICTURE_FRAMES)})
    files = {}
    files["pareto"] = save(pareto({
        "skinning": (cost["skinning_ms"], err["skinning"]),
        "skinning + QNN": (cost["qnn_ms"], err["qnn"]),
        "skinning + QNN + springs": (cost["qnn_springs_ms"], err["springs"]),
        "full simulation (backward Euler)": (1000.0 * sim_s, 0.0)}), pics / "pareto.png", 110).name
    labels = {"skinning": "skinning", "qnn": "skinning + QNN", "springs": "skinning + QNN + springs"}
    files["errors_test"] = error_curves_png(
        pics / "errors_test.png", ev.t, {labels[k]: v for k, v in ev.per_frame_mm.items()},
        title=f"test motion '{ev.motion}' (unseen): per-frame error", ylabel="mean vertex error [mm]").name
    files["errors_train"] = error_curves_png(
        pics / "errors_train.png", ev_train.t, {labels[k]: v for k, v in ev_train.per_frame_mm.items()},
        title=f"train motion '{ev_train.motion}' (springs fitted here)", ylabel="mean vertex error [mm]").name
    n = model.mesh.n_surface
    V, F = model.mesh.X[:n], np.asarray(model.mesh.F)
    files["error_pictures"] = save(error_pictures(F, up, ev, frames), pics / "error_pictures.png", 90).name
    for name, vals, title, div in (
            ("ks", np.log10(params.ks), "log10 ks [1/s²]", False),
            ("kd", np.log10(np.maximum(params.kd, 1e-12)), "log10 kd [1/s]", False),
            ("disc", np.sign(params.discriminant) * np.log10(1 + np.abs(params.discriminant)),
             "kd² − 4ks (sign · log10(1+|·|)): < 0 underdamped", True)):
        files[f"heat_{name}"] = param_heatmap_png(pics / f"heat_{name}.png", V, F, vals, title, up=up,
                                                  front=front, diverging=div).name
    for k in qman["models"]:
        p = qnn_dir(scene.name, out) / f"loss_{k}.png"
        if p.exists():
            shutil.copyfile(p, pics / f"qnn_loss_{k}.png")
            files[f"qnn_loss_{k}"] = f"qnn_loss_{k}.png"
    charts = stage_charts(out, pics, scene.name)

    gain = springs_gain(err["springs"], err["qnn"])
    result = {
        "key": key, "scene": scene.name, "tets": int(model.mesh.n_tets), "nodes": int(model.mesh.n_nodes),
        "surface_vertices": int(n), "train_motion": scene.dynamics.train_motion,
        "test_motion": scene.dynamics.test_motion, "test_frames": int(N), "fps": float(test.fps),
        "lbs_err_mm": err["skinning"], "qnn_err_mm": err["qnn"], "springs_err_mm": err["springs"],
        "springs_gain": gain, "springs_gain_goal": 0.3,
        "train_lbs_err_mm": float(ev_train.per_frame_mm["skinning"].mean()),
        "train_qnn_err_mm": float(ev_train.per_frame_mm["qnn"].mean()),
        "train_springs_err_mm": float(ev_train.per_frame_mm["springs"].mean()),
        "max_frame_err_mm": {k: float(v.max()) for k, v in ev.per_frame_mm.items()},
        "runtime_ms_per_frame": cost["qnn_springs_ms"], "cost_ms_per_frame": cost,
        "sim_s_per_frame": sim_s, "speedup_vs_sim": 1000.0 * sim_s / cost["qnn_springs_ms"],
        "qnn": {"kind": qman["kind"], "models": qman["models"], "split": qman["split"]},
        "qnn_heldout_err_mm": qman["models"][qman["kind"]]["test_mm"],
        "lbs_heldout_err_mm": qman["models"][qman["kind"]]["lbs_test_mm"],
        "springs": {k: sman[k] for k in sman if k != "key"},
        "springs_params": {f"{name}_p{q}": float(np.percentile(v, q)) for name, v in
                           (("ks", params.ks), ("kd", params.kd), ("disc", params.discriminant))
                           for q in (5, 50, 95)} | {"underdamped_fraction": float(np.mean(params.discriminant < 0))},
        "dataset": dataset, "stability": rows, "scope": sc, "stage_charts": charts, "files": files,
        "picture_frames": frames, "seconds": time.perf_counter() - t0,
    }
    json_path.write_text(json.dumps(result, indent=1, default=_json_default))
    from pipelines.player import player_html
    player = player_html(F, float(test.fps), {"ground truth": ev.x_D, "skinning": ev.x["skinning"],
                                              "skinning + QNN": ev.x["qnn"], "+ springs": ev.x["springs"]},
                         {"skinning": ev.per_vertex_mm["skinning"], "skinning + QNN": ev.per_vertex_mm["qnn"],
                          "+ springs": ev.per_vertex_mm["springs"]},
                         title=f"{scene.name}: '{ev.motion}' (unseen)", up=up, front=front)
    html_path.write_text(html(result, None if len(rows) > 1 else note, player))
    print(f"[report] {scene.name}: lbs {err['skinning']:.3f} mm, qnn {err['qnn']:.3f} mm, springs "
          f"{err['springs']:.3f} mm (gain {gain:.2f}); {cost['qnn_springs_ms']:.3g} ms/frame vs "
          f"{sim_s:.3g} s/frame simulated -> {html_path}")
    return (html_path, False) if with_status else html_path


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        v = o.item()
        return v if not isinstance(v, float) or math.isfinite(v) else None
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
