"""Assemble ``quasistatic.h5`` from the per-sample store (schema in ``pipelines.store``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipelines.stages.surface import surface
from pipelines.store import QUASISTATIC_SCHEMA, SampleStore, StoreError, common_attrs, open_h5, write_h5

# the code the published file's content hash covers (a change rewrites it from the samples)
CODE = (Path(__file__), Path(__file__).with_name("surface.py"))


def failed_count(path: Path) -> int:
    try:
        with open_h5(path) as f:
            return int(len(f["failed/sample_id"])) if "failed/sample_id" in f else 0
    except StoreError:
        return 0


def sensitivity_arrays(good, n: int) -> dict:
    """``dd_local (P, k, n, 3)``, ``sens_columns (k,)``, ``has_sens (P,)`` from the samples'
    ``dD_dtheta (k, N, 3)`` (the surface nodes are the first n) where any has one, else {}.

    good : [(index, sample dict)]; a sample without a sensitivity (or with other columns)
    keeps zeros and ``has_sens = False`` rather than being dropped."""
    first = next((s for _, s in good if "dD_dtheta" in s), None)
    if first is None:
        return {}
    cols = np.asarray(first["dD_columns"], np.int64)
    has = np.array(["dD_dtheta" in s and np.array_equal(s["dD_columns"], cols) for _, s in good], bool)
    dd = np.zeros((len(good), len(cols), n, 3), np.float32)
    for p in np.flatnonzero(has):
        dd[p] = good[p][1]["dD_dtheta"][:, :n]
    return {"dd_local": (dd, np.float32), "sens_columns": (cols, np.int64), "has_sens": (has, bool)}


def _stack(items, name, shape, dtype):
    return np.stack([s[name] for _, s in items]).astype(dtype) if items else np.zeros((0,) + shape, dtype)


def sample_arrays(good, model) -> dict:
    """The per-pose arrays of ``quasistatic.h5`` (name -> (array, dtype)) of the solved samples
    ``good`` [(sample id, sample dict)]: what the QNN reads, in the file or in memory."""
    b = model.skeleton.n_bones
    n, N = model.mesh.n_surface, model.mesh.n_nodes
    root = {"theta": (_stack(good, "theta", (b, 3), np.float64), np.float64),
            "x_skin": (_stack(good, "x_skin", (n, 3), np.float32), np.float32),
            "x_qs": (np.stack([s["x"][:n] for _, s in good]) if good else np.zeros((0, n, 3)), np.float32),
            "d_local": (_stack(good, "d_local", (n, 3), np.float32), np.float32),
            "A_rot": (_stack(good, "A_rot", (n, 3, 3), np.float32), np.float32),
            "x_qs_volume": (_stack(good, "x", (N, 3), np.float32), np.float32),
            "converged": (np.ones(len(good), bool), bool),
            "sample_id": (np.array([i for i, _ in good], np.int64), np.int64)}
    root.update(sensitivity_arrays(good, n))
    return root


def training_data(scene, model, store: SampleStore, keys, ids):
    """The solved samples of ``keys`` (sample ids ``ids``) as ``qnn.data.QuasistaticData``,
    in memory: what ``load_quasistatic`` reads from the file these samples would publish."""
    from qnn.data import QuasistaticData
    good = [(int(i), s) for i, k in zip(ids, keys) if (s := store.load(k)) is not None]
    a = {k: np.asarray(v, t) for k, (v, t) in sample_arrays(good, model).items()}
    surf = {k: np.asarray(v, t) for k, (v, t) in surface(model).items()}
    return QuasistaticData(
        scene=scene.name, rig=scene.character.rig, bones=tuple(model.skeleton.names),
        joints=tuple(scene.poses.joints), code_version="in-memory", scene_hash="in-memory",
        theta=a["theta"], x_skin=a["x_skin"], x_qs=a["x_qs"], d_local=a["d_local"], sample_id=a["sample_id"],
        uv=surf["uv"], face_uv=surf["face_uv"], F=surf["F"], source=surf["source"], A_rot=a["A_rot"],
        dd_local=a.get("dd_local"), sens_columns=a.get("sens_columns"), has_sens=a.get("has_sens"))


def quasistatic(scene, model, store: SampleStore, keys, thetas, content, code, path, ids=None,
                unselected: int = 0, selection=None) -> dict:
    """Gather the per-sample files into ``quasistatic.h5`` (atomically); returns the counts of
    failed, missing and multi-equilibrium samples.

    ids : the sample id of each key (default its position); unselected : poses of the budget
    whose wave is not selected yet (counted missing); selection : the records of the selected
    waves ('active', ``quasistatic.Selector``), written to /selection."""
    ids = list(range(len(keys))) if ids is None else [int(i) for i in ids]
    good, bad, missing = [], [], int(unselected)
    for i, k, th in zip(ids, keys, thetas):
        s = store.load(k)
        if s is not None:
            good.append((i, s))
            continue
        f = store.load(k, failed=True)
        if f is not None:
            bad.append((i, dict(f, theta=th)))
        else:
            missing += 1
    b = model.skeleton.n_bones

    def stat(items, name, dtype, default=0):
        return np.array([s["stats"].get(name, default) for _, s in items], dtype)

    secs = stat(good, "seconds", np.float64)
    multi = stat(good, "multi_equilibrium", bool, False)
    attrs = common_attrs(scene, model, QUASISTATIC_SCHEMA, code,
                         content if not missing else "incomplete:" + content)
    attrs.update(d_local_frame="R^T (x_qs - x_skin), R = polar rotation of the blended LBS 3x3",
                 qs_solve_s=float(np.median(secs)) if len(secs) else 0.0,
                 poses_total=len(keys) + int(unselected), poses_missing=missing)
    root = sample_arrays(good, model)
    stats = {"iterations": (stat(good, "iterations", np.int64), np.int64),
             "residual": (stat(good, "residual", np.float64, np.nan), np.float64),
             "seconds": (secs, np.float64),
             "sensitivity_seconds": (stat(good, "sensitivity_seconds", np.float64, np.nan), np.float64),
             "warm": (stat(good, "warm", bool, False), bool),
             "start": (np.array([str(s["stats"].get("start", "")) for _, s in good], dtype="S9"), "S9"),
             "energy": (stat(good, "energy", np.float64, np.nan), np.float64),
             "retried": (stat(good, "retried", bool, False), bool),
             "compared": (np.array(["other_converged" in s["stats"] for _, s in good], bool), bool),
             "other_energy": (stat(good, "other_energy", np.float64, np.nan), np.float64),
             "multi_equilibrium": (multi, bool)}
    failed = {"theta": (_stack(bad, "theta", (b, 3), np.float64), np.float64),
              "sample_id": (np.array([i for i, _ in bad], np.int64), np.int64)}
    failed_stats = {"iterations": (stat(bad, "iterations", np.int64), np.int64),
                    "residual": (stat(bad, "residual", np.float64, np.nan), np.float64),
                    "seconds": (stat(bad, "seconds", np.float64), np.float64),
                    "message": (np.array([str(s["stats"].get("message", "")) for _, s in bad], dtype="S"), "S")}
    if not bad:
        failed_stats["message"] = (np.zeros(0, "S1"), "S1")
    groups = {"": root, "stats": stats, "surface": surface(model), "failed": failed, "failed/stats": failed_stats}
    if selection:
        groups["selection"] = {"trained_on": (np.array([r["trained_on"] for r in selection]), np.int64),
                               "candidates": (np.array([r["candidates"] for r in selection]), np.int64),
                               "seconds": (np.array([r["seconds"] for r in selection]), np.float64)}
    write_h5(path, attrs, groups)
    return {"failed": len(bad), "missing": missing, "multi": int(multi.sum())}
