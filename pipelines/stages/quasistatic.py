"""Quasistatic training pairs → ``OUT/<scene>/quasistatic.h5``.

The poses are solved in waves (``pipelines.warmstart.plan``), a function of the
pose set alone; each wave's starts are predicted from exactly the samples of the
waves before it, and each sample's key names that history. A run therefore sends
only the missing samples, a wave at a time, and a resumed run, or a run on any
number of workers, writes the same numbers as one uninterrupted run.

With ``[poses] select = "active"`` the waves after the first ones take the candidates an
ensemble of QNNs trained on the solved samples disagrees most on (``Selector``); each choice
is a function of those samples, recorded under their keys, so the same holds.
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import time
from pathlib import Path

import numpy as np

import pipelines.stages.assemble as assemble    # the submodule, not the package (no import cycle)
from pipelines import cluster, manifest
from pipelines.stages.common import StageReport, changes_note, client, run_serial, task_slots
from pipelines.stages.training import training_thetas
from pipelines.store import QUASISTATIC_SCHEMA, SampleStore, claim_output, h5_attr, stage_lock, verify_h5
from pipelines.tasks import (PenetrationChunk, Physics, PoseChunk, default_physics, local_displacement, model_of,
                             penetration_chunk, solve_chunk)
from pipelines.warmstart import SEED, history_digest, plan, solve_order, wave_starts
from tetmesh.scene import SceneError


def chunk_size(n_missing: int, workers: int) -> int:
    """Poses per task: a few tasks per worker for balance (results do not depend on it)."""
    return int(min(16, max(4, math.ceil(n_missing / max(1, 3 * max(workers, 1))))))


class SampleKeys:
    """Content keys of the samples, a wave at a time: the physics inputs, mesh, code and pose,
    the solver and sensitivity named by ``physics``, the equilibrium check, and the keys of the
    waves before the pose's own (the samples its start is predicted from)."""

    def __init__(self, scene, model, physics: Physics):
        self.inputs = manifest.inputs_digest(manifest.physics_inputs(scene, "quasistatic"))
        self.code = manifest.code_version("quasistatic")
        self.mesh = model.key
        self.base = f"{physics.solve}|{physics.sensitivity}|compare_every={scene.poses.compare_every}"
        self.history: list[str] = []

    def wave(self, thetas: np.ndarray) -> list[str]:
        """The keys of one wave's poses ``thetas``; the wave joins the history of the next."""
        extra = f"{self.base}|history={history_digest(self.history)}"
        keys = [manifest.sample_key(self.inputs, self.mesh, t, self.code, extra) for t in thetas]
        self.history += keys
        return keys


def pose_pool(scene, model, d: Path, limit: int | None = None, depths=None) -> tuple[np.ndarray, np.ndarray]:
    """(pool (Q, b, 3), budget (B,) indices into it): the poses a wave may take and the ones a
    'spread' run solves (``[poses] select``). An 'active' pool holds ``candidates`` times the
    random draws (prefix-stable: the first ``random`` are the spread run's) and the motions'
    frames; it solves as many poses as the budget. ``limit`` keeps the first budget poses;
    ``depths`` measures the pose filter's skinned contact (``training_thetas``)."""
    p = scene.poses
    if p.select == "spread":
        pool = training_thetas(scene, model, d, depths=depths)
        budget = np.arange(len(pool))
    else:
        drawn = p.random * p.candidates
        pool = training_thetas(scene, model, d, random=drawn, depths=depths)
        budget = np.r_[np.arange(p.random), np.arange(drawn, len(pool))].astype(np.int64)
    return pool, budget if limit is None else budget[: int(limit)]


