"""Quasistatic training pairs → ``OUT/<scene>/quasistatic.h5``.

The poses are solved in waves (``pipelines.warmstart.plan``), a function of the
pose set alone; each wave's starts are predicted from exactly the samples of the
waves before it, and each sample's key names that history. A run therefore sends
only the missing samples, a wave at a time, and a resumed run, or a run on any
number of workers, writes the same numbers as one uninterrupted run.
"""
from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path

import numpy as np

import pipelines.stages.assemble as assemble    # the submodule, not the package (no import cycle)
from pipelines import cluster, manifest
from pipelines.stages.common import StageReport, changes_note, client, run_serial, task_slots
from pipelines.stages.training import training_thetas
from pipelines.store import QUASISTATIC_SCHEMA, SampleStore, claim_output, h5_attr, stage_lock, verify_h5
from pipelines.tasks import Physics, PoseChunk, default_physics, local_displacement, model_of, solve_chunk
from pipelines.warmstart import history_digest, plan, wave_starts
from tetmesh.scene import SceneError


def chunk_size(n_missing: int, workers: int) -> int:
    """Poses per task: a few tasks per worker for balance (results do not depend on it)."""
    return int(min(16, max(4, math.ceil(n_missing / max(1, 3 * max(workers, 1))))))


def sample_keys(scene, model, physics: Physics, thetas: np.ndarray, groups: list) -> list[str]:
    """(P,) content keys: the physics inputs, mesh, code and pose, the solver and sensitivity
    named by ``physics``, the equilibrium check, and the keys of the waves before the pose's
    own (the samples its start is predicted from)."""
    ih = manifest.inputs_digest(manifest.physics_inputs(scene, "quasistatic"))
    code = manifest.code_version("quasistatic")
    base = f"{physics.solve}|{physics.sensitivity}|compare_every={scene.poses.compare_every}"
    keys: list = [None] * len(thetas)
    history: list[str] = []
    for g in groups:
        extra = f"{base}|history={history_digest(history)}"
        for i in g:
            keys[i] = manifest.sample_key(ih, model.key, thetas[i], code, extra)
        history += [keys[i] for i in g]
    return keys


def compared(key: str, every: int) -> bool:
    """Whether the pose of ``key`` is also solved from the other start: about one in ``every``
    (0: none), chosen by its key so that the choice is part of what the key says."""
    return every > 0 and int(key[:8], 16) % every == 0


def dataset(scene, out: Path, workers: int = 2, scheduler: str | None = None, progress: bool = True,
            limit: int | None = None, *, physics: Physics | None = None,
            chunk: int | None = None) -> StageReport:
    """Quasistatic training pairs → ``OUT/<scene>/quasistatic.h5``.

    Parameters
    ----------
    scene : tetmesh.scene.Scene
    out : output root.
    workers : local Dask workers (0 = run the tasks in this process, serially); capped at the
        machine's cores.
    scheduler : address of an existing Dask scheduler (its workers run the tasks).
    progress : tqdm progress bar over finished tasks.
    limit : keep only the first ``limit`` poses (quick runs).
    physics : model loader / solver (default ``tasks.default_physics()``).
    chunk : poses per task (default ``chunk_size``; never changes a result).
    """
    out = Path(out).absolute()          # the workers write there: never relative to their own cwd
    d = out / scene.name
    with stage_lock(d, "dataset"):
        claim_output(d, scene)
        return _dataset(scene, out, workers, scheduler, progress, limit,
                        physics or default_physics(), chunk)


