"""What runs on a worker: a chunk of poses, or one segment of a motion.

A task loads the scene model once per worker process (memoised by key),
solves its samples, each from the start the stage gave it (``pipelines.warmstart``:
never from what another pose of the task did, so a result does not depend on how
the poses were cut into tasks), and stores every finished sample atomically
before the next one starts, so a killed worker loses at most the sample in flight.

The physics is named by ``Physics`` (importable "module:function" strings, so
tasks pickle by reference and a test can swap in a fake solver, also in a
subprocess, via ``FLESHFORGE_PHYSICS=module:attribute``).
"""
from __future__ import annotations

import importlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.store import SampleStore
from tetmesh.skinning import polar_rotations


@dataclass(frozen=True)
class Physics:
    """Where the model loader, the pose solver and the segment simulator live.

    model : "module:function" ``(scene, out) -> model`` (``tetmesh.build.SceneModel``-like).
    solve : ``(model, theta (b, 3), x0 (N, 3) | None) -> (x (N, 3), stats dict)``.
    simulate : ``(model, thetas (F, b, 3), fps, state | None, root_translation (F, 3) | None)
        -> (X (F, N, 3), stats dict of (F,) lists, state)``.
    sensitivity : ``(model, theta, x) -> (J (k, N, 3), columns (k,)) | None``, the derivative of
        a solved sample's local displacement in its sampled angles, stored with the sample for
        the gradient-enhanced warm starts (``pipelines.warmstart``); "" for none.
    """
    model: str = "pipelines.samples:load_model"
    solve: str = "pipelines.samples:solve_pose"
    simulate: str = "pipelines.samples:simulate_segment"
    sensitivity: str = "pipelines.samples:displacement_sensitivity"


def resolve(name: str):
    """The object named "package.module:attribute"."""
    mod, _, attr = name.partition(":")
    if not attr:
        raise ValueError(f"expected 'module:attribute', got {name!r}")
    return getattr(importlib.import_module(mod), attr)


def default_physics() -> Physics:
    """``Physics()``, or the instance named by ``$FLESHFORGE_PHYSICS`` (tests, fakes)."""
    name = os.environ.get("FLESHFORGE_PHYSICS")
    return resolve(name) if name else Physics()


_MODELS: dict = {}


def model_of(physics: Physics, scene, out) -> object:
    """The scene model in this process, loaded once per (loader, scene, out)."""
    k = (physics.model, scene.digest(), str(out))
    if k not in _MODELS:
        _MODELS.clear()        # one scene per worker at a time: bound the memory
        _MODELS[k] = resolve(physics.model)(scene, Path(out))
    return _MODELS[k]


# --- frames and warm starts ------------------------------------------------

