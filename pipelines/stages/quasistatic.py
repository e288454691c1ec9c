"""Quasistatic training pairs → ``OUT/<scene>/quasistatic.h5``.

The poses are solved in waves (``pipelines.warmstart.plan``), a function of the
pose set alone; each wave's starts are predicted from exactly the samples of the
waves before it, and each sample's key names that history. A run therefore sends
only the missing samples, a wave at a time, and a resumed run, or a run on any
number of workers, writes the same numbers as one uninterrupted run.

With ``[poses] select = "active"`` (``Schedule``, ``pipelines.active``) the waves after the
first inside-out ones are chosen from a larger candidate pool by an ensemble trained on the
samples of the waves before; each choice is kept under its selection key, which the chosen
samples' keys name, so the same holds.
"""
from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

import pipelines.stages.assemble as assemble    # the submodule, not the package (no import cycle)
from pipelines import cluster, manifest
from pipelines.active import ACTIVE_FROM, Ensemble, SelectionStore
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
    keys: list = [None] * len(thetas)
    history: list[str] = []
    for g in groups:
        for i, k in zip(g, wave_keys(scene, model, physics, thetas[g], history)):
            keys[i] = k
        history += [keys[i] for i in g]
    return keys


def wave_keys(scene, model, physics: Physics, thetas: np.ndarray, history: list, chosen_by: str = "") -> list:
    """The keys of one wave's poses ``thetas (q, b, 3)`` after the samples ``history`` (keys);
    ``chosen_by``: the ``pipelines.active.selection_key`` of an actively chosen wave."""
    ih = manifest.inputs_digest(manifest.physics_inputs(scene, "quasistatic"))
    code = manifest.code_version("quasistatic")
    extra = (f"{physics.solve}|{physics.sensitivity}|compare_every={scene.poses.compare_every}"
             f"|history={history_digest(history)}" + (f"|chosen_by={chosen_by}" if chosen_by else ""))
    return [manifest.sample_key(ih, model.key, t, code, extra) for t in thetas]