def wave_plan(pool: np.ndarray, budget: np.ndarray, select: str) -> tuple[list, list[int]]:
    """(the waves fixed by the poses alone, the sizes of the selected waves after them): the
    budget's ``plan``; 'active' keeps its single-pose waves and the first full one (the
    ensemble's first data, inside out from rest) and selects the poses of the rest."""
    groups = [budget[g] for g in plan(pool[budget])]
    if select == "spread":
        return groups, []
    fixed = min(len(groups), SEED + 1)
    return groups[:fixed], [len(g) for g in groups[fixed:]]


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


class _Workers:
    """The stage's Dask client, started on first use (a run with nothing to compute starts
    none) and closed with ``stack``; ``workers == 0`` without a scheduler runs in this process."""

    def __init__(self, stack: contextlib.ExitStack, workers: int, scheduler, out: Path):
        self.stack, self.workers, self.scheduler, self.out = stack, workers, scheduler, out
        self.serial = workers == 0 and not scheduler
        self._client = None

    def client(self):
        if self._client is None and not self.serial:
            self._client = self.stack.enter_context(client(self.workers, self.scheduler, self.out, "quasistatic"))
        return self._client

    def slots(self) -> int:
        return 1 if self.serial else task_slots(self.client(), self.workers, self.scheduler)

    def run(self, fn, tasks, progress: bool, desc: str):
        if self.serial:
            return run_serial(fn, tasks, progress, desc)
        return cluster.run(self.client(), fn, tasks, retries=2, progress=progress, desc=desc)


def _depths(physics, scene, out, workers: _Workers, progress: bool):
    """``pose_filter``'s skinned interpenetration of a batch of draws, measured by the workers
    in chunks (each pose on its own: the same numbers as in this process)."""
    def depths(thetas):
        tasks = [PenetrationChunk(physics, scene, str(out), thetas[s])
                 for s in cluster.chunks(len(thetas), 32, workers.slots())]
        res, fails = workers.run(penetration_chunk, tasks, progress,
                                 f"{scene.name} training poses: skinned contact of {len(thetas)} draws")
        if fails:
            raise RuntimeError(f"{scene.name}: measuring the skinned contact of the training draws failed "
                               f"after retries ({fails[0].error}); fix the cause and rerun")
        return np.concatenate(res) if res else np.zeros(0)
    return depths


def _dataset(scene, out, workers, scheduler, progress, limit, physics, chunk) -> StageReport:
    with contextlib.ExitStack() as stack:
        return _solve(scene, out, _Workers(stack, workers, scheduler, out), progress, limit, physics, chunk)


