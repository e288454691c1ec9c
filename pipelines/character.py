"""The whole character: a multi-region scene run region by region, composed onto one surface.

A scene with ``[[regions]]`` (``tetmesh.scene``) is a character of which only
some parts are simulated. Each region is a whole single-region scene named
``<scene>/<region>``: it is cut, capped, meshed and run through every stage on
its own (its poses and frames are Dask tasks), into ``OUT/<scene>/<region>/``.
Their results are then composed onto the character's whole surface by
``tetmesh.compose`` (the rule: a weighted mean of the regions' displacements,
each region's weight rising from 0 at its caps; skinning where no region is),
and ``OUT/<scene>/report.{json,html}`` reports the whole body and each region.

Bad input is found before any solve: a bone the rig lacks (any region), a cut
that leaves no closed manifold surface or one TetGen finds self-intersecting
(each region is cut and meshed first), a contact pair outside its region (at
parse time): each a ``SceneError`` naming the region key and the fix.
"""
from __future__ import annotations

import inspect
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

import tetmesh.compose
from tetmesh.scene import Scene, SceneError


def region_models(scene: Scene, out: Path, physics=None) -> dict:
    """Every region's model (cut, cap, TetGen, weights), built or reused, before any solve.

    Returns {region scene name: model}. A region whose cut fails is a ``SceneError``
    naming ``regions[i]`` and what to change."""
    from pipelines.tasks import default_physics, model_of
    from tetmesh.build import check_bones
    from tetmesh.procedural import from_scene
    skeleton = from_scene(scene.character).skeleton
    for i, r in enumerate(scene.regions):                       # every region's bones, before any mesh
        try:
            check_bones(r, skeleton)
        except SceneError as e:
            raise SceneError(f"{e}; fix regions[{i}] ('{r.region_name}') in {scene.path or scene.name}") from None
    physics = physics or default_physics()
    models = {}
    for i, r in enumerate(scene.regions):
        try:
            models[r.name] = model_of(physics, r, out)
        except SceneError:
            raise
        except (ValueError, RuntimeError, OSError) as e:
            raise SceneError(f"scene '{scene.name}': regions[{i}] ('{r.region_name}') cannot be meshed: {e}. "
                             f"Change regions[{i}].bones or .threshold (where the region is cut) or its "
                             "mesh table") from e
        unsampled = unsampled_bones(r, models[r.name])
        if unsampled:
            print(f"[scene] warning: skinning moves regions[{i}] ('{r.region_name}') with {', '.join(unsampled)}, "
                  f"which its poses do not sample, so its QNN cannot tell those poses apart: add them to "
                  f"regions[{i}].poses.joints")
    return models


def unsampled_bones(region: Scene, model) -> list[str]:
    """The bones that deform the region's surface (``tetmesh.rig.deforming_bones``) and that its
    random poses leave at rest (none when ``poses.joints`` is empty: every bone is sampled)."""
    from tetmesh.rig import deforming_bones
    joints = set(region.poses.joints)
    return [] if not joints else [
        b for b in deforming_bones(model.skeleton, model.W[:model.mesh.n_surface]) if b not in joints]


def check_motions(scene: Scene, models: dict, out: Path | None = None) -> None:
    """Every region's dynamics motions checked on its model (``pipelines.stages.dynamics.
    checked_motions``, stored under ``out/<region>/motion_check`` when ``out`` is given) before
    any solve: a motion a region cannot perform is a ``SceneError`` naming ``regions[i]``."""
    from pipelines.motion_check import MotionCheckError
    from pipelines.stages.dynamics import checked_motions
    for i, r in enumerate(scene.regions):
        try:
            checked_motions(r, models[r.name], None if out is None else Path(out) / r.name / "motion_check")
        except MotionCheckError as e:
            raise SceneError(f"scene '{scene.name}': regions[{i}] ('{r.region_name}'): {e} (the scene's "
                             "[dynamics] table)") from None


def composition(scene: Scene, models: dict):
    """``tetmesh.compose.Composition`` of the regions' surfaces onto the character's vertices."""
    parts = []
    for r in scene.regions:
        m = models[r.name]
        n = m.mesh.n_surface
        parts.append((r.region_name, m.mesh.X[:n], m.mesh.F, m.surface_source, m.cap[:n]))
    n_char = len(next(iter(models.values())).character.V)
    return tetmesh.compose.Composition.of(n_char, parts, scene.compose.width)


