"""The data stages: quasistatic dataset, dynamic sequences, validation.

Each stage is a function the CLI, Make and tests call alike. A stage

1. builds (or loads) the scene model and the list of samples with their
   content keys (``pipelines.cache``);
2. returns at once if the published file already carries the content key of
   exactly these samples ("reused 48/48 samples, nothing to do" — no sample
   file is even opened);
3. otherwise sends only the missing/stale samples to Dask as tasks (chunks of
   poses in warm-start order, or chains of motion segments), each task storing
   every finished sample atomically (``pipelines.store``);
4. assembles the HDF5 file from the per-sample store and renames it into place.

Files: ``OUT/<scene>/quasistatic.h5``, ``OUT/<scene>/dynamics.h5`` (schema in
``pipelines.store``); per-sample stores ``OUT/<scene>/quasistatic/`` and
``OUT/<scene>/dynamics/`` with ``samples/``, ``failed/``, ``corrupt/``.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines import cache, cluster, poses
from pipelines.motion_check import checked_motion
from pipelines.store import (DYNAMICS_SCHEMA, QUASISTATIC_SCHEMA, SampleStore, StoreError,
                             atomic_savez, atomic_write_text, common_attrs, h5_attr, open_h5, write_h5)
from pipelines.tasks import (Physics, PoseChunk, Segment, default_physics, local_displacement, model_of,
                             simulate, solve_chunk, warm_start_order)
from pipelines.warmstart import DisplacementPredictor, solve_order, waves


@dataclass(frozen=True)
class StageReport:
    """What a stage run did.

    computed : samples solved in this run; reused : found up to date on disk;
    failed : samples whose solve did not converge (stored in ``failed/``, not
    ground truth); corrupted : sample files that did not read back and were
    recomputed; changes : input settings that differ from the last run.
    """
    computed: int
    reused: int
    failed: int
    seconds: float
    path: Path
    message: str
    corrupted: int = 0
    changes: tuple = ()
    task_failures: tuple = ()


@dataclass(frozen=True)
class ValidationReport:
    """Problems found in a scene's published files (``ok`` iff none)."""
    ok: bool
    problems: tuple
    checked: tuple
    message: str


def _content_hash(schema: str, keys: list[str]) -> str:
    """Hash of what a stage's HDF5 file holds: its schema, its samples' keys and the code that
    assembles them (this module: a changed assembly re-writes the file from the stored samples
    without recomputing any)."""
    h = hashlib.sha256(schema.encode())
    h.update(cache.source_digest(Path(__file__)).encode())
    for k in keys:
        h.update(k.encode())
    return h.hexdigest()[:24]


def _manifest(d: Path, stage: str) -> Path:
    return d / f"{stage}.inputs.json"


