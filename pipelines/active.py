"""Active pose selection: solve next the candidate poses an ensemble of QNNs disputes most.

With ``[poses] select = "active"`` the dataset stage (``pipelines.stages.quasistatic``) solves
as many poses as ``"order"`` would (``random`` plus the motion frames), chosen from a larger
pool (``candidates`` times ``random`` seeded draws, then the motion frames):

1. the first waves are those of ``pipelines.warmstart.plan`` over the poses ``"order"`` would
   solve, until ``ACTIVE_FROM`` are chosen (the continuation path from rest and the first
   inside-out waves: too few samples to train a network on before);
2. every later wave (sizes as ``warmstart.waves``) is the ``most_disputed`` remaining
   candidates of an ensemble (``Ensemble``) trained on exactly the solved samples of the waves
   before it, in key order; its poses are then solved from predicted warm starts as before.

The criterion (``disagreement``): for each candidate, the mean over the surface vertices of the
norm of the per-vertex standard deviation of the members' predicted local displacements (m).
Where the members agree the data already pins the map down; where they disagree (a sharp
feature, a sparsely sampled corner of joint space) a solve teaches the most.

Determinism: the ensemble is trained in the client process on one torch thread (restored
after), each member seeded, on the history in key order; a wave's choice is a function of its
``selection_key`` (the settings, the pool, the poses chosen so far, the keys of the history)
and is kept under that key (``SelectionStore``), so a resumed run, or one on any number of
workers, solves the same poses; the chosen samples' keys name that selection key.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

# solved poses before the first active wave: the 8 continuation poses and two inside-out waves
ACTIVE_FROM = 24
# networks in the ensemble (bench/qnn_data.py's offline selection uses as many)
ENSEMBLE_MEMBERS = 3


def _stage_pca() -> dict:
    from pipelines.learn.qnn_stage import QNNSettings
    return dict(QNNSettings().pca)


def _stage_train() -> dict:
    from pipelines.learn.qnn_stage import QNNSettings
    return dict(QNNSettings().train)


@dataclass(frozen=True)
class Ensemble:
    """The networks whose disagreement chooses the poses: ``members`` PCA+MLP decoders of the
    QNN stage (``pca``, ``train``: ``qnn.config`` dicts; ``components = 0`` means
    ``min(32, train poses // 3)``), member m seeded ``train["seed"] + m`` and validated on the
    history poses at positions p % ``folds`` == m (key order), trained on the rest; the Sobolev
    term applies where the history carries its sensitivity."""
    members: int = ENSEMBLE_MEMBERS
    folds: int = 5
    pca: dict = field(default_factory=_stage_pca)
    train: dict = field(default_factory=_stage_train)

    def digest(self) -> str:
        """Hash of the settings (part of every selection key)."""
        return hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()[:16]


def disagreement(predictions: np.ndarray) -> np.ndarray:
    """(C,) float64 spread of an ensemble's predictions ``(E, C, n, 3)``: per candidate, the mean
    over the n vertices of the norm of the per-vertex standard deviation over the E members
    (population std, in the predictions' unit)."""
    p = np.asarray(predictions, np.float64)
    return np.linalg.norm(p.std(axis=0), axis=-1).mean(axis=-1)


def most_disputed(predictions: np.ndarray, k: int) -> np.ndarray:
    """(min(k, C),) indices of the candidates with the largest ``disagreement``, largest first;
    ties by index."""
    return np.argsort(-disagreement(predictions), kind="stable")[:k].astype(np.int64)


@contextlib.contextmanager
def one_torch_thread():
    """Torch, BLAS and numba on one thread (``cluster.one_thread``) and a private torch RNG
    state inside, the caller's restored after: the client's core count never changes a sum."""
    import torch

    from pipelines.cluster import one_thread
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with one_thread(), torch.random.fork_rng(devices=[]):
            yield
    finally:
        torch.set_num_threads(n)


def ensemble_predictions(hist_thetas: np.ndarray, hist_D: np.ndarray, hist_gradients: list,
                         candidates: np.ndarray, bones, joints, settings: Ensemble) -> np.ndarray:
    """(E, C, n, 3) float64 local displacements of the ``candidates (C, b, 3)`` predicted by
    each member trained on the history ``hist_thetas (h, b, 3)``, ``hist_D (h, n, 3)`` (surface
    local displacements), ``hist_gradients`` (h items: None or (J (k, n, 3), columns (k,))), in
    key order. ``bones``: the rig's names, ``joints``: the scene's ``[poses] joints``."""
    from qnn.config import PCAMLPConfig, TrainConfig
    from qnn.skin import rotation_features
    from qnn.train import Split, predict, train
    h = len(hist_thetas)
    data = _history_data(hist_thetas, hist_D, hist_gradients, bones, joints)
    pos = np.arange(h)
    preds = []
    with one_torch_thread():
        for m in range(settings.members):
            val = pos[pos % settings.folds == m % settings.folds]
            tr = np.setdiff1d(pos, val)
            comp = settings.pca.get("components", 0) or min(32, max(1, len(tr) // 3))
            cfg = PCAMLPConfig.from_dict(dict(settings.pca, components=int(comp)))
            tc = dict(settings.train, seed=int(settings.train.get("seed", 0)) + m, threads=1, progress=False,
                      max_seconds=0.0)
            if data.dd_local is None:
                tc["sobolev_weight"] = 0.0
            r = train(data, "pca", cfg, TrainConfig.from_dict(tc), Split(tr, val, val))
            preds.append(predict(r.model, rotation_features(candidates, r.joint_index)))
    return np.stack(preds)


def _history_data(thetas, D, gradients, bones, joints):
    """The history as a ``qnn.data.QuasistaticData`` the trainer reads (no surface, no frames)."""
    from qnn.data import QuasistaticData
    h, n = len(thetas), np.asarray(D).shape[1]
    zeros = np.zeros((h, n, 3), np.float32)
    has = np.array([g is not None for g in gradients], bool)
    dd = cols = None
    if has.any():
        cols = np.asarray(next(g for g in gradients if g is not None)[1], np.int64)
        has &= np.array([g is not None and np.array_equal(g[1], cols) for g in gradients], bool)
        dd = np.zeros((h, len(cols), n, 3), np.float32)
        for p in np.flatnonzero(has):
            dd[p] = np.asarray(gradients[p][0], np.float32)[:, :n]
    empty = np.zeros((0, 3), np.int64)
    return QuasistaticData("history", "", tuple(bones), tuple(joints), "", "", np.asarray(thetas, np.float64),
                           zeros, zeros, np.asarray(D, np.float32), np.arange(h, dtype=np.int64),
                           np.zeros((0, 2)), empty, empty, np.full(n, -1, np.int64),
                           dd_local=dd, sens_columns=cols, has_sens=has if dd is not None else None)


def selection_key(settings: Ensemble, pool: np.ndarray, chosen, history_keys, k: int) -> str:
    """What decides one active wave: the ensemble settings, this module's code, the candidate
    pool ``(C, b, 3)``, the pool indices chosen before (in order), the set of history sample
    keys the ensemble trains on, and the wave size ``k``."""
    from pipelines import manifest
    from pipelines.warmstart import history_digest
    h = hashlib.sha256()
    for part in (settings.digest(), manifest.source_digest(Path(__file__)), ",".join(map(str, chosen)),
                 history_digest(history_keys), str(int(k))):
        h.update(str(part).encode())
        h.update(b"\0")
    h.update(np.ascontiguousarray(pool, np.float64).tobytes())
    return h.hexdigest()[:24]


@dataclass(frozen=True)
class Selection:
    """One active wave: ``chosen`` (k,) pool indices, most disputed first, their
    ``disagreement`` (k,) float64 (m), and the ``seconds`` the ensemble took (a timing)."""
    chosen: np.ndarray
    disagreement: np.ndarray
    seconds: float


def choose(pool: np.ndarray, chosen, hist_thetas, hist_D, hist_gradients, k: int, bones, joints,
           settings: Ensemble) -> Selection:
    """The ``k`` most disputed pool poses not yet ``chosen`` (pool indices), from an ensemble
    trained on the history (``ensemble_predictions``)."""
    t0 = time.perf_counter()
    rest = np.setdiff1d(np.arange(len(pool)), np.asarray(list(chosen), np.int64))
    if k <= 0 or not len(rest):
        return Selection(np.zeros(0, np.int64), np.zeros(0), 0.0)
    preds = ensemble_predictions(hist_thetas, hist_D, hist_gradients, pool[rest], bones, joints, settings)
    top = most_disputed(preds, k)
    return Selection(rest[top], disagreement(preds)[top], time.perf_counter() - t0)


class SelectionStore:
    """Active waves under their ``selection_key``: ``root/<key>.json``, written atomically; one
    that does not read back is chosen again (the same key chooses the same poses)."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def load(self, key: str) -> Selection | None:
        try:
            d = json.loads((self.root / f"{key}.json").read_text())
            if d["key"] != key:
                return None
            return Selection(np.asarray(d["chosen"], np.int64), np.asarray(d["disagreement"], np.float64),
                             float(d["seconds"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def save(self, key: str, s: Selection) -> None:
        from tetmesh.io import atomic_write_text
        self.root.mkdir(parents=True, exist_ok=True)
        # repr of a Python float round-trips exactly: a reloaded selection equals the fresh one
        atomic_write_text(self.root / f"{key}.json", json.dumps(
            {"key": key, "chosen": [int(i) for i in s.chosen], "disagreement": [float(x) for x in s.disagreement],
             "seconds": float(s.seconds)}))
