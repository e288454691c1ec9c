"""Backward-Euler sequences of the scene's motions → ``OUT/<scene>/dynamics.h5``.

Segments are fixed cuts of each motion (``segment_frames``, never the worker count);
a segment starts from the exact state (float64 positions and velocities) the
segment before ended in, stored with it, so a resumed run continues each motion
exactly where an uninterrupted one would.
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipelines import cluster, manifest, poses
from pipelines.motion_check import checked_motion
from pipelines.stages.common import StageReport, changes_note, client
from pipelines.stages.surface import surface
from pipelines.store import (DYNAMICS_SCHEMA, SampleStore, claim_output, common_attrs, h5_attr, stage_lock,
                             verify_h5, write_h5)
from pipelines.tasks import Physics, Segment, default_physics, model_of, simulate


SEGMENT_FRAMES = 15


def dynamics_motions(scene) -> tuple[str, ...]:
    """Motions a scene's dynamics stage simulates: train and test, or the built-in sweep."""
    names = tuple(dict.fromkeys(m for m in (scene.dynamics.train_motion, scene.dynamics.test_motion) if m))
    return names or ("sweep",)


def checked_motions(scene, model, cache: Path | None = None) -> dict:
    """{name: (motion, correction or None)}: the scene's dynamics motions as the stage simulates
    them, each checked and separated (``motion_check.checked_motion``: a MotionCheckError names
    the frames and the fix) before any solve. With ``cache`` (a directory), a motion checked
    before with the same model, frames, limits and code is read back, not checked again."""
    dyn = scene.dynamics
    out = {}
    for name in dynamics_motions(scene):
        m = poses.motion(name, model.skeleton, fps=dyn.fps, seconds=dyn.seconds, joints=scene.poses.joints)
        out[name] = checked_motion(model, scene, m) if cache is None else _stored_check(model, scene, m, Path(cache))
    return out


def _stored_check(model, scene, m, cache: Path):
    """``checked_motion`` of ``m`` through ``cache/<name>.npz``, keyed by all that decides it."""
    from pipelines import motion_check, model_physics
    from pipelines.motion_check import Correction
    from tetmesh.io import atomic_savez
    limits = manifest.inputs_digest({"max_skin_penetration": scene.poses.max_skin_penetration,
                                     "max_frame_step": scene.dynamics.max_frame_step,
                                     "contact": scene.to_dict().get("contact")})
    code = "|".join(manifest.source_digest(Path(mod.__file__)) for mod in (motion_check, model_physics))
    key = manifest.sample_key(limits, model.key, np.concatenate([np.ravel(m.theta), np.ravel(m.root_translation)]),
                              code, f"{m.name}|{m.fps}")
    path = cache / f"{m.name}.npz"
    try:
        with np.load(path) as z:
            if str(z["key"]) == key:
                corr = None if not int(z["corrected"]) else Correction(
                    tuple(int(f) for f in z["frames"]), float(z["max_angle"]), float(z["before"]), float(z["after"]))
                return replace(m, theta=z["theta"]), corr
    except (OSError, KeyError, ValueError):
        pass                                    # missing, stale or unreadable: check again
    fixed, corr = checked_motion(model, scene, m)
    cache.mkdir(parents=True, exist_ok=True)
    atomic_savez(path, key=key, theta=np.asarray(fixed.theta, np.float64), corrected=int(corr is not None),
                 frames=np.asarray(corr.frames if corr else (), np.int64),
                 max_angle=corr.max_angle if corr else 0.0, before=corr.before if corr else 0.0,
                 after=corr.after if corr else 0.0)
    return fixed, corr


def dynamics(scene, out: Path, workers: int = 2, scheduler: str | None = None, progress: bool = True,
             *, physics: Physics | None = None, segment_frames: int = SEGMENT_FRAMES) -> StageReport:
    """Backward-Euler sequences of the scene's motions → ``OUT/<scene>/dynamics.h5``.

    Each motion is cut into segments of ``segment_frames`` frames; a segment
    is one Dask task that starts from the state the segment before ended in, so
    the motions run in parallel and an interrupted run resumes at the first
    missing segment. A segment's key covers every frame up to its end.
    """
    out = Path(out).absolute()          # the workers write there: never relative to their own cwd
    d = out / scene.name
    with stage_lock(d, "dynamics"):
        claim_output(d, scene)
        return _dynamics(scene, out, workers, scheduler, progress, physics or default_physics(),
                         segment_frames)