def _load_manifest(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def _changes_note(changes: list[str]) -> str:
    if not changes:
        return ""
    shown = "; ".join(changes[:4]) + (f"; +{len(changes) - 4} more" if len(changes) > 4 else "")
    return f" (inputs changed since the last run: {shown})"


def _surface(model) -> dict:
    """/surface group: F, source, uv, face_uv of the region surface.

    A mesh face whose three vertices come from one character triangle takes
    that triangle's uv corners (seams stay split); cap faces, which have no
    texture, take the uv of the nearest textured surface vertex.
    """
    n = model.mesh.n_surface
    F = np.asarray(model.mesh.F, np.int64)
    src = np.asarray(model.surface_source, np.int64)
    ch = model.character
    cF, cuv, cfuv = np.asarray(ch.F), np.asarray(ch.uv, np.float64), np.asarray(ch.face_uv)
    # character triangle -> uv corners, keyed by its sorted vertex triple
    Fs = src[F]
    face_uv = np.full(F.shape, -1, np.int64)
    ok = (Fs >= 0).all(axis=1)
    order_c = np.argsort(cF, axis=1)
    key_c = np.take_along_axis(cF, order_c, 1)
    uv_sorted = np.take_along_axis(cfuv, order_c, 1)
    nv = len(ch.V) + 1
    code_c = (key_c[:, 0] * nv + key_c[:, 1]) * nv + key_c[:, 2]
    order_m = np.argsort(Fs[ok], axis=1)
    key_m = np.take_along_axis(Fs[ok], order_m, 1)
    code_m = (key_m[:, 0] * nv + key_m[:, 1]) * nv + key_m[:, 2]
    srt = np.argsort(code_c)
    pos = np.clip(np.searchsorted(code_c[srt], code_m), 0, len(code_c) - 1)
    hit = code_c[srt][pos] == code_m
    rows = np.flatnonzero(ok)[hit]
    uv_m = uv_sorted[srt][pos[hit]]
    inv = np.argsort(order_m[hit], axis=1)
    face_uv[rows] = np.take_along_axis(uv_m, inv, 1)
    # per-vertex fallback: first uv of each source vertex, caps -> nearest textured vertex
    vert_uv = np.full(len(ch.V), -1, np.int64)
    vert_uv[cF.ravel()[::-1]] = cfuv.ravel()[::-1]
    node_uv = np.where(src >= 0, vert_uv[np.maximum(src, 0)], -1)
    tex = np.flatnonzero(node_uv >= 0)
    if len(tex) and np.any(node_uv < 0):
        from scipy.spatial import cKDTree
        miss = np.flatnonzero(node_uv < 0)
        _, j = cKDTree(model.mesh.X[tex]).query(model.mesh.X[miss])
        node_uv[miss] = node_uv[tex[j]]
    rest = face_uv < 0
    face_uv[rest] = node_uv[F[rest]]
    if np.any(face_uv < 0):   # no texture at all (never for the shipped characters)
        cuv = np.vstack([cuv, [[0.0, 0.0]]])
        face_uv[face_uv < 0] = len(cuv) - 1
    return {"F": (F, np.int64), "source": (src[:n], np.int64), "uv": (cuv, np.float64),
            "face_uv": (face_uv, np.int64)}


def _client(workers, scheduler):
    return cluster.client(workers=workers, scheduler=scheduler)


def _run_serial(fn, items, progress: bool, desc: str):
    from tqdm import tqdm
    results, failures = [], []
    for i, it in enumerate(tqdm(items, desc=desc, disable=not progress, unit="task")):
        try:
            results.append(fn(it))
        except Exception as e:  # noqa: BLE001 - reported like a Dask task failure
            results.append(None)
            failures.append(cluster.TaskFailure(i, f"{type(e).__name__}: {e}"))
    return results, failures


# --- quasistatic -----------------------------------------------------------

def chunk_size(n_missing: int, workers: int) -> int:
    """Poses per task: a few tasks per worker for balance, few cold starts."""
    return int(min(16, max(4, math.ceil(n_missing / max(1, 3 * max(workers, 1))))))


def pose_filter(scene, model):
    """The ``accept`` test of ``poses.training_poses`` for a scene: skinned interpenetration
    at most ``[poses] max_skin_penetration`` (None when the scene sets none or has no contact)."""
    limit = scene.poses.max_skin_penetration
    if not limit or not len(getattr(model, "contact_faces", ())):
        return None
    from pipelines.samples import skin_penetration
    return lambda th: skin_penetration(model, th) <= limit


def training_thetas(scene, model, d: Path) -> np.ndarray:
    """(P, b, 3) the scene's training poses (``poses.training_poses`` with ``pose_filter``).

    With a pose filter the accepted draws are kept in ``d/poses.npz`` under a key of what
    decides them (the poses and contact tables, the mesh, the filter's code), so a re-run
    does not skin and test the draws again (~14 s for the arm's 200 poses)."""
    accept = pose_filter(scene, model)
    if accept is None:
        return poses.training_poses(scene, model.skeleton)
    key = cache.sample_key(cache.inputs_digest({"poses": scene.digest("poses", "contact")}), model.key,
                           np.zeros(0), cache.code_version("quasistatic"),
                           f"training_thetas|{cache.source_digest(Path(poses.__file__))}")
    path = Path(d) / "poses.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return z["theta"]
        except (OSError, ValueError, KeyError, EOFError):
            pass                                  # unreadable: recompute and overwrite
    thetas = poses.training_poses(scene, model.skeleton, accept=accept)
    Path(d).mkdir(parents=True, exist_ok=True)
    atomic_savez(path, theta=thetas, key=np.array(key))
    return thetas


def dataset(scene, out: Path, workers: int = 2, scheduler: str | None = None, progress: bool = True,
            limit: int | None = None, *, physics: Physics | None = None,
            chunk: int | None = None) -> StageReport:
    """Quasistatic training pairs → ``OUT/<scene>/quasistatic.h5``.

    Parameters
    ----------
    scene : tetmesh.scene.Scene
    out : output root.
    workers : local Dask workers (0 = run the tasks in this process, serially).
    scheduler : address of an existing Dask scheduler (overrides ``workers``).
    progress : tqdm progress bar over finished tasks.
    limit : keep only the first ``limit`` poses (quick runs).
    physics : model loader / solver (default ``tasks.default_physics()``).
    chunk : poses per task (default ``chunk_size``).
    """
    t0 = time.perf_counter()
    physics = physics or default_physics()
    out = Path(out)
    d = out / scene.name
    path = d / "quasistatic.h5"
    model = model_of(physics, scene, out)
    thetas = training_thetas(scene, model, d)
    if limit is not None:
        thetas = thetas[: int(limit)]
    P = len(thetas)
    inputs = cache.physics_inputs(scene, "quasistatic")
    code = cache.code_version("quasistatic")
    keys = cache.sample_keys(cache.inputs_digest(inputs), model.key, thetas, code, physics.solve)
    content = _content_hash(QUASISTATIC_SCHEMA, keys)
    if h5_attr(path, "scene_hash") == content:
        return StageReport(0, P, _failed_count(path), time.perf_counter() - t0, path,
                           f"reused {P}/{P} samples, nothing to do ({path})")

    store = SampleStore(d / "quasistatic")
    manifest = _manifest(d, "quasistatic")
    changed = cache.changes(_load_manifest(manifest), {"inputs": inputs, "mesh_key": model.key,
                                                       "code": code})
    # verify what is on disk (a file that does not read back is recomputed), keeping the solved
    # samples for the warm-start predictor
    solved, gradients = {}, {}
    _load_solved(store, model, keys, thetas, solved, gradients)
    status = [store.has(k) for k in keys]
    todo = np.array([s is None for s in status])
    reused = int(P - todo.sum())
    summaries, failures = [], []
    if todo.any():
        serial = workers == 0 and not scheduler
        with (contextlib.nullcontext() if serial else _client(workers, scheduler)) as c:
            for tasks, desc in _quasistatic_waves(physics, scene, out, store, model, keys, thetas, todo,
                                                  solved, workers, chunk, gradients):
                if serial:
                    res, fails = _run_serial(solve_chunk, tasks, progress, desc)
                else:
                    res, fails = cluster.run(c, solve_chunk, tasks, retries=2, progress=progress, desc=desc)
                failures += fails
                summaries += [s for r in res if r for s in r]
    computed = sum(s["status"] == "computed" for s in summaries)
    rep = _assemble_quasistatic(scene, model, store, keys, thetas, content, code, path)
    if not failures:
        atomic_write_text(manifest, json.dumps({"inputs": inputs, "mesh_key": model.key, "code": code},
                                               indent=1, sort_keys=True, default=str))
    missing = rep["missing"]
    msg = (f"{scene.name}: computed {computed}/{P} samples, reused {reused}"
           + (f", {rep['failed']} failed (not converged, see {store.root / 'failed'})" if rep["failed"] else "")
           + (f", {len(store.corrupted)} corrupted sample file(s) recomputed" if store.corrupted else "")
           + (f", {len(failures)} task(s) failed after retries: {failures[0].error}" if failures else "")
           + (f", {missing} sample(s) still missing: rerun to resume" if missing else "")
           + _changes_note(changed if computed else []) + f" -> {path}")
    return StageReport(computed, reused, rep["failed"], time.perf_counter() - t0, path, msg,
                       corrupted=len(store.corrupted), changes=tuple(changed),
                       task_failures=tuple(failures))


# waves grow by half of what is solved: 9 more synchronisation points than doubling on 200 poses
# (each costs ~half a pose's solve of idle workers) for starts predicted from a longer history
WAVE_GROWTH = 1.5


def warm_start_seed(workers: int) -> int:
    """Poses of the first wave (solved from the skin, or from reused samples)."""
    return max(8, 2 * max(int(workers), 1))


def _quasistatic_waves(physics, scene, out, store, model, keys, thetas, todo, solved, workers, chunk,
                       gradients):
    """Yield (tasks, progress label) per wave (``pipelines.warmstart``): the missing poses in
    solve order (inside out), each wave's starts predicted from every sample solved before it (``solved``,
    see ``_load_solved``, extended here with what the previous wave stored). Within a wave
    the poses of a task follow a nearest-neighbour path; a pose without a prediction (too few
    solved poses) starts from its solved predecessor in the task. ``gradients`` (key -> the
    stored sensitivity or None): where every solved sample has one, the predictor is
    gradient-enhanced."""
    seed = warm_start_seed(workers)
    order = solve_order(thetas)
    groups = waves(order[todo[order]], len({keys[i] for i in range(len(keys)) if not todo[i]}),
                   seed, WAVE_GROWTH)
    for w, wave in enumerate(groups):
        _load_solved(store, model, keys, thetas, solved, gradients)   # what the previous waves stored
        hist = sorted({k: i for i, k in enumerate(keys) if k in solved}.values())   # one row a sample
        pred = (DisplacementPredictor(thetas[hist], np.stack([solved[keys[i]] for i in hist]),
                                      gradients=[gradients.get(keys[i]) for i in hist])
                .predict(thetas[wave]) if hist else None)
        path = wave[warm_start_order(thetas[wave])]
        pos = {int(i): k for k, i in enumerate(wave)}
        size = chunk or chunk_size(len(wave), workers)
        tasks = []
        for s in cluster.chunks(len(path), size):
            idx = path[s]
            d_pred = () if pred is None else tuple(pred[pos[int(i)]].astype(np.float32) for i in idx)
            tasks.append(PoseChunk(physics, scene, str(out), str(store.root), tuple(keys[i] for i in idx),
                                   tuple(int(i) for i in idx), thetas[idx], d_pred))
        yield tasks, (f"{scene.name} quasistatic, wave {w + 1}/{len(groups)} ({len(wave)} poses, "
                      + (f"starts predicted from {len(hist)} solved)" if pred is not None else "no predictor yet)"))


def _load_solved(store, model, keys, thetas, solved: dict, gradients: dict) -> None:
    """Add to ``solved`` (key -> (N, 3) local-frame displacement, ``tasks.local_displacement``)
    every stored sample not in it yet, and to ``gradients`` (key -> (J, columns) or None) its
    stored sensitivity; a file that does not read back is left to recompute."""
    for i, k in enumerate(keys):
        if k not in solved and store.has(k) == "done":
            smp = store.load(k)
            if smp is not None:
                solved[k] = local_displacement(model, thetas[i], smp["x"])
                gradients[k] = (smp["dD_dtheta"], smp["dD_columns"]) if "dD_dtheta" in smp else None


def _converged_prefix(bad) -> int:
    """Frames of a failed dynamics segment before its first unconverged one that were kept
    (0 when none, or for a record written before the prefix was stored)."""
    if bad is None or "prefix_x_D" not in bad:
        return 0
    return int(len(bad["prefix_x_D"]))


def _failed_count(path: Path) -> int:
    try:
        with open_h5(path) as f:
            return int(len(f["failed/sample_id"])) if "failed/sample_id" in f else 0
    except StoreError:
        return 0


def _assemble_quasistatic(scene, model, store: SampleStore, keys, thetas, content, code, path) -> dict:
    """Gather the per-sample files into ``quasistatic.h5`` (atomically)."""
    good, bad, missing = [], [], 0
    for i, k in enumerate(keys):
        s = store.load(k)
        if s is not None:
            good.append((i, s))
            continue
        f = store.load(k, failed=True)
        if f is not None:
            bad.append((i, f))
        else:
            missing += 1
    b = model.skeleton.n_bones
    n, N = model.mesh.n_surface, model.mesh.n_nodes

    def stack(items, name, shape, dtype):
        return np.stack([s[name] for _, s in items]).astype(dtype) if items else np.zeros((0,) + shape, dtype)

    def stat(items, name, dtype, default=0):
        return np.array([s["stats"].get(name, default) for _, s in items], dtype)

    secs = stat(good, "seconds", np.float64)
    attrs = common_attrs(scene, model, QUASISTATIC_SCHEMA, code,
                         content if not missing else "incomplete:" + content)
    attrs.update(d_local_frame="R^T (x_qs - x_skin), R = polar rotation of the blended LBS 3x3",
                 qs_solve_s=float(np.median(secs)) if len(secs) else 0.0,
                 poses_total=len(keys), poses_missing=missing)
    root = {"theta": (stack(good, "theta", (b, 3), np.float64), np.float64),
            "x_skin": (stack(good, "x_skin", (n, 3), np.float32), np.float32),
            "x_qs": (np.stack([s["x"][:n] for _, s in good]) if good else np.zeros((0, n, 3)), np.float32),
            "d_local": (stack(good, "d_local", (n, 3), np.float32), np.float32),
            "A_rot": (stack(good, "A_rot", (n, 3, 3), np.float32), np.float32),
            "x_qs_volume": (stack(good, "x", (N, 3), np.float32), np.float32),
            "converged": (np.ones(len(good), bool), bool),
            "sample_id": (np.array([i for i, _ in good], np.int64), np.int64)}
    stats = {"iterations": (stat(good, "iterations", np.int64), np.int64),
             "residual": (stat(good, "residual", np.float64, np.nan), np.float64),
             "seconds": (secs, np.float64), "warm": (stat(good, "warm", bool, False), bool),
             "start": (np.array([str(s["stats"].get("start", "")) for _, s in good], dtype="S9"), "S9")}
    failed = {"theta": (np.stack([thetas[i] for i, _ in bad]) if bad else np.zeros((0, b, 3)), np.float64),
              "sample_id": (np.array([i for i, _ in bad], np.int64), np.int64)}
    failed_stats = {"iterations": (stat(bad, "iterations", np.int64), np.int64),
                    "residual": (stat(bad, "residual", np.float64, np.nan), np.float64),
                    "seconds": (stat(bad, "seconds", np.float64), np.float64),
                    "message": (np.array([str(s["stats"].get("message", "")) for _, s in bad], dtype="S"), "S")}
    if not bad:
        failed_stats["message"] = (np.zeros(0, "S1"), "S1")
    write_h5(path, attrs, {"": root, "stats": stats, "surface": _surface(model), "failed": failed,
                           "failed/stats": failed_stats})
    return {"failed": len(bad), "missing": missing}


# --- dynamics --------------------------------------------------------------

SEGMENT_FRAMES = 15


def dynamics_motions(scene) -> tuple[str, ...]:
    """Motions a scene's dynamics stage simulates: train and test, or the built-in sweep."""
    names = tuple(dict.fromkeys(m for m in (scene.dynamics.train_motion, scene.dynamics.test_motion) if m))
    return names or ("sweep",)


def dynamics(scene, out: Path, workers: int = 2, scheduler: str | None = None, progress: bool = True,
             *, physics: Physics | None = None, segment_frames: int = SEGMENT_FRAMES) -> StageReport:
    """Backward-Euler sequences of the scene's motions → ``OUT/<scene>/dynamics.h5``.

    Each motion is cut into segments of ``segment_frames`` frames; a segment
    is one Dask task that starts from the state the segment before ended in, so
    the motions run in parallel and an interrupted run resumes at the first
    missing segment. A segment's key covers every frame up to its end.
    """
    t0 = time.perf_counter()
    physics = physics or default_physics()
    out = Path(out)
    d = out / scene.name
    path = d / "dynamics.h5"
    model = model_of(physics, scene, out)
    dyn = scene.dynamics
    inputs = cache.physics_inputs(scene, "dynamics")
    ih, code = cache.inputs_digest(inputs), cache.code_version("dynamics")
    motions, corrections = {}, {}
    for name in dynamics_motions(scene):
        m = poses.motion(name, model.skeleton, fps=dyn.fps, seconds=dyn.seconds, joints=scene.poses.joints)
        m, corr = checked_motion(model, scene, m)     # before any solve: refused or separated
        if corr is not None:
            corrections[name] = corr.to_dict()
        segs = []
        for s in cluster.chunks(len(m.theta), segment_frames):
            hist = np.concatenate([m.theta[: s.stop].ravel(), m.root_translation[: s.stop].ravel()])
            key = cache.sample_key(ih, model.key, hist, code, f"{physics.simulate}|{name}|{s.start}|{dyn.fps}")
            segs.append((s, key))
        motions[name] = (m, segs)
    keys = [k for _, segs in motions.values() for _, k in segs]
    content = _content_hash(DYNAMICS_SCHEMA, keys)
    if h5_attr(path, "scene_hash") == content:
        return StageReport(0, len(keys), 0, time.perf_counter() - t0, path,
                           f"reused {len(keys)}/{len(keys)} segments, nothing to do ({path})")
    store = SampleStore(d / "dynamics")
    for k in keys:
        if store.has(k) == "done":
            store.load(k)
    reused = sum(store.has(k) == "done" for k in keys)
    manifest = _manifest(d, "dynamics")
    changed = cache.changes(_load_manifest(manifest), {"inputs": inputs, "mesh_key": model.key, "code": code})
    results, failures = {}, []
    if reused < len(keys):
        tasks = {name: [Segment(physics, scene, str(out), str(store.root), k, name, s.start,
                                m.theta[s], m.root_translation[s], dyn.fps) for s, k in segs]
                 for name, (m, segs) in motions.items()}
        if workers == 0 and not scheduler:
            for name, chain in tasks.items():
                prev = None
                for seg in chain:
                    prev = simulate(seg, prev)
                    results[seg.key] = prev
        else:
            with _client(workers, scheduler) as c:
                futs = []
                for name, chain in tasks.items():
                    prev = None
                    for seg in chain:
                        prev = c.submit(simulate, seg, prev, retries=2, pure=False)
                        futs.append((seg.key, prev))
                res, failures = cluster.gather([f for _, f in futs], progress=progress,
                                               desc=f"{scene.name} dynamics")
                results = {k: r for (k, _), r in zip(futs, res) if r is not None}
    computed = sum(r["status"] == "computed" for r in results.values())
    seg_failed = sum(store.has(k) == "failed" for k in keys)
    attrs = common_attrs(scene, model, DYNAMICS_SCHEMA, code, content)
    attrs.update(fps=float(dyn.fps), substeps=int(dyn.substeps), motions=json.dumps(list(motions)),
                 motion_corrections=json.dumps(corrections))
    groups, incomplete, truncated = {"surface": _surface(model)}, [], {}
    for name, (m, segs) in motions.items():
        parts = []
        for _, k in segs:
            p = store.load(k)
            if p is None:
                break
            parts.append(p)
        if len(parts) < len(segs):
            s_bad, k_bad = segs[len(parts)]
            bad = store.load(k_bad, failed=True) if store.has(k_bad) == "failed" else None
            keep = _converged_prefix(bad)
            if bad is None or not (parts or keep):
                incomplete.append(name)
                continue
            # a segment that did not converge ends the motion: publish the converged frames
            # before it and its own converged frames up to the first failed one (ground truth),
            # never the failed ones, and say so
            if keep:
                parts.append({"theta": bad["theta"][:keep], "iterations": bad["iterations"][:keep],
                              "residual": bad["residual"][:keep], "converged": bad["converged"][:keep],
                              **{k: bad[f"prefix_{k}"] for k in ("root_translation", "x_D", "x_skin",
                                                                 "frame_seconds")}})
            truncated[name] = {"frames": int(s_bad.start) + keep, "of": int(len(m.theta)),
                               "reason": str(bad["stats"].get("message", "a frame did not converge"))}
        cat = {k: np.concatenate([p[k] for p in parts]) for k in
               ("theta", "root_translation", "x_D", "x_skin", "iterations", "residual", "frame_seconds",
                "converged")}
        groups[name] = {"theta": (cat["theta"], np.float64), "root_translation": (cat["root_translation"], np.float64),
                        "t": (np.arange(len(cat["theta"])) / dyn.fps, np.float64),
                        "x_D": (cat["x_D"], np.float32), "x_skin": (cat["x_skin"], np.float32)}
        groups[f"{name}/stats"] = {"iterations": (cat["iterations"], np.int64),
                                   "residual": (cat["residual"], np.float64),
                                   "seconds": (cat["frame_seconds"], np.float64),
                                   "converged": (cat["converged"], bool)}
    if incomplete:
        attrs["scene_hash"] = "incomplete:" + content
        attrs["incomplete_motions"] = json.dumps(incomplete)
    if truncated:
        attrs["truncated_motions"] = json.dumps(truncated)
    write_h5(path, attrs, groups)
    if not failures and not incomplete:
        atomic_write_text(manifest, json.dumps({"inputs": inputs, "mesh_key": model.key, "code": code},
                                               indent=1, sort_keys=True, default=str))
    msg = (f"{scene.name}: computed {computed}/{len(keys)} segments of {', '.join(motions)}, reused {reused}"
           + (f", {seg_failed} segment(s) did not converge (see {store.root / 'failed'})" if seg_failed else "")
           + (f", {len(store.corrupted)} corrupted segment file(s) recomputed" if store.corrupted else "")
           + (f", {len(failures)} task(s) failed after retries: {failures[0].error}" if failures else "")
           + (f"; incomplete: {', '.join(incomplete)} (rerun to resume)" if incomplete else "")
           + "".join(f"; {n}: published frames 0-{t['frames'] - 1} of {t['of']} (frame "
                     f"{t['frames']} did not converge: {t['reason'][:160]})" for n, t in truncated.items())
           + "".join(f"; {n}: skinned contact separated on frames {c['frames'][0]}-{c['frames'][-1]} by up "
                     f"to {c['max_angle_deg']:.2g} deg ({1000 * c['penetration_before_m']:.3g} -> "
                     f"{1000 * c['penetration_after_m']:.3g} mm)" for n, c in corrections.items())
           + _changes_note(changed if computed else []) + f" -> {path}")
    return StageReport(computed, reused, seg_failed, time.perf_counter() - t0, path, msg,
                       corrupted=len(store.corrupted), changes=tuple(changed), task_failures=tuple(failures))


# --- validation ------------------------------------------------------------

def _check_qs(f, problems: list, name: str) -> None:
    need = ("theta", "x_skin", "x_qs", "d_local", "converged", "sample_id", "surface/F", "surface/uv",
            "surface/face_uv", "surface/source")
    for a in ("scene", "rig", "bones", "surface_vertices", "code_version", "scene_hash", "schema"):
        if a not in f.attrs:
            problems.append(f"{name}: attribute '{a}' missing (regenerate with `make dataset`)")
    for k in need:
        if k not in f:
            problems.append(f"{name}: dataset '{k}' missing (regenerate with `make dataset`)")
    if problems:
        return
    b = len(json.loads(f.attrs["bones"]))
    n = int(f.attrs["surface_vertices"])
    P = len(f["theta"])
    want = {"theta": (P, b, 3), "x_skin": (P, n, 3), "x_qs": (P, n, 3), "d_local": (P, n, 3),
            "converged": (P,), "sample_id": (P,)}
    for k, shp in want.items():
        if f[k].shape != shp:
            problems.append(f"{name}: {k} has shape {f[k].shape}, expected {shp}")
    for k in ("theta", "x_skin", "x_qs", "d_local"):
        try:
            a = f[k][()]
        except OSError as e:
            problems.append(f"{name}: {k} unreadable ({e}); delete the file and rerun the stage")
            continue
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a.reshape(len(a), -1)).all(axis=1))
            problems.append(f"{name}: non-finite {k} in samples {bad[:5].tolist()}")
    conv = f["converged"][()]
    if not conv.all():
        problems.append(f"{name}: {int((~conv).sum())} unconverged samples stored as ground truth")
    sid = f["sample_id"][()]
    if len(np.unique(sid)) != len(sid):
        problems.append(f"{name}: duplicate sample ids")
    F = f["surface/F"][()]
    if F.size and (F.min() < 0 or F.max() >= n):
        problems.append(f"{name}: surface/F indexes outside the {n} surface vertices")