def character_report(scene: Scene, out: Path, models: dict) -> tuple[Path, bool]:
    """``OUT/<scene>/report.{json,html}``: the composed whole-body errors on the test motion,
    the per-region table, the regions' largest disagreement, the runtime on every vertex.
    Returns (html path, reused): reused while every region's report and cut error, the
    compose table and this module's code are what the stored report was made from."""
    from pipelines import manifest, poses, runtime as runtime_code
    from pipelines.learn import load_springs, motion_data, qnn_dir
    from pipelines.report.evaluate import motion_errors, springs_gain
    from qnn.infer import QNN
    out = Path(out)
    d = out / scene.name
    key = manifest.inputs_digest({
        "regions": [[(manifest.read_json(out / r.name / f) or {}).get("key")
                     for f in ("report.json", "cut_error.json", "qs_motion.json")]
                    for r in scene.regions],
        "compose": scene.digest("compose"),
        "code": [manifest.source_digest(Path(m.__file__)) for m in (sys.modules[__name__], tetmesh.compose, runtime_code)]})
    old = manifest.read_json(d / "report.json")
    if old and old.get("key") == key and (d / "report.html").exists():
        print(f"[report] {scene.name}: reused ({d / 'report.html'})")
        return d / "report.html", True
    comp = composition(scene, models)
    test, rows, disp, per_region = None, [], {k: [] for k in ("skinning", "qnn", "springs", "truth")}, {}
    for r in scene.regions:
        m, rd = models[r.name], out / r.name
        qnn = QNN.load(qnn_dir(r.name, out) / "qnn.pt")
        params = load_springs(rd / "springs.npz")
        mo = motion_data(rd / "dynamics.h5", r.dynamics.test_motion)
        ev = motion_errors(m, qnn, params, mo)
        for k in ("skinning", "qnn", "springs"):
            disp[k].append(ev.x[k] - mo.x_skin)
        disp["truth"].append(mo.x_D - mo.x_skin)
        rep = json.loads((rd / "report.json").read_text())
        cut = manifest.read_json(rd / "cut_error.json") or {}
        qsm = manifest.read_json(rd / "qs_motion.json") or {}
        row = {"name": r.region_name, "tets": int(m.mesh.n_tets), "surface_vertices": int(m.mesh.n_surface),
               "poses": int(rep["dataset"]["poses"]), "lbs_err_mm": rep["lbs_err_mm"],
               "qnn_err_mm": rep["qnn_err_mm"], "springs_err_mm": rep["springs_err_mm"],
               "springs_gain": rep["springs_gain"], "sim_s_per_frame": rep["sim_s_per_frame"],
               "qnn_heldout_err_mm": rep.get("qnn_heldout_err_mm"), "lbs_heldout_err_mm": rep.get("lbs_heldout_err_mm"),
               "cut_err_mm": cut.get("cut_err_mm"), "cut_err_max_mm": cut.get("cut_err_max_mm"),
               "cut_err_interior_mm": cut.get("cut_err_interior_mm"),
               "qnn_qs_motion_err_mm": qsm.get("qnn_qs_motion_err_mm"),
               "lbs_qs_motion_err_mm": qsm.get("lbs_qs_motion_err_mm"), "vertices": int(len(comp_rows(m)))}
        rows.append(row)
        per_region[r.region_name] = (m, qnn, params)
        test = (r.dynamics.test_motion, float(mo.fps), min(len(mo.t), test[2] if test else len(mo.t)))
    # a region whose test motion stopped early (a frame that did not converge) shortens the composed one
    disp = {k: [u[:test[2]] for u in v] for k, v in disp.items()}
    sim = comp.simulated
    zero = np.zeros((test[2], comp.n, 3))
    truth = comp.compose(zero, disp["truth"])
    err = {k: 1000.0 * np.linalg.norm(comp.compose(zero, disp[k]) - truth, axis=-1) for k in ("skinning", "qnn", "springs")}
    mean = {k: float(v[:, sim].mean()) for k, v in err.items()}
    overlap, pair = comp.overlap(disp["truth"])
    ch = next(iter(models.values())).character
    played = poses.motion(test[0], ch.skeleton, fps=test[1], seconds=scene.dynamics.seconds)
    runtime = whole_body_cost(models, comp, per_region, played.theta, test[1], d / "runtime")
    result = {
        "key": key, "scene": scene.name, "surface_vertices": int(comp.n), "simulated_vertices": int(sim.sum()),
        "test_motion": test[0], "test_frames": test[2], "regions": rows,
        "overlap_err_mm": 1000.0 * overlap, "overlap_pair": pair, "compose_width_m": scene.compose.width,
        "poses": int(min(r["poses"] for r in rows)),
        "lbs_err_mm": mean["skinning"], "qnn_err_mm": mean["qnn"], "springs_err_mm": mean["springs"],
        **{k: _vertex_mean(rows, k) for k in ("qnn_heldout_err_mm", "lbs_heldout_err_mm", "qnn_qs_motion_err_mm",
                                              "lbs_qs_motion_err_mm", "cut_err_mm", "cut_err_interior_mm")},
        "springs_gain": springs_gain(mean["springs"], mean["qnn"]),
        "runtime_ms_per_frame": runtime["total_ms"], "cost_ms_per_frame": runtime,
        "sim_s_per_frame": float(sum(r["sim_s_per_frame"] for r in rows)),
    }
    pics = d / "report"
    pics.mkdir(parents=True, exist_ok=True)
    result["files"] = _pictures(models, comp, err, per_region, pics)
    from pipelines.store import atomic_write_text
    atomic_write_text(d / "report.json", json.dumps(result, indent=1))
    atomic_write_text(d / "report.html", _html(result))
    print(f"[report] {scene.name}: {int(sim.sum())} of {comp.n} vertices simulated; lbs {mean['skinning']:.3f} mm, "
          f"qnn {mean['qnn']:.3f} mm, springs {mean['springs']:.3f} mm (gain {result['springs_gain']:.2f}); "
          f"overlap {1000 * overlap:.3g} mm; {runtime['total_ms']:.3g} ms/frame on {comp.n} vertices")
    return d / "report.html", False


