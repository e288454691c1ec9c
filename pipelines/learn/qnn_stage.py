"""The QNN stage: both decoders trained on ``quasistatic.h5``, the better one kept, cached by key."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from pipelines import manifest


@dataclass(frozen=True)
class QNNSettings:
    """What ``train_qnn`` trains.

    pca, cnn : model config dicts (``qnn.config.PCAMLPConfig`` / ``CNNConfig``);
        ``components = 0`` means ``qnn.models.default_components`` (the PCA basis takes the
        derivatives under the Sobolev term).
    train : ``qnn.config.TrainConfig`` dict shared by both kinds; stopped by epochs and
        patience only (no wall-clock budget: the same data trains the same network on any
        machine load; torch uses every core of the process). The Sobolev settings are spelled
        out so the cache key changes with their defaults; ``sobolev_weight`` applies where the
        dataset carries its sensitivity (``dd_local``), else the values alone are fitted, saying so.
    kinds : the decoders to train ('pca', 'cnn').
    sobolev_kinds : the decoders trained with the derivative term; the CNN's read-back makes a
        Sobolev step several times a values-only one, for less gain, so by default it fits values.
    """
    pca: dict = field(default_factory=lambda: {"components": 0, "hidden": [256, 256]})
    cnn: dict = field(default_factory=lambda: {"base_resolution": 8, "base_channels": 32, "hidden": 128})
    train: dict = field(default_factory=lambda: {"max_epochs": 400, "patience": 40, "max_seconds": 0.0,
                                                 "progress": False, "seed": 0,
                                                 "sobolev_weight": 1.0, "sobolev_directions": 2})
    kinds: tuple = ("pca", "cnn")
    sobolev_kinds: tuple = ("pca",)

    @classmethod
    def for_scene(cls, scene) -> "QNNSettings":
        """The defaults with the decoders the scene's ``[qnn] kinds`` names."""
        return cls(kinds=tuple(scene.qnn.kinds))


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


def surface_transforms(model):
    """theta (P, b, 3) -> (P, n, 3, 4) blended skinning transforms of the n surface nodes."""
    n = model.mesh.n_surface
    return lambda theta: model.skin_transforms(theta)[:, :n]


def qnn_code() -> list[str]:
    """Digests of the ``qnn`` package's modules: what a network trained from a dataset depends on
    besides the data and the settings (a cache key of anything trained with it carries them)."""
    return [manifest.source_digest(f) for f in sorted((Path(__file__).parents[2] / "qnn").glob("*.py"))]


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
    # the training code is in the key: a changed basis or loss trains again instead of reusing
    key = manifest.key(manifest.LEARN_VERSION, CODE_VERSION, manifest.scene_hash(src), asdict(settings),
                       qnn_code() + [manifest.source_digest(Path(__file__))])
    man = manifest.read_json(d / "manifest.json")
    if man and man.get("key") == key and (d / "qnn.pt").exists() and all(
            (d / f"{k}.pt").exists() for k in settings.kinds):
        msg = f"[qnn] {scene.name}: reused ({man['kind']} bundle, val {man['models'][man['kind']]['val_mm']:.3f} mm)"
        if verbose:
            print(msg)
        return LearnReport(d / "qnn.pt", True, key, time.perf_counter() - t0, msg, man)

    from qnn.config import CNNConfig, PCAMLPConfig, TrainConfig
    from qnn.data import load_quasistatic
    from qnn.infer import QNN
    from qnn.models import default_components
    from qnn.train import evaluate, loss_curve_png, pose_split, train
    if model is None:
        from tetmesh.build import scene_model
        model = scene_model(scene, out, verbose=False)
    data = load_quasistatic(src)
    if data.n_poses < 10:
        raise ValueError(f"{src} has {data.n_poses} converged poses; the QNN needs >= 10: "
                         f"raise [poses] random in the scene")
    tcfg = TrainConfig.from_dict(dict(settings.train))
    note = ""
    if tcfg.sobolev_weight > 0 and not data.has_sensitivity:
        tcfg = replace(tcfg, sobolev_weight=0.0)
        note = (f" (no sensitivity dd_local in {src.name}: values only; rerun `fleshforge dataset --scene "
                f"{scene.name}` to publish it)")
        if verbose:
            print(f"[qnn] {scene.name}:{note}")
    split = pose_split(data.n_poses, tcfg.fractions, tcfg.seed)
    pca = dict(settings.pca)
    if not pca.get("components"):          # under the Sobolev term the basis takes the derivatives
        tangents = data.dd_local.shape[1] if tcfg.sobolev_weight > 0 and "pca" in settings.sobolev_kinds else 0
        pca["components"] = default_components(len(split.train), tangents)
    cfgs = {"pca": PCAMLPConfig.from_dict(pca), "cnn": CNNConfig.from_dict(dict(settings.cnn))}
    tf = surface_transforms(model)
    d.mkdir(parents=True, exist_ok=True)
    models = {}
    for kind in settings.kinds:
        t1 = time.perf_counter()
        kcfg = tcfg if kind in settings.sobolev_kinds else replace(tcfg, sobolev_weight=0.0)
        r = train(data, kind, cfgs[kind], kcfg, split)
        val = evaluate(r.model, data, r.joint_index, split.val, transforms=tf)
        test = evaluate(r.model, data, r.joint_index, split.test, transforms=tf)
        q = QNN.from_training(r, data, metrics={"val_mm": val.qnn.mean_mm, "test_mm": test.qnn.mean_mm})
        q.save(d / f"{kind}.pt")
        loss_curve_png(r.history, d / f"loss_{kind}.png", title=f"{scene.name}: QNN {kind} training")
        models[kind] = {"val_mm": val.qnn.mean_mm, "test_mm": test.qnn.mean_mm, "lbs_val_mm": val.lbs.mean_mm,
                        "lbs_test_mm": test.lbs.mean_mm, "seconds": time.perf_counter() - t1,
                        "epochs": len(r.history["val"]), "best_epoch": r.best_epoch,
                        "sobolev_weight": kcfg.sobolev_weight,
                        "config": cfgs[kind].to_dict(), "path": str(d / f"{kind}.pt")}
        if verbose:
            print(f"[qnn] {scene.name}: {kind} val {val.qnn.mean_mm:.3f} mm (skinning {val.lbs.mean_mm:.3f} mm), "
                  f"{models[kind]['epochs']} epochs, {models[kind]['seconds']:.0f} s")
    best = min(models, key=lambda k: models[k]["val_mm"])
    (d / "qnn.pt").write_bytes((d / f"{best}.pt").read_bytes())
    info = {"key": key, "kind": best, "models": models, "poses": int(data.n_poses),
            "split": {"train": len(split.train), "val": len(split.val), "test": len(split.test)},
            "dataset": str(src), "sobolev_weight": tcfg.sobolev_weight, "seconds": time.perf_counter() - t0}
    manifest.write_json(d / "manifest.json", info)
    msg = (f"[qnn] {scene.name}: trained {', '.join(models)}; using {best} "
           f"(val {models[best]['val_mm']:.3f} mm) -> {d / 'qnn.pt'}{note}")
    if verbose:
        print(msg)
    return LearnReport(d / "qnn.pt", False, key, time.perf_counter() - t0, msg, info)
