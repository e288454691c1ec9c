"""The springs stage: per-vertex ``ks, kd`` fitted on the TRAIN motion, cached by key."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipelines import manifest
from pipelines.learn.motions import MotionData, motion_data
from pipelines.learn.qnn_stage import LearnReport, qnn_dir, surface_transforms
from pipelines.store import atomic_savez


@dataclass(frozen=True)
class SpringSettings:
    """Robust LM fit settings (``springs.fit.robust_fit``): ``drop`` worst frames, ``max_iter``."""
    drop: float = 0.1
    max_iter: int = 100


def qnn_positions(qnn, model, motion: MotionData) -> np.ndarray:
    """(N, n, 3) x_net = x_skin + R(θ) d_net(θ) through a motion's frames.

    The stored ``x_skin`` already carries the motion's root translation; R is
    the polar rotation of each surface node's blended skinning transform.
    """
    from qnn.skin import local_frames, world_displacements
    A = surface_transforms(model)(motion.theta)
    return motion.x_skin + world_displacements(local_frames(A), qnn.d_local(motion.theta))


def fit_springs(scene, out: Path, motion: str | None = None, model=None,
                settings: SpringSettings = SpringSettings(), verbose: bool = True) -> LearnReport:
    """Fit per-vertex springs on the TRAIN motion → ``OUT/<scene>/springs.npz``.

    Parameters
    ----------
    scene : Scene; its ``dynamics.train_motion`` is fitted (``motion`` overrides).
    out : output root; reads ``dynamics.h5`` and the QNN bundle ``qnn/qnn.pt``.

    The sequence starts at rest (backward Euler from the rest state), so the
    spring state starts at ``x_D[0]`` with zero velocity.
    Returns LearnReport with ``path`` the .npz (arrays ks, kd (n,)).
    """
    t0 = time.perf_counter()
    name = motion or scene.dynamics.train_motion
    if not name:
        raise ValueError(f"scene '{scene.name}' names no [dynamics] train_motion to fit the springs on; "
                         f"set train_motion (and test_motion) in the scene")
    d = Path(out) / scene.name
    dyn = d / "dynamics.h5"
    qman = manifest.read_json(qnn_dir(scene.name, out) / "manifest.json")
    if not qman:
        raise FileNotFoundError(f"no QNN manifest in {qnn_dir(scene.name, out)}: run train_qnn first")
    key = manifest.key(manifest.LEARN_VERSION, manifest.scene_hash(dyn), qman["key"], name, asdict(settings))
    path, mpath = d / "springs.npz", d / "springs.json"
    man = manifest.read_json(mpath)
    if man and man.get("key") == key and path.exists():
        msg = f"[springs] {scene.name}: reused ({man['n']} vertices fitted on '{name}')"
        if verbose:
            print(msg)
        return LearnReport(path, True, key, time.perf_counter() - t0, msg, man)

    from qnn.infer import QNN
    from springs.fit import LMSettings, robust_fit
    if model is None:
        from tetmesh.build import scene_model
        model = scene_model(scene, out, verbose=False)
    m = motion_data(dyn, name)
    q = QNN.load(qnn_dir(scene.name, out) / "qnn.pt")
    x_net = qnn_positions(q, model, m)
    dt = 1.0 / m.fps
    r = robust_fit(x_net, m.x_D, dt, drop=settings.drop, settings=LMSettings(max_iter=settings.max_iter),
                   x0=m.x_D[0], v0=np.zeros_like(m.x_D[0]))
    p = r.refit.params
    atomic_savez(path, ks=p.ks, kd=p.kd, key=np.array(key), motion=np.array(name))
    info = {"key": key, "motion": name, "n": int(len(p.ks)), "frames": int(len(m.t)), "dt": dt,
            "loss_first": float(r.first.loss), "loss_refit": float(r.refit.loss),
            "iterations": int(r.first.iterations + r.refit.iterations), "converged": bool(r.refit.converged),
            "dropped_frames": int((~r.kept).sum()), "fit_seconds": float(r.first.seconds + r.refit.seconds),
            "ks_median": float(np.median(p.ks)), "kd_median": float(np.median(p.kd))}
    manifest.write_json(mpath, info)
    msg = (f"[springs] {scene.name}: fitted {info['n']} vertices on '{name}' ({info['frames']} frames) "
           f"in {info['fit_seconds']:.1f} s -> {path}")
    if verbose:
        print(msg)
    return LearnReport(path, False, key, time.perf_counter() - t0, msg, info)


def load_springs(path: Path):
    """``springs.fit.SpringParams`` from ``OUT/<scene>/springs.npz``."""
    from springs.fit import SpringParams
    return SpringParams.load(path)