def comp_rows(model) -> np.ndarray:
    """The region surface rows that are character vertices."""
    return np.flatnonzero(model.surface_source[:model.mesh.n_surface] >= 0)


def _vertex_mean(rows: list, key: str):
    """A per-region number averaged over the regions by their character vertices (None if any lacks it)."""
    if any(r.get(key) is None for r in rows):
        return None
    return float(sum(r[key] * r["vertices"] for r in rows) / sum(r["vertices"] for r in rows))


def grown(region: Scene, bones: tuple | None = None) -> Scene:
    """The region grown one bone past its cuts, named ``<region>_grown``: its bones plus each
    parent and child bone whose addition still cuts a closed surface that does not intersect
    itself (tried one at a time, in rig order; a cut plane through the neck can cross one
    through the other shoulder), with its pins on the added bones too. ``bones``: the grown
    bones found before (no cuts tried)."""
    import dataclasses
    from tetmesh.procedural import from_scene
    from tetmesh.surface import region_surface
    from tetmesh.tetgen import self_intersections
    ch = from_scene(region.character)
    names, parents = list(ch.skeleton.names), np.asarray(ch.skeleton.parents)
    mine = {names.index(b) for b in region.region.bones}
    ring = sorted(({int(parents[b]) for b in mine if parents[b] >= 0}
                   | {c for c in range(len(names)) if parents[c] in mine}) - mine)
    found, bones = bones is not None, tuple(bones or region.region.bones)
    for b in ([] if found else ring):
        trial = bones + (names[b],)
        try:
            surf = region_surface(ch, trial, region.region.threshold)
            closed = len(self_intersections(surf.V, surf.F)) == 0
        except ValueError:                    # the cut is not closed, or not a manifold
            closed = False
        if closed:
            bones = trial
    pins = region.pins.bones and tuple(region.pins.bones) + tuple(b for b in bones if b not in region.pins.bones)
    return dataclasses.replace(region, name=region.name + "_grown",
                               region=dataclasses.replace(region.region, bones=bones),
                               pins=dataclasses.replace(region.pins, bones=pins or ()))