def _solve(scene, out, workers: _Workers, progress, limit, physics, chunk) -> StageReport:
    t0 = time.perf_counter()
    d = out / scene.name
    path = d / "quasistatic.h5"
    model = model_of(physics, scene, out)
    pool, budget = pose_pool(scene, model, d, limit, _depths(physics, scene, out, workers, progress))
    P = len(budget)
    if P == 0:
        raise SceneError(f"scene '{scene.name}': no training poses; set [poses] random > 0 or list "
                         f"[poses] motions")
    fixed, sizes = wave_plan(pool, budget, scene.poses.select)
    n_waves = len(fixed) + len(sizes)
    store = SampleStore(d / "quasistatic")
    selector = Selector(scene, model, store, pool) if sizes else None
    sk = SampleKeys(scene, model, physics)
    keys: list = [None] * len(pool)
    groups: list = []

    def add(g):
        groups.append(np.asarray(g, np.int64))
        for i, k in zip(groups[-1], sk.wave(pool[groups[-1]])):
            keys[i] = k

    for g in fixed:
        add(g)
    while len(groups) < n_waves:                      # the selections a run before this one recorded
        g = selector.recorded(sk.history, np.concatenate(groups), sizes[len(groups) - len(fixed)])
        if g is None:
            break
        add(g)

    def chosen():
        return np.sort(np.concatenate(groups)) if groups else np.zeros(0, np.int64)

    content = manifest.content_hash(QUASISTATIC_SCHEMA, [keys[i] for i in chosen()], *assemble.CODE)
    published = len(groups) == n_waves and h5_attr(path, "scene_hash") == content
    damage = verify_h5(path) if published else None
    if published and damage is None and all(store.has(keys[i]) for i in chosen()):
        return StageReport(0, P, assemble.failed_count(path), time.perf_counter() - t0, path,
                           f"reused {P}/{P} samples, nothing to do ({path})")

    inputs = manifest.physics_inputs(scene, "quasistatic")
    code = manifest.code_version("quasistatic")
    record = {"inputs": inputs, "mesh_key": model.key, "code": code}
    changed = manifest.changes(manifest.read_json(manifest.inputs_path(d, "quasistatic")), record)
    solved, gradients = {}, {}
    _load_solved(store, model, keys, pool, chosen(), solved, gradients)   # verifies every stored file
    computed, failures = 0, []
    if len(groups) < n_waves or not _complete(store, keys, groups, solved):
        slots = workers.slots()
        for w in range(n_waves):
            if w == len(groups):       # the earlier waves are complete: the ensemble picks this one
                if not _complete(store, keys, groups, solved):
                    break
                add(selector.select(sk.history, chosen(), keys, sizes[w - len(fixed)], progress,
                                    f"{scene.name} quasistatic, wave {w + 1}/{n_waves}"))
                _load_solved(store, model, keys, pool, groups[-1], solved, gradients)
            g = groups[w]
            tasks = _wave_tasks(physics, scene, out, store, model, keys, pool, groups[:w], g,
                                solved, gradients, chunk or chunk_size(len(g), slots),
                                None if chunk else slots)
            if tasks is None:          # an earlier wave is incomplete: this one cannot be predicted
                break
            if not tasks:
                continue
            desc = f"{scene.name} quasistatic, wave {w + 1}/{n_waves} ({len(g)} poses)"
            res, fails = workers.run(solve_chunk, tasks, progress, desc)
            failures += fails
            computed += sum(s["status"] == "computed" for r in res if r for s in r)
            _load_solved(store, model, keys, pool, g, solved, gradients)
    ids = chosen()
    content = manifest.content_hash(QUASISTATIC_SCHEMA, [keys[i] for i in ids], *assemble.CODE)
    rep = assemble.quasistatic(scene, model, store, [keys[i] for i in ids], pool[ids], content, code, path,
                               ids=ids, unselected=P - len(ids), selection=selector.used if selector else None)
    missing = rep["missing"]
    reused = sum(store.has(keys[i]) is not None for i in ids) - computed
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


def _open(store, solved, key: str) -> bool:
    """Whether the sample ``key`` is neither solved (loaded in ``solved``) nor recorded as failed."""
    return key not in solved and store.has(key) != "failed"


def _complete(store, keys, groups, solved) -> bool:
    """Whether every pose of ``groups`` is solved or recorded as failed."""
    return not any(_open(store, solved, keys[i]) for g in groups for i in g)