def _check_dyn(f, problems: list, name: str) -> None:
    n = int(f.attrs.get("surface_vertices", -1))
    for m in json.loads(f.attrs.get("motions", "[]")):
        if m not in f:
            problems.append(f"{name}: motion '{m}' missing (incomplete run: rerun `make dynamics`)")
            continue
        g = f[m]
        F = len(g["theta"])
        for k in ("x_D", "x_skin"):
            if g[k].shape != (F, n, 3):
                problems.append(f"{name}: {m}/{k} has shape {g[k].shape}, expected ({F}, {n}, 3)")
            elif not np.isfinite(g[k][()]).all():
                problems.append(f"{name}: non-finite {m}/{k}")
        if g["t"].shape != (F,):
            problems.append(f"{name}: {m}/t has shape {g['t'].shape}, expected ({F},)")
        if not g["stats/converged"][()].all():
            problems.append(f"{name}: {m} has unconverged frames")


def validate(scene, out: Path) -> ValidationReport:
    """Check the scene's published files: schema, shapes, finiteness, convergence, and that
    they were written with the scene's current settings.

    A corrupted file is reported (with how to rebuild it) and the others are
    still checked. ``ok`` is False when there is any problem (the CLI exits 1).
    """
    d = Path(out) / scene.name
    problems, checked = [], []
    files = {"quasistatic.h5": (_check_qs, QUASISTATIC_SCHEMA), "dynamics.h5": (_check_dyn, DYNAMICS_SCHEMA)}
    for fname, (check, schema) in files.items():
        p = d / fname
        if not p.exists():
            if fname == "quasistatic.h5":
                problems.append(f"{p}: missing (run `make dataset SCENE={scene.name}`)")
            continue
        checked.append(str(p))
        try:
            with open_h5(p) as f:
                mine: list = []
                if str(f.attrs.get("schema", "")) != schema:
                    mine.append(f"{p}: schema {f.attrs.get('schema')!r}, expected {schema!r}")
                if str(f.attrs.get("scene", "")) != scene.name:
                    mine.append(f"{p}: written for scene {f.attrs.get('scene')!r}, not {scene.name!r}")
                if str(f.attrs.get("scene_hash", "")).startswith("incomplete:"):
                    mine.append(f"{p}: incomplete (an interrupted run); rerun the stage to resume")
                if "settings" in f.attrs:
                    stale = cache.changes(json.loads(str(f.attrs["settings"])), scene.to_dict())
                    if stale:
                        mine.append(f"{p}: stale, written with other settings ({'; '.join(stale[:3])}); "
                                    f"rerun the stage")
                check(f, mine, str(p))
                problems += mine
        except StoreError as e:
            problems.append(str(e))
        except (OSError, KeyError, ValueError) as e:
            problems.append(f"{p}: unreadable ({type(e).__name__}: {e}); delete it and rerun the stage")
    ok = not problems
    msg = (f"{scene.name}: {len(checked)} file(s) valid" if ok else
           f"{scene.name}: {len(problems)} problem(s):\n  " + "\n  ".join(problems))
    return ValidationReport(ok, tuple(problems), tuple(checked), msg)