def skin_frames(model, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skinned positions (N, 3) and local frames R (N, 3, 3) of every node at pose ``theta (b, 3)``:
    the polar rotations by Newton's iteration, by SVD for a pose where a blended transform has
    none that way (det <= 0); the two agree to round-off."""
    T = model.skin_transforms(np.asarray(theta, np.float64)[None])[0]
    x_skin = np.einsum("nij,nj->ni", T[:, :, :3], model.mesh.X) + T[:, :, 3]
    try:
        return x_skin, polar_rotations(T[:, :, :3], method="newton")
    except ValueError:
        return x_skin, polar_rotations(T[:, :, :3])


def warm_start(model, theta: np.ndarray, prev_theta: np.ndarray, prev_x: np.ndarray) -> np.ndarray:
    """Initial guess for ``theta`` from a solved nearby pose.

    The previous displacement, expressed in the previous local skinning frames,
    is carried into the new frames: x0 = x_skin(θ) + R(θ) R(θ')ᵀ (x' − x_skin(θ')).
    Kinematic nodes land exactly on their targets (their displacement is zero).
    """
    return start_from_displacement(model, theta, local_displacement(model, prev_theta, prev_x))


def local_displacement(model, theta: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(N, 3) R(θ)ᵀ (x − x_skin(θ)): positions ``x (N, 3)`` as a displacement in the local
    skinning frames of pose ``theta`` (the inverse of ``start_from_displacement``)."""
    xs, R = skin_frames(model, theta)
    return np.einsum("nji,nj->ni", R, np.asarray(x, np.float64) - xs)


def start_from_displacement(model, theta: np.ndarray, d_local: np.ndarray) -> np.ndarray:
    """(N, 3) x_skin(θ) + R(θ) d: a local-frame displacement ``d_local (N, 3)`` (a prediction,
    ``pipelines.warmstart``) placed at pose ``theta``."""
    xs, R = skin_frames(model, theta)
    return xs + np.einsum("nij,nj->ni", R, np.asarray(d_local, np.float64))


# --- the training poses' skinned contact ----------------------------------

@dataclass(frozen=True, eq=False)
class PenetrationChunk:
    """Poses ``thetas (c, b, 3)`` whose skinned interpenetration one task measures."""
    physics: Physics
    scene: object
    out: str
    thetas: np.ndarray


def penetration_chunk(task: PenetrationChunk) -> np.ndarray:
    """(c,) ``model_physics.skin_penetration`` of the chunk's poses on this worker's model."""
    from pipelines.model_physics import skin_penetration
    return skin_penetration(model_of(task.physics, task.scene, task.out), task.thetas)


# --- quasistatic chunks ----------------------------------------------------

@dataclass(frozen=True, eq=False)
class PoseChunk:
    """Poses solved by one task, each from its own start.

    keys : (c,) content keys; ids : (c,) sample ids; thetas : (c, b, 3).
    d_start : () or (c,) local displacements (N, 3) float32 to start from
        (``pipelines.warmstart.wave_starts``), None to start from the skin.
    sources : () or (c,) what each start is: "predicted", "neighbour" or "skin".
    compare : () or (c,) bools: also solve from the other start (the skin for an offered
        start) and record whether it reaches another equilibrium (``[poses] compare_starts``).
    """
    physics: Physics
    scene: object
    out: str
    root: str
    keys: tuple
    ids: tuple
    thetas: np.ndarray
    d_start: tuple = ()
    sources: tuple = ()
    compare: tuple = ()


def same_equilibrium(model, x: np.ndarray, y: np.ndarray) -> bool:
    """Whether two converged solves ``x, y (N, 3)`` are one equilibrium: no node apart by more
    than 1e-4 of the rest mesh's extent (far above Newton's tolerance, far below a basin)."""
    X = np.asarray(model.mesh.X)
    extent = float(np.linalg.norm(X.max(axis=0) - X.min(axis=0)))
    return bool(np.max(np.linalg.norm(np.asarray(x) - np.asarray(y), axis=1)) <= 1e-4 * extent)


def sample_arrays(model, theta: np.ndarray, x: np.ndarray) -> dict:
    """What one stored quasistatic sample holds (see ``pipelines.store``); ``solve_chunk`` adds
    ``dD_dtheta`` (k, N, 3) float32 and ``dD_columns`` (k,) where the physics has a
    sensitivity (the warm-start predictor's gradients; not in the published HDF5)."""
    n = model.mesh.n_surface
    xs, R = skin_frames(model, theta)
    d_local = np.einsum("nji,nj->ni", R[:n], x[:n] - xs[:n])
    return {"theta": np.asarray(theta, np.float64), "x": np.asarray(x, np.float64),
            "x_skin": xs[:n].astype(np.float32), "d_local": d_local.astype(np.float32),
            "A_rot": R[:n].astype(np.float32)}


def solve_chunk(task: PoseChunk) -> list[dict]:
    """Solve the missing samples of a chunk; return one summary dict per sample.

    The equilibrium kept is the one the solver reaches from the pose's start (its retry from
    the other start where that fails, ``pipelines.samples.solve_pose``); ``stats`` records the
    start that won, its energy, and ``multi_equilibrium``: the other start, where it was also
    solved, converged to a different equilibrium (its energy in ``other_energy``).
    """
    model = model_of(task.physics, task.scene, task.out)
    solve = resolve(task.physics.solve)
    store = SampleStore(Path(task.root))
    out = []
    c = len(task.keys)
    starts, sources, compare = task.d_start or (None,) * c, task.sources or ("skin",) * c, task.compare or (False,) * c
    for key, sid, theta, d0, source, cmp in zip(task.keys, task.ids, task.thetas, starts, sources, compare):
        state = store.has(key)
        if state == "done" and store.load(key) is not None:
            out.append({"key": key, "id": sid, "status": "reused"})
            continue
        if state == "failed":
            out.append({"key": key, "id": sid, "status": "failed-reused"})
            continue
        x0 = None if d0 is None else start_from_displacement(model, theta, d0)
        t0 = time.perf_counter()
        x, stats = solve(model, theta, x0)
        # "warm": the solve started from the offered start (a solver may decline a poor one)
        warm = bool(stats.get("warm_used", x0 is not None))
        stats = dict(stats, seconds=float(stats.get("seconds", time.perf_counter() - t0)),
                     warm=warm, warm_offered=x0 is not None, start=source if warm else "skin",
                     sample_id=int(sid), multi_equilibrium=False)
        ok = bool(stats.get("converged")) and bool(np.all(np.isfinite(x)))
        if ok and cmp and x0 is not None and not stats.get("retried"):
            y, other = solve(model, theta, None)
            stats["compare_seconds"] = float(other.get("seconds", 0.0))
            stats["other_converged"] = bool(other.get("converged"))
            if other.get("converged") and np.all(np.isfinite(y)):
                stats["other_energy"] = float(other.get("energy", np.nan))
                stats["multi_equilibrium"] = not same_equilibrium(model, x, y)
        if not ok:
            stats["converged"] = False
            store.save(key, {"theta": np.asarray(theta, np.float64)}, stats, failed=True)
        else:
            arrays = sample_arrays(model, theta, x)
            if task.physics.sensitivity:
                t1 = time.perf_counter()
                grad = resolve(task.physics.sensitivity)(model, theta, x)
                stats["sensitivity_seconds"] = time.perf_counter() - t1
                if grad is not None:
                    arrays.update(dD_dtheta=grad[0], dD_columns=np.asarray(grad[1], np.int64))
            store.save(key, arrays, stats)
        out.append({"key": key, "id": sid, "status": "computed" if ok else "failed",
                    "iterations": int(stats.get("iterations", 0)), "warm": warm, "start": stats["start"],
                    "seconds": stats["seconds"]})
    return out


# --- dynamics segments -----------------------------------------------------

@dataclass(frozen=True, eq=False)
class Segment:
    """Frames ``start:stop`` of one motion; its state comes from the segment before."""
    physics: Physics
    scene: object
    out: str
    root: str
    key: str
    motion: str
    start: int
    thetas: np.ndarray            # (f, b, 3) this segment's frames
    root_translation: np.ndarray  # (f, 3)
    fps: float
    lead_theta: np.ndarray | None = None   # (L <= 2, b, 3) the frames before: the warm start's guide
    lead_root: np.ndarray | None = None    # (L, 3)


# what a segment hands the next: positions, velocities and, with BDF2, the step before them
STATE = ("x", "v", "x_prev", "v_prev", "h_prev")


def simulate(task: Segment, previous: dict | None) -> dict:
    """Simulate one segment (or reuse it); returns {"key", "state", "status", ...}.

    ``previous`` is the result of the segment before (None for the first); its
    ``state`` (positions, velocities) starts this one. A stored segment is
    reused without touching the solver; a segment recorded as failed is not
    retried (status "failed-reused"), and the segments after a failed one are
    skipped.
    """
    store = SampleStore(Path(task.root))
    s = store.load(task.key)
    if s is not None:
        return {"key": task.key, "status": "reused", "state": {k: s["state_" + k] for k in STATE if "state_" + k in s}}
    if previous is not None and previous.get("state") is None:
        return {"key": task.key, "status": "skipped", "state": None}
    if store.has(task.key) == "failed":
        # deterministic physics: the same inputs fail the same way (a change of them is a new key)
        return {"key": task.key, "status": "failed-reused", "state": None}
    model = model_of(task.physics, task.scene, task.out)
    sim = resolve(task.physics.simulate)
    state = None if previous is None else previous["state"]
    if state is not None and task.lead_theta is not None:
        state = dict(state, lead_theta=task.lead_theta, lead_root=task.lead_root)
    t0 = time.perf_counter()
    X, stats, new_state = sim(model, task.thetas, task.fps, state, task.root_translation)
    n = model.mesh.n_surface
    conv = np.asarray(stats.get("converged", [True] * len(X)), bool)
    ok = bool(conv.all()) and bool(np.all(np.isfinite(X)))
    xs = np.stack([skin_frames_translated(model, th, tr) for th, tr in zip(task.thetas, task.root_translation)])
    meta = {"motion": task.motion, "start": task.start, "frames": len(X),
            "seconds": time.perf_counter() - t0}
    arrays = {"theta": task.thetas, "root_translation": task.root_translation,
              "x_D": X[:, :n].astype(np.float32), "x_skin": xs[:, :n].astype(np.float32),
              "iterations": np.asarray(stats.get("iterations", np.zeros(len(X))), np.int64),
              "residual": np.asarray(stats.get("residual", np.zeros(len(X))), np.float64),
              "frame_seconds": np.asarray(stats.get("seconds", np.zeros(len(X))), np.float64),
              "converged": conv, **{"state_" + k: new_state[k] for k in STATE if k in new_state}}
    if not ok:
        why = "; ".join(str(m) for m in stats.get("message", [])) or "a frame did not converge"
        # the frames before the first unconverged one are ground truth: kept, so the motion can
        # be published up to there (the rest of the segment's arrays are not)
        keep = int(np.argmin(conv)) if not conv.all() else 0
        prefix = {k: arrays[k][:keep] for k in ("root_translation", "x_D", "x_skin", "frame_seconds")}
        store.save(task.key, dict({k: arrays[k] for k in ("theta", "iterations", "residual", "converged")},
                                  **{f"prefix_{k}": v for k, v in prefix.items()}),
                   dict(meta, converged=False, message=why, converged_prefix=keep), failed=True)
        return {"key": task.key, "status": "failed", "state": None}
    store.save(task.key, arrays, dict(meta, converged=True))
    return {"key": task.key, "status": "computed", "state": new_state,
            "iterations": int(arrays["iterations"].sum())}


def skin_frames_translated(model, theta: np.ndarray, root_translation: np.ndarray) -> np.ndarray:
    """(N, 3) skinned node positions at one frame including the root translation."""
    xs, _ = skin_frames(model, theta)
    return xs + np.asarray(root_translation, np.float64)[None]