class Selector:
    """The poses of the selected waves ('active'): the candidates not taken yet where an
    ensemble trained on the solved samples disagrees most (``qnn.active``, with the QNN
    stage's PCA+MLP settings). Each choice is recorded in ``store.root/selection`` under a key
    of what decides it (the history's sample keys, the pool, the wave size, the settings and
    code), so a resumed run takes the poses an uninterrupted one took without training again."""

    def __init__(self, scene, model, store: SampleStore, pool: np.ndarray):
        from pipelines.learn.qnn_stage import QNNSettings, qnn_code
        from qnn.active import MEMBERS
        qs = QNNSettings()
        self.scene, self.model, self.store, self.pool = scene, model, store, pool
        self.pca, self.train, self.members = dict(qs.pca), dict(qs.train), MEMBERS
        self.dir = store.root / "selection"
        self.used: list[dict] = []            # the records of this run's selected waves, in order
        self.identity = manifest.key("active-selection", self.pca, self.train, self.members,
                                     hashlib.sha256(np.ascontiguousarray(pool, np.float64).tobytes()).hexdigest(),
                                     qnn_code() + [manifest.source_digest(Path(__file__))])

    def _path(self, history: list[str], k: int) -> Path:
        return self.dir / f"{manifest.key(self.identity, history_digest(history), int(k))}.json"

    def recorded(self, history: list[str], taken: np.ndarray, k: int) -> np.ndarray | None:
        """The poses recorded for the wave after ``history`` (its sample keys; ``taken`` the
        poses of those waves), or None when there is no record or it is not k new pool poses."""
        rec = manifest.read_json(self._path(history, k))
        try:
            g = np.asarray(rec["poses"], np.int64)
        except (TypeError, KeyError, ValueError):
            return None
        ok = g.shape == (k,) and len(np.unique(g)) == k and np.all((g >= 0) & (g < len(self.pool)))
        if not ok or np.isin(g, taken).any():
            return None
        self.used.append(rec)
        return g

    def select(self, history: list[str], taken: np.ndarray, keys: list, k: int, progress: bool,
               desc: str) -> np.ndarray:
        """The k candidates to solve after ``history``, recorded before they are returned; the
        ensemble trains in this process, one member after another on one thread."""
        from qnn.active import disagreement, most_disputed
        from qnn.config import TrainConfig
        from pipelines.progress import steps
        t0 = time.perf_counter()
        cand = np.setdiff1d(np.arange(len(self.pool)), taken)
        done = [int(i) for i in taken if self.store.has(keys[i]) == "done"]
        if len(done) < 3:          # too little to train on: inside out from rest, as 'spread'
            pick, s, how = cand[solve_order(self.pool[cand])[:k]], None, "inside out (fewer than 3 solved)"
        else:
            data = assemble.training_data(self.scene, self.model, self.store, [keys[i] for i in done], done)
            desc = f"{desc}: choosing {k} of {len(cand)} candidates ({self.members} QNNs on {data.n_poses} poses)"
            with steps(1, desc, progress) as bar, cluster.one_thread():
                s = disagreement(data, self.pool[cand], self.pca, TrainConfig.from_dict(self.train), self.members)
                bar.update(1)
            order = most_disputed(s, k)
            pick, s, how = cand[order], s[order], "ensemble disagreement"
        rec = {"poses": pick.tolist(), "criterion": how, "candidates": int(len(cand)), "trained_on": len(done),
               "disagreement_mm": None if s is None else (1000.0 * s).tolist(), "seconds": time.perf_counter() - t0}
        manifest.write_json(self._path(history, k), rec)
        self.used.append(rec)
        return pick


def _wave_tasks(physics, scene, out, store, model, keys, thetas, before, wave, solved, gradients, size,
                slots=None):
    """The tasks of one wave's missing poses, or None when a pose of an earlier wave is neither
    solved nor recorded as failed (its prediction would differ from an uninterrupted run's).
    Tasks of ``size`` poses, shrinking at the wave's end when ``slots`` is given (``cluster.chunks``).

    The starts come from the solved samples of the waves ``before``, in key order, predicted
    for the whole wave (so a pose's start does not depend on which others are missing)."""
    if not _complete(store, keys, before, solved):
        return None
    hist = {keys[i]: int(i) for g in before for i in g}           # key -> one pose of that key
    todo = [int(i) for i in wave if _open(store, solved, keys[i])]
    if not todo:
        return []
    hk = sorted(k for k in hist if k in solved)
    starts, sources = wave_starts(thetas[wave], thetas[[hist[k] for k in hk]],
                                  np.stack([solved[k] for k in hk]) if hk else np.zeros((0, 0, 3)),
                                  [gradients.get(k) for k in hk])
    pos = {int(i): j for j, i in enumerate(wave)}
    every = scene.poses.compare_every
    tasks = []
    for s in cluster.chunks(len(todo), size, slots):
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