def _dataset(scene, out, workers, scheduler, progress, limit, physics, chunk) -> StageReport:
    t0 = time.perf_counter()
    d = out / scene.name
    path = d / "quasistatic.h5"
    model = model_of(physics, scene, out)
    thetas = training_thetas(scene, model, d)
    if limit is not None:
        thetas = thetas[: int(limit)]
    P = len(thetas)
    if P == 0:
        raise SceneError(f"scene '{scene.name}': no training poses; set [poses] random > 0 or list "
                         f"[poses] motions")
    groups = plan(thetas)
    keys = sample_keys(scene, model, physics, thetas, groups)
    content = manifest.content_hash(QUASISTATIC_SCHEMA, keys, *assemble.CODE)
    store = SampleStore(d / "quasistatic")
    published = h5_attr(path, "scene_hash") == content
    damage = verify_h5(path) if published else None
    if published and damage is None and all(store.has(k) for k in keys):
        return StageReport(0, P, assemble.failed_count(path), time.perf_counter() - t0, path,
                           f"reused {P}/{P} samples, nothing to do ({path})")

    inputs = manifest.physics_inputs(scene, "quasistatic")
    code = manifest.code_version("quasistatic")
    record = {"inputs": inputs, "mesh_key": model.key, "code": code}
    changed = manifest.changes(manifest.read_json(manifest.inputs_path(d, "quasistatic")), record)
    solved, gradients = {}, {}
    _load_solved(store, model, keys, thetas, range(P), solved, gradients)   # verifies every stored file
    reused = sum(k in solved or store.has(k) == "failed" for k in keys)
    computed, failures = 0, []
    if reused < P:
        serial = workers == 0 and not scheduler
        with (contextlib.nullcontext() if serial else client(workers, scheduler, out, "quasistatic")) as c:
            slots = 1 if serial else task_slots(c, workers, scheduler)
            for w, g in enumerate(groups):
                tasks = _wave_tasks(physics, scene, out, store, model, keys, thetas, groups[:w], g,
                                    solved, gradients, chunk or chunk_size(len(g), slots))
                if tasks is None:          # an earlier wave is incomplete: this one cannot be predicted
                    break
                if not tasks:
                    continue
                desc = f"{scene.name} quasistatic, wave {w + 1}/{len(groups)} ({len(g)} poses)"
                if serial:
                    res, fails = run_serial(solve_chunk, tasks, progress, desc)
                else:
                    res, fails = cluster.run(c, solve_chunk, tasks, retries=2, progress=progress, desc=desc)
                failures += fails
                computed += sum(s["status"] == "computed" for r in res if r for s in r)
                _load_solved(store, model, keys, thetas, g, solved, gradients)
    rep = assemble.quasistatic(scene, model, store, keys, thetas, content, code, path)
    missing = rep["missing"]
    if not failures and not missing:
        manifest.write_inputs(manifest.inputs_path(d, "quasistatic"), record)
    msg = (f"{scene.name}: computed {computed}/{P} samples, reused {reused}"
           + (f", {rep['failed']} failed (not converged, see {store.root / 'failed'})" if rep["failed"] else "")
           + (f", {len(store.corrupted)} corrupted sample file(s) recomputed" if store.corrupted else "")
           + (f", rewrote a damaged {path.name} ({damage})" if damage else "")
           + (f", {rep['multi']} pose(s) with another equilibrium from the other start" if rep["multi"] else "")
           + (f", {len(failures)} task(s) failed after retries: {failures[0].error}" if failures else "")
           + (f", {missing} sample(s) still missing: rerun to resume" if missing else "")
           + changes_note(changed if computed else []) + f" -> {path}")
    return StageReport(computed, reused, rep["failed"], time.perf_counter() - t0, path, msg,
                       corrupted=len(store.corrupted), changes=tuple(changed),
                       task_failures=tuple(failures), missing=missing)


def _wave_tasks(physics, scene, out, store, model, keys, thetas, before, wave, solved, gradients, size):
    """The tasks of one wave's missing poses, or None when a pose of an earlier wave is neither
    solved nor recorded as failed (its prediction would differ from an uninterrupted run's).

    The starts come from the solved samples of the waves ``before``, in key order, predicted
    for the whole wave (so a pose's start does not depend on which others are missing)."""
    hist = {keys[i]: int(i) for g in before for i in g}           # key -> one pose of that key
    if any(k not in solved and store.has(k) != "failed" for k in hist):
        return None
    todo = [int(i) for i in wave if keys[i] not in solved and store.has(keys[i]) != "failed"]
    if not todo:
        return []
    hk = sorted(k for k in hist if k in solved)
    starts, sources = wave_starts(thetas[wave], thetas[[hist[k] for k in hk]],
                                  np.stack([solved[k] for k in hk]) if hk else np.zeros((0, 0, 3)),
                                  [gradients.get(k) for k in hk])
    pos = {int(i): j for j, i in enumerate(wave)}
    every = scene.poses.compare_every
    tasks = []
    for s in cluster.chunks(len(todo), size):
        idx = todo[s]
        tasks.append(PoseChunk(physics, scene, str(out), str(store.root), tuple(keys[i] for i in idx),
                               tuple(idx), thetas[idx], tuple(starts[pos[i]] for i in idx),
                               tuple(sources[pos[i]] for i in idx),
                               tuple(compared(keys[i], every) for i in idx)))
    return tasks


def _load_solved(store, model, keys, thetas, which, solved: dict, gradients: dict) -> None:
    """Add to ``solved`` (key -> (N, 3) local-frame displacement, ``tasks.local_displacement``)
    the stored samples of the poses ``which`` not in it yet, and to ``gradients`` (key ->
    (J, columns) or None) their sensitivity; a file that does not read back is left to recompute."""
    for i in which:
        k = keys[i]
        if k not in solved and store.has(k) == "done":
            smp = store.load(k)
            if smp is not None:
                solved[k] = local_displacement(model, thetas[i], smp["x"])
                gradients[k] = (smp["dD_dtheta"], smp["dD_columns"]) if "dD_dtheta" in smp else None
