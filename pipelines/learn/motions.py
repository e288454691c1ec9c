"""The motions the learning stages read and make: one motion of ``dynamics.h5`` and the seeded
train/test step motions of a scene that names none."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class MotionData:
    """One motion of ``dynamics.h5``.

    theta : (N, b, 3); x_skin, x_D : (N, n, 3) float64 surface nodes; t : (N,);
    seconds : (N,) backward-Euler wall time per frame.
    """
    name: str
    theta: np.ndarray
    x_skin: np.ndarray
    x_D: np.ndarray
    t: np.ndarray
    seconds: np.ndarray
    fps: float


def motion_data(path: Path, name: str) -> MotionData:
    """Read motion ``name`` from a ``dynamics.h5`` (schema in ``pipelines.store``)."""
    import h5py
    with h5py.File(path, "r") as f:
        if name not in f:
            have = [k for k in f if k != "surface"]
            raise ValueError(f"{path} has no motion {name!r} (has {have}); add it to the scene's "
                             f"[dynamics] and rerun the dynamics stage")
        g = f[name]
        if len(g["t"]) < 2:
            cut = json.loads(f.attrs.get("truncated_motions", "{}")).get(name)
            why = (f": only frames 0-{cut['frames'] - 1} of {cut['of']} converged ({cut['reason'][:200]})"
                   if cut else "")
            raise ValueError(f"{path}: motion {name!r} has {len(g['t'])} frame(s){why}; the springs need "
                             "at least two: fix the motion or the scene as that message says and rerun "
                             "`fleshforge dynamics`")
        fps = float(f.attrs.get("fps", 0.0)) or 1.0 / float(np.diff(g["t"][:2])[0])
        secs = g["stats/seconds"][:] if "stats" in g and "seconds" in g["stats"] else np.zeros(len(g["t"]))
        return MotionData(name, g["theta"][:].astype(np.float64), g["x_skin"][:].astype(np.float64),
                          g["x_D"][:].astype(np.float64), g["t"][:].astype(np.float64),
                          np.asarray(secs, np.float64), fps)


def step_motion(skel, seconds: float, seed: int, joints=(), amplitude: float = 0.35):
    """Keyframes of a jerky motion: each posed joint jumps between seeded targets
    (``amplitude`` of its limit range) in 0.15-0.3 s and holds 0.3-0.6 s, linear
    in between, so the soft tissue keeps jiggling after each stop.

    Returns ``pipelines.keyframes.Keyframes`` (degrees), one track per posed joint.
    """
    from pipelines.keyframes import Keyframes
    rng = np.random.default_rng(seed)
    idx = skel.indices(joints) if len(joints) else np.flatnonzero(skel.parents >= 0)
    tracks = {}
    for i in idx:
        lim = np.degrees(skel.limits[i])                       # (3, 2)
        half = amplitude * np.minimum(-lim[:, 0], lim[:, 1]).clip(min=0)
        t, vals, now = [0.0], [np.zeros(3)], 0.0
        while True:
            move, hold = rng.uniform(0.15, 0.3), rng.uniform(0.3, 0.6)
            if now + move + hold > seconds:
                break
            target = half * rng.uniform(-1, 1, 3) * np.array([1.0, 0.2, 1.0])  # little twist
            t += [now + move, now + move + hold]
            vals += [target, target]
            now += move + hold
        tracks[skel.names[i]] = (np.array(t), np.array(vals))
    return Keyframes(float(seconds), tracks, "linear", False, "")


def evaluation_scene(scene, out: Path):
    """The scene with a train and a test motion for the dynamics / springs / report stages.

    A scene naming both ``[dynamics] train_motion`` and ``test_motion`` is
    returned unchanged. Otherwise two seeded ``step_motion`` keyframe files are
    written to ``OUT/<scene>/motions/`` (train seed 1, test seed 2, so the test
    motion is never seen in training), that directory is added to
    ``$FLESHFORGE_MOTIONS`` (Dask workers inherit it) and the scene is returned
    with ``train_motion = '<scene>_steps_train'``, ``test_motion = '<scene>_steps_test'``.
    """
    import dataclasses
    import os
    dyn = scene.dynamics
    if dyn.train_motion and dyn.test_motion:
        return scene
    from pipelines.keyframes import format_keyframes
    from tetmesh.build import scene_model
    skel = scene_model(scene, out, verbose=False).skeleton
    d = Path(out).resolve() / scene.name / "motions"
    d.mkdir(parents=True, exist_ok=True)
    names = {}
    for role, seed in (("train", 1), ("test", 2)):
        name = f"{scene.name}_steps_{role}"
        text = format_keyframes(step_motion(skel, dyn.seconds, seed, scene.poses.joints))
        p = d / f"{name}.txt"
        if not p.exists() or p.read_text() != text:
            p.write_text(text)
        names[role] = name
    paths = [q for q in os.environ.get("FLESHFORGE_MOTIONS", "").split(os.pathsep) if q]
    if str(d) not in paths:
        os.environ["FLESHFORGE_MOTIONS"] = os.pathsep.join([*paths, str(d)])
    return dataclasses.replace(scene, dynamics=dataclasses.replace(
        dyn, train_motion=dyn.train_motion or names["train"], test_motion=dyn.test_motion or names["test"]))