class Schedule:
    """The waves of one run: pool indices per wave and their keys, known up front for
    ``[poses] select = "order"`` (``warmstart.plan``), wave by wave for ``"active"``.

    pool : (C, b, 3) the poses a wave may take (``"order"``: the training poses);
    budget : poses to solve; groups : the waves known so far ((q,) pool indices each);
    keys : (C,) key per pool pose (None until chosen); selections : wave -> ``active.Selection``.
    """

    def __init__(self, scene, model, physics, d: Path, limit, ensemble):
        self.scene, self.model, self.physics, self.ensemble = scene, model, physics, ensemble
        p = scene.poses
        self.active = p.select == "active"
        # the active pool: candidates x random draws (prefix-stable: the first random are the
        # order mode's), then the motion frames
        self.pool = training_thetas(scene, model, d, random=p.candidates * p.random if self.active else None)
        base = np.arange(len(self.pool))
        if self.active:
            base = np.r_[np.arange(p.random), np.arange(p.candidates * p.random, len(self.pool))]
        base = base[: None if limit is None else int(limit)]
        self.budget = len(base)
        self.keys: list = [None] * len(self.pool)
        self.groups: list = []
        self.selections: dict = {}
        first = [base[g] for g in plan(self.pool[base])]
        if self.active:            # inside out until the ensemble has samples to train on
            n = np.cumsum([len(g) for g in first])
            first = first[: int(np.searchsorted(n, min(ACTIVE_FROM, self.budget))) + 1]
        for g in first:
            self._add(g)

    def _add(self, g: np.ndarray, chosen_by: str = "") -> None:
        hist = [self.keys[i] for w in self.groups for i in w]
        for i, k in zip(g, wave_keys(self.scene, self.model, self.physics, self.pool[g], hist, chosen_by)):
            self.keys[i] = k
        self.groups.append(np.asarray(g, np.int64))

    @property
    def chosen(self) -> np.ndarray:
        """(q,) pool indices of every known wave, in wave order."""
        return np.concatenate(self.groups) if self.groups else np.zeros(0, np.int64)

    @property
    def complete(self) -> bool:
        """Every wave is known (the budget is chosen, or the pool is exhausted)."""
        n = len(self.chosen)
        return n >= self.budget or n >= len(self.pool) or not self.active

    def extend(self, selections, store, solved: dict | None, gradients: dict | None) -> bool:
        """Add the next active wave: its choice from ``selections`` (an ``active.SelectionStore``)
        or, given the ``solved``/``gradients`` samples (key -> local displacement / (J, cols)),
        from an ensemble trained on them, stored there. False when the schedule is complete, or
        the choice is neither stored nor computable (no samples given, or a history sample
        neither solved nor recorded as failed in the sample ``store``)."""
        from pipelines.active import choose, selection_key
        from pipelines.warmstart import SEED, WAVE_GROWTH
        if self.complete:
            return False
        chosen = self.chosen
        hist = [self.keys[i] for i in chosen]
        k = min(max(SEED, int(np.ceil((WAVE_GROWTH - 1.0) * len(chosen)))), self.budget - len(chosen))
        key = selection_key(self.ensemble, self.pool, chosen.tolist(), hist, k)
        sel = selections.load(key)
        if sel is None:
            if solved is None or any(h not in solved and store.has(h) != "failed" for h in hist):
                return False
            hk = sorted({h for h in hist if h in solved})
            first = {h: int(i) for i, h in zip(chosen, hist)}
            n = self.model.mesh.n_surface
            sel = choose(self.pool, chosen, self.pool[[first[h] for h in hk]],
                         np.stack([solved[h][:n] for h in hk]),
                         [None if gradients.get(h) is None else (gradients[h][0][:, :n], gradients[h][1]) for h in hk],
                         k, self.model.skeleton.names, self.scene.poses.joints, self.ensemble)
            selections.save(key, sel)
        self.selections[len(self.groups)] = sel
        self._add(sel.chosen, key)
        return True

    def wave_stats(self) -> dict:
        """(C,) per pool pose: its wave (-1 unchosen) and disagreement (NaN: not actively chosen)."""
        wave = np.full(len(self.pool), -1, np.int64)
        dis = np.full(len(self.pool), np.nan)
        for w, g in enumerate(self.groups):
            wave[g] = w
            if w in self.selections:
                dis[g] = self.selections[w].disagreement
        return {"wave": wave, "disagreement": dis}


def compared(key: str, every: int) -> bool:
    """Whether the pose of ``key`` is also solved from the other start: about one in ``every``
    (0: none), chosen by its key so that the choice is part of what the key says."""
    return every > 0 and int(key[:8], 16) % every == 0


