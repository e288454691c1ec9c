"""Active pose selection: solve next where a small ensemble of QNNs disagrees most.

An ensemble of ``members`` PCA+MLP decoders is trained on the poses solved so far, each with
its own seed (initial weights, batch order and the poses it holds out for early stopping);
where they agree, another solve adds little, and where they spread apart, the data does not
pin the network down. ``disagreement`` is that spread per candidate pose and
``most_disputed`` takes the largest. Everything runs on one torch thread from fixed seeds, so
the same solved poses select the same next ones on any machine load.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from .config import PCAMLPConfig, TrainConfig
from .data import QuasistaticData
from .models import default_components
from .skin import rotation_features
from .train import holdout_split, predict, train as fit

#: decoders per ensemble: three seeds is the smallest spread that does not vanish with two
#: nets that happen to agree
MEMBERS = 3
#: fraction of the solved poses each member holds out (its own) to stop its training early
HOLD_OUT = 0.15


def member_splits(n: int, members: int, seed: int = 0):
    """``members`` (train, val) index pairs over n poses: each holds out its own seeded
    ``HOLD_OUT`` share (at least one pose) for early stopping and trains on the rest."""
    n_val = max(1, int(round(HOLD_OUT * n)))
    return [holdout_split(n, n_val, seed + e) for e in range(members)]


def member_prediction(data: QuasistaticData, candidates: np.ndarray, pca: dict, train: TrainConfig,
                      members: int = MEMBERS, seed: int = 0, member: int = 0) -> np.ndarray:
    """(C, n, 3) local displacements member ``member`` of the ensemble predicts at
    ``candidates (C, b, 3)``: trained with seed ``seed + member`` on its ``member_splits`` part,
    on one torch thread (the same bits in any process).

    pca : ``PCAMLPConfig`` dict (``components`` 0: ``default_components`` of the member's
        training poses); train : the members' ``TrainConfig``; its ``sobolev_weight`` applies
        where ``data`` carries sensitivities, else the values alone are fitted.
    """
    if data.n_poses < 3:
        raise ValueError(f"an ensemble needs at least 3 solved poses, got {data.n_poses}")
    w = train.sobolev_weight if data.has_sensitivity else 0.0
    split = member_splits(data.n_poses, members, seed)[member]
    cfg = dict(pca)
    if not cfg.get("components"):
        cfg["components"] = default_components(len(split.train), data.dd_local.shape[1] if w > 0 else 0)
    threads = torch.get_num_threads()
    try:
        r = fit(data, "pca", PCAMLPConfig.from_dict(cfg),
                replace(train, seed=seed + member, threads=1, progress=False, sobolev_weight=w), split)
    finally:
        torch.set_num_threads(threads)
    return predict(r.model, rotation_features(np.asarray(candidates, np.float64), r.joint_index))


def ensemble_predictions(data: QuasistaticData, candidates: np.ndarray, pca: dict, train: TrainConfig,
                         members: int = MEMBERS, seed: int = 0) -> np.ndarray:
    """(members, C, n, 3): every ``member_prediction``, one after another."""
    return np.stack([member_prediction(data, candidates, pca, train, members, seed, e) for e in range(members)])


def spread(predictions: np.ndarray) -> np.ndarray:
    """(C,) disagreement of ensemble predictions (E, C, n, 3): the mean over vertices of the
    norm of the per-vertex standard deviation across members (the displacement's units)."""
    return np.linalg.norm(np.asarray(predictions, np.float64).std(axis=0), axis=-1).mean(axis=-1)


def most_disputed(disagreement: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k largest ``disagreement`` values, largest first; ties by index."""
    return np.argsort(-np.asarray(disagreement, np.float64), kind="stable")[:max(0, int(k))]


def disagreement(data: QuasistaticData, candidates: np.ndarray, pca: dict, train: TrainConfig,
                 members: int = MEMBERS, seed: int = 0) -> np.ndarray:
    """(C,) ``spread`` of the ensemble trained on ``data`` at ``candidates (C, b, 3)``."""
    return spread(ensemble_predictions(data, candidates, pca, train, members, seed))