def cut_error(region: Scene, out: Path, model, poses: int = 3, physics=None) -> dict:
    """What cutting the region with skinned caps costs: at ``poses`` of its converged training
    poses (spread evenly), the region's solved surface displacement against that of the region
    grown a bone past every cut, on the character vertices both hold, in mm (mean over vertices
    and poses, and max; and the mean on the interior, the vertices at least ``[compose] width``
    from the caps, where the composition takes the region's solution unblended). A grown
    region that cannot be solved (TetGen may leave a flat tet where a cut meets the surface)
    is grown by one bone fewer (``grown_fallbacks``). Stored in ``OUT/<region>/cut_error.json``
    under a key of both models and the poses; reused while that holds."""
    import h5py
    from pipelines import manifest
    from pipelines.store import atomic_write_text
    from pipelines.tasks import default_physics, model_of
    physics = physics or default_physics()
    path = Path(out) / region.name / "cut_error.json"
    with h5py.File(Path(out) / region.name / "quasistatic.h5", "r") as f:
        ok = np.flatnonzero(f["converged"][:]) if "converged" in f else np.arange(f["theta"].shape[0])
        pick = ok[np.linspace(0, len(ok) - 1, min(poses, len(ok))).round().astype(int)]
        theta, x_qs = f["theta"][:][pick], f["x_qs"][:][pick]
    old = manifest.read_json(path)
    same = old and old.get("region_key") == model.key and old.get("grown_bones")
    first, failed, keys = grown(region, tuple(old["grown_bones"]) if same else None), [], []
    for bones in grown_fallbacks(region, first.region.bones):
        big_scene = grown(region, bones)
        big = model_of(physics, big_scene, out)
        key = manifest.inputs_digest({"region": model.key, "grown": big.key, "theta": theta.tolist(),
                                      "code": manifest.code_version("quasistatic"), "width": region.compose.width,
                                      "measure": [inspect.getsource(f) for f in (_cut_difference, grown_fallbacks)]})
        keys.append(key)
        if old and old.get("key") == key:
            return old
        res = {"key": key, "region_key": model.key, "poses": int(len(theta)),
               "grown_bones": list(big_scene.region.bones), "grown_tets": int(big.mesh.n_tets)}
        try:
            res.update(_cut_difference(model, big, theta, x_qs, physics, region.compose.width))
        except ValueError as e:      # the grown region's mesh cannot be solved (e.g. a flat tet)
            failed.append(f"{e} (grown by {', '.join(b for b in bones if b not in region.region.bones)})")
            continue
        res["grown_unsolvable"] = failed
        atomic_write_text(path, json.dumps(res, indent=1))
        return res
    # unmeasured under the first try's key: a rerun with nothing changed does not try them again
    res.update(key=keys[0], grown_bones=list(first.region.bones), cut_err_mm=None, cut_err_max_mm=None,
               cut_err_interior_mm=None, vertices=0, error=f"the grown region cannot be solved: {failed[0]}",
               grown_unsolvable=failed)
    atomic_write_text(path, json.dumps(res, indent=1))
    return res


def grown_fallbacks(region: Scene, bones: tuple) -> list[tuple]:
    """The grown bone sets ``cut_error`` tries in turn: ``bones``, then without one of the
    bones it added at a time (the last added first), each still grown past some cut."""
    added = [b for b in bones if b not in region.region.bones]
    return [tuple(bones)] + ([tuple(x for x in bones if x != a) for a in reversed(added)] if len(added) > 1 else [])