def _dynamics(scene, out, workers, scheduler, progress, physics, segment_frames) -> StageReport:
    t0 = time.perf_counter()
    d = out / scene.name
    path = d / "dynamics.h5"
    model = model_of(physics, scene, out)
    dyn = scene.dynamics
    inputs = manifest.physics_inputs(scene, "dynamics")
    ih, code = manifest.inputs_digest(inputs), manifest.code_version("dynamics")
    motions, corrections = {}, {}
    for name, (m, corr) in checked_motions(scene, model, d / "motion_check").items():   # before any solve
        if corr is not None:
            corrections[name] = corr.to_dict()
        segs = []
        for s in cluster.chunks(len(m.theta), segment_frames):
            hist = np.concatenate([m.theta[: s.stop].ravel(), m.root_translation[: s.stop].ravel()])
            key = manifest.sample_key(ih, model.key, hist, code, f"{physics.simulate}|{name}|{s.start}|{dyn.fps}")
            segs.append((s, key))
        motions[name] = (m, segs)
    keys = [k for _, segs in motions.values() for _, k in segs]
    content = manifest.content_hash(DYNAMICS_SCHEMA, keys, Path(__file__), Path(__file__).with_name("surface.py"))
    store = SampleStore(d / "dynamics")
    published = h5_attr(path, "scene_hash") == content
    damage = verify_h5(path) if published else None
    if published and damage is None and all(_stored(store, segs) for _, segs in motions.values()):
        return StageReport(0, len(keys), 0, time.perf_counter() - t0, path,
                           f"reused {len(keys)}/{len(keys)} segments, nothing to do ({path})")
    for k in keys:
        if store.has(k) == "done":
            store.load(k)
    reused = sum(store.has(k) == "done" for k in keys)
    record = {"inputs": inputs, "mesh_key": model.key, "code": code}
    changed = manifest.changes(manifest.read_json(manifest.inputs_path(d, "dynamics")), record)
    results, failures = {}, []
    if reused < len(keys):
        tasks = {name: [Segment(physics, scene, str(out), str(store.root), k, name, s.start,
                                m.theta[s], m.root_translation[s], dyn.fps,
                                m.theta[max(s.start - 2, 0):s.start], m.root_translation[max(s.start - 2, 0):s.start])
                        for s, k in segs]
                 for name, (m, segs) in motions.items()}
        if workers == 0 and not scheduler:
            with cluster.one_thread():           # as a worker runs it: the same bits
                for name, chain in tasks.items():
                    prev = None
                    for seg in chain:
                        prev = simulate(seg, prev)
                        results[seg.key] = prev
        else:
            with client(workers, scheduler, out, "dynamics") as c:
                futs = []
                for name, chain in tasks.items():
                    prev = None
                    for seg in chain:
                        prev = c.submit(cluster.single_threaded, simulate, seg, prev, retries=2, pure=False)
                        futs.append((seg.key, prev))
                res, failures = cluster.gather(c, [f for _, f in futs], progress=progress,
                                               desc=f"{scene.name} dynamics")
                results = {k: r for (k, _), r in zip(futs, res) if r is not None}
    computed = sum(r["status"] == "computed" for r in results.values())
    seg_failed = sum(store.has(k) == "failed" for k in keys)
    attrs = common_attrs(scene, model, DYNAMICS_SCHEMA, code, content)
    attrs.update(fps=float(dyn.fps), substeps=int(dyn.substeps), motions=json.dumps(list(motions)),
                 motion_corrections=json.dumps(corrections))
    groups, incomplete, truncated = {"surface": surface(model)}, [], {}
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
            keep = converged_prefix(bad)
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
        manifest.write_inputs(manifest.inputs_path(d, "dynamics"), record)
    msg = (f"{scene.name}: computed {computed}/{len(keys)} segments of {', '.join(motions)}, reused {reused}"
           + (f", {seg_failed} segment(s) did not converge (see {store.root / 'failed'})" if seg_failed else "")
           + (f", {len(store.corrupted)} corrupted segment file(s) recomputed" if store.corrupted else "")
           + (f", rewrote a damaged {path.name} ({damage})" if damage else "")
           + (f", {len(failures)} task(s) failed after retries: {failures[0].error}" if failures else "")
           + (f"; incomplete: {', '.join(incomplete)} (rerun to resume)" if incomplete else "")
           + "".join(f"; {n}: published frames 0-{t['frames'] - 1} of {t['of']} (frame "
                     f"{t['frames']} did not converge: {t['reason'][:160]})" for n, t in truncated.items())
           + "".join(f"; {n}: skinned contact separated on frames {c['frames'][0]}-{c['frames'][-1]} by up "
                     f"to {c['max_angle_deg']:.2g} deg ({1000 * c['penetration_before_m']:.3g} -> "
                     f"{1000 * c['penetration_after_m']:.3g} mm)" for n, c in corrections.items())
           + changes_note(changed if computed else []) + f" -> {path}")
    missing = sum(len(segs) for name, (_, segs) in motions.items() if name in incomplete)
    return StageReport(computed, reused, seg_failed, time.perf_counter() - t0, path, msg,
                       corrupted=len(store.corrupted), changes=tuple(changed), task_failures=tuple(failures),
                       missing=missing)


def converged_prefix(bad) -> int:
    """Frames of a failed dynamics segment before its first unconverged one that were kept
    (0 when none, or for a record written before the prefix was stored)."""
    if bad is None or "prefix_x_D" not in bad:
        return 0
    return int(len(bad["prefix_x_D"]))


def _stored(store, segs) -> bool:
    """Every segment of a motion is on disk, up to and including a failed one (the segments
    after it are never run)."""
    for _, k in segs:
        state = store.has(k)
        if state != "done":
            return state == "failed"
    return True