def dataset(scene, out: Path, workers: int = 2, scheduler: str | None = None, progress: bool = True,
            limit: int | None = None, *, physics: Physics | None = None,
            chunk: int | None = None, ensemble: Ensemble | None = None) -> StageReport:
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
    ensemble : the networks of ``[poses] select = "active"`` (default ``active.Ensemble()``,
        the QNN stage's PCA+MLP).
    """
    out = Path(out).absolute()          # the workers write there: never relative to their own cwd
    d = out / scene.name
    with stage_lock(d, "dataset"):
        claim_output(d, scene)
        return _dataset(scene, out, workers, scheduler, progress, limit,
                        physics or default_physics(), chunk,
                        ensemble or (Ensemble() if scene.poses.select == "active" else None))


def _dataset(scene, out, workers, scheduler, progress, limit, physics, chunk, ensemble) -> StageReport:
    t0 = time.perf_counter()
    d = out / scene.name
    path = d / "quasistatic.h5"
    model = model_of(physics, scene, out)
    sched = Schedule(scene, model, physics, d, limit, ensemble)
    P = sched.budget
    if P == 0:
        raise SceneError(f"scene '{scene.name}': no training poses; set [poses] random > 0 or list "
                         f"[poses] motions")
    store = SampleStore(d / "quasistatic")
    selections = SelectionStore(store.root / "selection")
    while sched.extend(selections, store, None, None):      # the active waves already chosen
        pass
    thetas, keys = sched.pool, sched.keys
    if sched.complete:
        content = manifest.content_hash(QUASISTATIC_SCHEMA, [keys[i] for i in np.sort(sched.chosen)],
                                        *assemble.CODE)
        published = h5_attr(path, "scene_hash") == content
        damage = verify_h5(path) if published else None
        if published and damage is None and all(store.has(keys[i]) for i in sched.chosen):
            return StageReport(0, P, assemble.failed_count(path), time.perf_counter() - t0, path,
                               f"reused {P}/{P} samples, nothing to do ({path})")
    else:
        damage = None

    inputs = manifest.physics_inputs(scene, "quasistatic")
    code = manifest.code_version("quasistatic")
    record = {"inputs": inputs, "mesh_key": model.key, "code": code}
    changed = manifest.changes(manifest.read_json(manifest.inputs_path(d, "quasistatic")), record)
    solved, gradients = {}, {}
    _load_solved(store, model, keys, thetas, sched.chosen, solved, gradients)   # verifies every stored file
    computed, failures, w = 0, [], 0
    reused = sum(keys[i] in solved or store.has(keys[i]) == "failed" for i in sched.chosen)
    if reused < P or not sched.complete:
        serial = workers == 0 and not scheduler
        with (contextlib.nullcontext() if serial else client(workers, scheduler, out, "quasistatic")) as c:
            slots = 1 if serial else task_slots(c, workers, scheduler)
            while w < len(sched.groups) or sched.extend(selections, store, solved, gradients):
                g = sched.groups[w]
                tasks = _wave_tasks(physics, scene, out, store, model, keys, thetas, sched.groups[:w], g,
                                    solved, gradients, chunk or chunk_size(len(g), slots))
                if tasks is None:          # an earlier wave is incomplete: this one cannot be predicted
                    break
                w += 1
                if not tasks:
                    continue
                desc = f"{scene.name} quasistatic, wave {w}" + ("" if sched.active else f"/{len(sched.groups)}") \
                    + f" ({len(g)} poses)"
                if serial:
                    res, fails = run_serial(solve_chunk, tasks, progress, desc)
                else:
                    res, fails = cluster.run(c, solve_chunk, tasks, retries=2, progress=progress, desc=desc)
                failures += fails
                computed += sum(s["status"] == "computed" for r in res if r for s in r)
                _load_solved(store, model, keys, thetas, g, solved, gradients)
    chosen = np.sort(sched.chosen)          # published in pool order (order mode: as the training poses)
    content = manifest.content_hash(QUASISTATIC_SCHEMA, [keys[i] for i in chosen], *assemble.CODE)
    ws = sched.wave_stats()
    rep = assemble.quasistatic(scene, model, store, [keys[i] for i in chosen], thetas[chosen], content, code, path,
                               unchosen=P - len(chosen), pool_index=chosen, wave=ws["wave"][chosen],
                               disagreement=ws["disagreement"][chosen], selection=_selection_attrs(sched))
    missing = rep["missing"]
    if not failures and not missing:
        manifest.write_inputs(manifest.inputs_path(d, "quasistatic"), record)
    ens = sum(s.seconds for s in sched.selections.values())
    msg = (f"{scene.name}: computed {computed}/{P} samples, reused {reused}"
           + (f", {len(sched.selections)} active wave(s) chosen from {len(thetas)} candidates "
              f"(ensembles {ens:.1f} s)" if sched.selections else "")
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


def _selection_attrs(sched: Schedule) -> dict:
    """What chose the poses (a JSON attr) and the ensembles' seconds per active wave (a timing)."""
    p = sched.scene.poses
    sel = {"select": p.select, "pool": int(len(sched.pool)), "budget": int(sched.budget)}
    if sched.active:
        sel.update(active_from=ACTIVE_FROM, ensemble=asdict(sched.ensemble))
    return {"selection": json.dumps(sel, sort_keys=True),
            "selection_s": json.dumps([round(sched.selections[w].seconds, 3) for w in sorted(sched.selections)])}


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