def _cut_difference(model, big, theta, x_qs, physics, width: float) -> dict:
    """``cut_error``'s measurement: the two solved surface displacements on shared vertices."""
    from pipelines.tasks import resolve
    from tetmesh.compose import cap_distance
    n, nb = model.mesh.n_surface, big.mesh.n_surface
    src, bsrc = model.surface_source[:n], big.surface_source[:nb]
    common, ia, ib = np.intersect1d(src[src >= 0], bsrc[bsrc >= 0], return_indices=True)
    ia, ib = np.flatnonzero(src >= 0)[ia], np.flatnonzero(bsrc >= 0)[ib]
    solve = resolve(physics.solve)
    diffs, conv = [], []
    for th, x in zip(theta, x_qs):
        xb, st = solve(big, th, None)
        u = x[:n][ia] - model.skin(th[None])[0][:n][ia]
        ub = xb[:nb][ib] - big.skin(th[None])[0][:nb][ib]
        diffs.append(1000.0 * np.linalg.norm(u - ub, axis=1))
        conv.append(bool(st.get("converged", False)))
    d = np.array(diffs)
    inner = cap_distance(model.mesh.X[:n], model.mesh.F, model.cap[:n], limit=width)[ia] >= width
    return {"cut_err_mm": float(d.mean()), "cut_err_max_mm": float(d.max()), "vertices": int(len(common)),
            "cut_err_interior_mm": float(d[:, inner].mean()) if inner.any() else None,
            "interior_vertices": int(inner.sum()), "converged": conv}


def qs_motion_error(region: Scene, out: Path, model, frames: int = 10, physics=None) -> dict:
    """The QNN against quasistatic solves at ``frames`` frames (spread evenly) of the region's
    TEST motion, and skinning against the same: it separates what the poses cover from what
    the dynamics add. Errors in mm over the region's character vertices, displacements from
    skinning (the motion's root translation does not enter). Stored in
    ``OUT/<region>/qs_motion.json`` under a key of the model, the QNN and the frames."""
    from pipelines import manifest
    from pipelines.learn import motion_data, qnn_dir
    from pipelines.store import atomic_write_text
    from pipelines.tasks import default_physics, resolve
    from qnn.infer import QNN
    from qnn.skin import local_frames, world_displacements
    physics = physics or default_physics()
    rd = Path(out) / region.name
    path = rd / "qs_motion.json"
    mo = motion_data(rd / "dynamics.h5", region.dynamics.test_motion)
    pick = np.unique(np.linspace(0, len(mo.t) - 1, min(frames, len(mo.t))).round().astype(int))
    theta = np.asarray(mo.theta)[pick]
    qman = manifest.read_json(qnn_dir(region.name, out) / "manifest.json") or {}
    key = manifest.inputs_digest({"model": model.key, "qnn": qman.get("key"), "theta": theta.tolist(),
                                  "code": manifest.code_version("quasistatic")})
    old = manifest.read_json(path)
    if old and old.get("key") == key:
        return old
    n = model.mesh.n_surface
    rows = np.flatnonzero(model.surface_source[:n] >= 0)
    qnn = QNN.load(qnn_dir(region.name, out) / "qnn.pt")
    A = model.skin_transforms(theta)[:, :n]
    u_net = world_displacements(local_frames(A), qnn.d_local(theta))[:, rows]
    solve = resolve(physics.solve)
    u_qs, conv = [], []
    for th in theta:
        x, st = solve(model, th, None)
        u_qs.append((x[:n] - model.skin(th[None])[0][:n])[rows])
        conv.append(bool(st.get("converged", False)))
    u_qs = np.array(u_qs)
    res = {"key": key, "frames": pick.tolist(), "converged": conv, "vertices": int(len(rows)),
           "qnn_qs_motion_err_mm": float(1000 * np.linalg.norm(u_net - u_qs, axis=-1)[conv].mean()) if any(conv) else None,
           "lbs_qs_motion_err_mm": float(1000 * np.linalg.norm(u_qs, axis=-1)[conv].mean()) if any(conv) else None}
    atomic_write_text(path, json.dumps(res, indent=1))
    return res


