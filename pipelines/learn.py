"""The two learning stages of the main job, cached by content key.

- ``train_qnn``: both QNN decoders (PCA + MLP and the pixel CNN, paper §3.2)
  trained on ``OUT/<scene>/quasistatic.h5``; the one with the lower
  validation error (mm, world frame) is the bundle used downstream,
  ``OUT/<scene>/qnn/qnn.pt``.
- ``fit_springs``: per surface vertex ``ks, kd`` (paper §6) fitted with the
  robust Levenberg-Marquardt fit on the scene's TRAIN motion: target
  ``x_net(θ_n)`` of the chosen QNN through the motion's poses, ground truth
  the backward-Euler ``x_D``, ``dt = 1/fps``; written to ``OUT/<scene>/springs.npz``.

Each stage writes a manifest (``qnn/manifest.json``, ``springs.json``) with the
content key of its inputs: the upstream file's ``scene_hash``, the settings
and this module's code version. A call whose key matches the manifest (and
whose outputs exist) returns at once with ``reused=True`` and trains nothing.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipelines import manifest
from pipelines.store import atomic_savez, atomic_write_text

#: bumped when what the stages compute changes (invalidates every cache)
LEARN_VERSION = "fleshforge-learn/1"


@dataclass(frozen=True)
class QNNSettings:
    """What ``train_qnn`` trains.

    pca, cnn : model config dicts (``qnn.config.PCAMLPConfig`` / ``CNNConfig``);
        ``components = 0`` means ``min(32, train poses // 3)``.
    train : ``qnn.config.TrainConfig`` dict shared by both kinds; stopped by epochs and
        patience only (no wall-clock budget: the same data trains the same network on any
        machine load; torch uses every core of the process).
    kinds : the decoders to train ('pca', 'cnn').
    """
    pca: dict = field(default_factory=lambda: {"components": 0, "hidden": [256, 256]})
    cnn: dict = field(default_factory=lambda: {"base_resolution": 8, "base_channels": 32, "hidden": 128})
    train: dict = field(default_factory=lambda: {"max_epochs": 400, "patience": 40, "max_seconds": 0.0,
                                                 "progress": False, "seed": 0})
    kinds: tuple = ("pca", "cnn")


@dataclass(frozen=True)
class SpringSettings:
    """Robust LM fit settings (``springs.fit.robust_fit``): ``drop`` worst frames, ``max_iter``."""
    drop: float = 0.1
    max_iter: int = 100


@dataclass(frozen=True)
class LearnReport:
    """What a learning stage did.

    path : the output used downstream; reused : nothing was (re)computed;
    key : content key of the inputs; info : the manifest (metrics, seconds, ...).
    """
    path: Path
    reused: bool
    key: str
    seconds: float
    message: str
    info: dict


def _read_json(p: Path) -> dict | None:
    try:
        return json.loads(Path(p).read_text())
    except (OSError, ValueError):
        return None


def _write_json(p: Path, d: dict) -> None:
    atomic_write_text(p, json.dumps(d, indent=1, sort_keys=True, default=float))


def _scene_hash(path: Path) -> str:
    from pipelines.store import h5_attr
    if not Path(path).exists():
        raise FileNotFoundError(f"{path} does not exist: run the stage that writes it first "
                                f"(python3 -m pipelines dataset/dynamics --scene ...)")
    h = h5_attr(path, "scene_hash")
    if h is None:
        raise ValueError(f"{path} has no scene_hash attribute; regenerate it with the pipeline")
    h = str(h.decode() if isinstance(h, bytes) else h)
    if h.startswith("incomplete:"):
        raise ValueError(f"{path} is incomplete ({h[:24]}...): rerun its stage to finish it")
    return h


def surface_transforms(model):
    """theta (P, b, 3) -> (P, n, 3, 4) blended skinning transforms of the n surface nodes."""
    n = model.mesh.n_surface
    return lambda theta: model.skin_transforms(theta)[:, :n]


# --- QNN -------------------------------------------------------------------

def qnn_dir(scene_name: str, out: Path) -> Path:
    return Path(out) / scene_name / "qnn"


def train_qnn(scene, out: Path, model=None, settings: QNNSettings = QNNSettings(),
              verbose: bool = True) -> LearnReport:
    """Train both QNN kinds on the scene's quasistatic dataset; keep the better.

    Parameters
    ----------
    scene : tetmesh.scene.Scene
    out : output root (reads ``OUT/<scene>/quasistatic.h5``).
    model : the scene's ``SceneModel`` (for the skinning frames of the
        validation error); default ``tetmesh.build.scene_model``.
    settings : QNNSettings.

    Returns
    -------
    LearnReport with ``path = OUT/<scene>/qnn/qnn.pt`` (the chosen bundle) and
    ``info['kind']``, ``info['models'][kind]`` = {val_mm, test_mm, lbs_test_mm,
    seconds, epochs, path}.
    """
    t0 = time.perf_counter()
    from qnn.config import CODE_VERSION
    src = Path(out) / scene.name / "quasistatic.h5"
    d = qnn_dir(scene.name, out)
    key = manifest.key(LEARN_VERSION, CODE_VERSION, _scene_hash(src), asdict(settings))
    man = _read_json(d / "manifest.json")
    if man and man.get("key") == key and (d / "qnn.pt").exists() and all(
            (d / f"{k}.pt").exists() for k in settings.kinds):
        msg = f"[qnn] {scene.name}: reused ({man['kind']} bundle, val {man['models'][man['kind']]['val_mm']:.3f} mm)"
        if verbose:
            print(msg)
        return LearnReport(d / "qnn.pt", True, key, time.perf_counter() - t0, msg, man)

    from qnn.config import CNNConfig, PCAMLPConfig, TrainConfig
    from qnn.data import load_quasistatic
    from qnn.infer import QNN
    from qnn.train import evaluate, loss_curve_png, pose_split, train
    if model is None:
        from tetmesh.build import scene_model
        model = scene_model(scene, out, verbose=False)
    data = load_quasistatic(src)
    if data.n_poses < 10:
        raise ValueError(f"{src} has {data.n_poses} converged poses; the QNN needs >= 10: "
                         f"raise [poses] random in the scene")
    tcfg = TrainConfig.from_dict(dict(settings.train))
    split = pose_split(data.n_poses, tcfg.fractions, tcfg.seed)
    pca = dict(settings.pca)
    if not pca.get("components"):
        pca["components"] = int(max(1, min(32, len(split.train) // 3)))
    cfgs = {"pca": PCAMLPConfig.from_dict(pca), "cnn": CNNConfig.from_dict(dict(settings.cnn))}
    tf = surface_transforms(model)
    d.mkdir(parents=True, exist_ok=True)
    models = {}
    for kind in settings.kinds:
        t1 = time.perf_counter()
        r = train(data, kind, cfgs[kind], tcfg, split)
        val = evaluate(r.model, data, r.joint_index, split.val, transforms=tf)
        test = evaluate(r.model, data, r.joint_index, split.test, transforms=tf)
        q = QNN.from_training(r, data, metrics={"val_mm": val.qnn.mean_mm, "test_mm": test.qnn.mean_mm})
        q.save(d / f"{kind}.pt")
        loss_curve_png(r.history, d / f"loss_{kind}.png", title=f"{scene.name}: QNN {kind} training")
        models[kind] = {"val_mm": val.qnn.mean_mm, "test_mm": test.qnn.mean_mm, "lbs_val_mm": val.lbs.mean_mm,
                        "lbs_test_mm": test.lbs.mean_mm, "seconds": time.perf_counter() - t1,
                        "epochs": len(r.history["val"]), "best_epoch": r.best_epoch,
                        "config": cfgs[kind].to_dict(), "path": str(d / f"{kind}.pt")}
        if verbose:
            print(f"[qnn] {scene.name}: {kind} val {val.qnn.mean_mm:.3f} mm (skinning {val.lbs.mean_mm:.3f} mm), "
                  f"{models[kind]['epochs']} epochs, {models[kind]['seconds']:.0f} s")
    best = min(models, key=lambda k: models[k]["val_mm"])
    (d / "qnn.pt").write_bytes((d / f"{best}.pt").read_bytes())
    info = {"key": key, "kind": best, "models": models, "poses": int(data.n_poses),
            "split": {"train": len(split.train), "val": len(split.val), "test": len(split.test)},
            "dataset": str(src), "seconds": time.perf_counter() - t0}
    _write_json(d / "manifest.json", info)
    msg = (f"[qnn] {scene.name}: trained {', '.join(models)}; using {best} "
           f"(val {models[best]['val_mm']:.3f} mm) -> {d / 'qnn.pt'}")
    if verbose:
        print(msg)
    return LearnReport(d / "qnn.pt", False, key, time.perf_counter() - t0, msg, info)


# --- springs ---------------------------------------------------------------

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
    qman = _read_json(qnn_dir(scene.name, out) / "manifest.json")
    if not qman:
        raise FileNotFoundError(f"no QNN manifest in {qnn_dir(scene.name, out)}: run train_qnn first")
    key = manifest.key(LEARN_VERSION, _scene_hash(dyn), qman["key"], name, asdict(settings))
    path, mpath = d / "springs.npz", d / "springs.json"
    man = _read_json(mpath)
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
    _write_json(mpath, info)
    msg = (f"[springs] {scene.name}: fitted {info['n']} vertices on '{name}' ({info['frames']} frames) "
           f"in {info['fit_seconds']:.1f} s -> {path}")
    if verbose:
        print(msg)
    return LearnReport(path, False, key, time.perf_counter() - t0, msg, info)


def load_springs(path: Path):
    """``springs.fit.SpringParams`` from ``OUT/<scene>/springs.npz``."""
    from springs.fit import SpringParams
    return SpringParams.load(path)


# --- train / test motions --------------------------------------------------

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