def whole_body_cost(models: dict, comp, per_region: dict, theta: np.ndarray, fps: float, work: Path,
                    repeats: int = 15) -> dict:
    """Measured ms per frame, one core, of the whole character as an engine runs it
    (``pipelines.runtime.BodyRuntime``: every vertex skinned, each region's QNN in ONNX and its
    springs on the rows it weighs, composed) on the frames ``theta`` (N, b, 3) of a motion at ``fps``, and
    of the skinning alone, taking turns over ``repeats`` rounds (``interleaved_ms``): medians, the
    spread of the rounds, and the median per-round ratio of the two. The QNNs are exported
    (checked against torch) into ``work``."""
    from pipelines.report.costs import interleaved_ms
    from pipelines.runtime import BodyRuntime, RegionRuntime
    from qnn.export import export_onnx
    from qnn.onnxrt import onnx_d_local, onnx_session
    ch = next(iter(models.values())).character
    regions = []
    for name, (m, qnn, params) in per_region.items():
        sess = onnx_session(export_onnx(qnn, Path(work) / f"{name}.onnx"))
        regions.append(RegionRuntime(qnn.joint_index, lambda f, s=sess: onnx_d_local(s, f), params.ks, params.kd))
    rt = BodyRuntime(ch.skeleton, ch.V, ch.W, comp, regions, fps)
    frames = itertools.cycle(theta)
    for _ in range(3):                  # past the springs' start: a frame out per frame in
        rt.push(next(frames))
    t = interleaved_ms({"skinning": lambda: rt.skin(next(frames)), "total": lambda: rt.push(next(frames))},
                       repeats=repeats)
    return {"skinning_ms": float(np.median(t["skinning"])), "total_ms": float(np.median(t["total"])),
            "total_ms_range": [float(t["total"].min()), float(t["total"].max())],
            "total_per_skinning": float(np.median(t["total"] / t["skinning"])), "rounds": repeats,
            "vertices": int(comp.n), "simulated_vertices": int(len(rt.simulated)), "qnn_runtime": "onnxruntime"}


def _spread(cost: dict) -> str:
    """' from a to b ms, c× the skinning' of a runtime measurement that has them, else ''."""
    if "total_ms_range" not in cost:
        return ""
    lo, hi = cost["total_ms_range"]
    return f" from {lo:.3g} to {hi:.3g} ms, {cost['total_per_skinning']:.2f}× the skinning measured in turn with it"


def _pictures(models: dict, comp, err: dict, per_region: dict, pics: Path) -> dict:
    """The whole character coloured by error (front and back) and its ks / kd, each on a scale
    clipped at the 2nd and 98th percentiles of the simulated vertices (outliers do not flatten it)."""
    from pipelines.report.figures import up_front
    from springs.plots import param_heatmap_png
    ch = next(iter(models.values())).character
    up, front = up_front(None)
    sim = comp.simulated
    V, F = np.asarray(ch.V), np.asarray(ch.F)
    files = {}

    def clipped(v):           # unsimulated vertices NaN: drawn grey
        lo, hi = np.percentile(v[sim], [2, 98])
        return np.where(sim, np.clip(v, lo, hi), np.nan)

    for k, label in (("qnn", "skinning + QNN"), ("springs", "skinning + QNN + springs")):
        files[f"error_{k}"] = param_heatmap_png(
            pics / f"error_{k}.png", V, F, clipped(err[k].mean(axis=0)),
            f"{label}: mean vertex error on the test motion [mm]\n(clipped at the 2nd / 98th percentile; "
            "grey: follows skinning)",
            up=up, front=front, diverging=False).name
    for name in ("ks", "kd"):
        vals = np.zeros(comp.n)      # the composition's weighted mean of the regions' log10 values
        for (m, qnn, params), rows, target, w in zip(per_region.values(), comp.rows, comp.target, comp.weight):
            vals[target] += w * np.log10(np.maximum(getattr(params, name)[rows], 1e-12))
        vals = vals / np.maximum(comp.total_weight(), 1e-300)
        files[f"heat_{name}"] = param_heatmap_png(
            pics / f"heat_{name}.png", V, F, clipped(vals),
            f"log10 {name} [{'1/s²' if name == 'ks' else '1/s'}] (clipped at the 2nd / 98th percentile; "
            "grey: follows skinning)",
            up=up, front=front, diverging=False).name
    return files


#: the per-region table's column headers (mm unless said; test-motion errors against backward Euler)
HEADERS = {"name": "region", "tets": "tets", "poses": "poses", "lbs_err_mm": "skinning",
           "qnn_err_mm": "+ QNN", "springs_err_mm": "+ springs", "springs_gain": "springs gain",
           "lbs_heldout_err_mm": "skinning, held-out poses", "qnn_heldout_err_mm": "QNN, held-out poses",
           "lbs_qs_motion_err_mm": "skinning, QS test frames", "qnn_qs_motion_err_mm": "QNN, QS test frames",
           "cut_err_mm": "cut error mean", "cut_err_max_mm": "cut error max",
           "cut_err_interior_mm": "cut error, interior",
           "sim_s_per_frame": "simulated s / frame"}


def _html(r: dict) -> str:
    """The character report page: the whole-body numbers, the per-region table, the pictures."""
    import html as h
    cols = ("name", "tets", "poses", "lbs_err_mm", "qnn_err_mm", "springs_err_mm", "springs_gain",
            "lbs_heldout_err_mm", "qnn_heldout_err_mm", "lbs_qs_motion_err_mm", "qnn_qs_motion_err_mm",
            "cut_err_mm", "cut_err_max_mm", "cut_err_interior_mm", "sim_s_per_frame")

    def cell(v):
        return "—" if v is None else f"{v:.3g}" if isinstance(v, float) else h.escape(str(v))
    rows = "".join("<tr>" + "".join(f"<td>{cell(x[c])}</td>" for c in cols) + "</tr>" for x in r["regions"])
    captions = {"error_qnn": "skinning + QNN: error on the test motion", "heat_kd": "spring damping kd",
                "error_springs": "skinning + QNN + springs: error on the test motion", "heat_ks": "spring stiffness ks"}
    cut = (f"Cutting each region with skinned caps costs {cell(r['cut_err_mm'])} mm (mean over its vertices, "
           "against the region grown a bone past its cuts), and "
           f"{cell(r.get('cut_err_interior_mm'))} mm on the interior (at least the compose width from the caps, "
           "where the composition takes the region's solution unblended)." if r["cut_err_mm"] is not None else
           "What cutting each region with skinned caps costs (against the region grown a bone past its cuts) "
           "is in the table; it was not measured for every region.")
    pics = "".join(f'<figure><img src="report/{f}" width="720"><figcaption>{h.escape(captions.get(k, k))}'
                   '</figcaption></figure>' for k, f in r["files"].items())
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>{h.escape(r['scene'])}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}}td,th{{padding:3px 10px;text-align:right}}
table{{border-collapse:collapse;font-size:13px}}th{{max-width:7em;white-space:normal}}
tr:nth-child(even){{background:#f3f3f3}}</style></head><body>
<h1>{h.escape(r['scene'])}: the whole character</h1>
<p>{r['simulated_vertices']} of {r['surface_vertices']} surface vertices are simulated; the rest follow skinning.
Test motion <b>{h.escape(r['test_motion'])}</b> ({r['test_frames']} frames, never used in fitting), errors against
backward Euler composed over the simulated vertices:
skinning <b>{r['lbs_err_mm']:.3f} mm</b>, skinning + QNN <b>{r['qnn_err_mm']:.3f} mm</b>,
+ springs <b>{r['springs_err_mm']:.3f} mm</b> (springs gain {r['springs_gain']:.2f}).
Runtime {r['runtime_ms_per_frame']:.3g} ms a frame for all {r['surface_vertices']} vertices on one core (skinning
{r['cost_ms_per_frame']['skinning_ms']:.3g} ms; the QNNs in onnxruntime, springs and composition the rest;
the median of {r['cost_ms_per_frame'].get('rounds', 7)} rounds{_spread(r['cost_ms_per_frame'])}),
against {r['sim_s_per_frame']:.3g} s a frame simulated. The regions disagree by at most
{r['overlap_err_mm']:.3g} mm where they overlap ({h.escape(r['overlap_pair'] or 'no overlap')}).
On held-out quasistatic poses the QNN is at {cell(r['qnn_heldout_err_mm'])} mm (skinning
{cell(r['lbs_heldout_err_mm'])} mm); against quasistatic solves at the test motion's own frames at
{cell(r['qnn_qs_motion_err_mm'])} mm (skinning {cell(r['lbs_qs_motion_err_mm'])} mm): what the poses
cover, without the dynamics. {cut}</p>
<table><tr>{''.join(f'<th>{h.escape(HEADERS[c])}</th>' for c in cols)}</tr>{rows}</table>
{pics}</body></html>"""
