"""Training and evaluation of the quasistatic network (paper §3.2, NOTES §3).

Poses are split 80/10/10 (seeded) into train / validation / test; Adam at
lr 1e-3 minimises the L2 loss of normalised local displacements on the
vertices; training stops early when the validation loss has not improved for
``patience`` epochs and the best validation state is kept. Evaluation runs
under ``no_grad`` on held-out poses, in millimetres of world-space vertex error.
"""
from __future__ import annotations

import copy
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from .config import CNNConfig, PCAMLPConfig, TrainConfig
from .data import DatasetError, QuasistaticData
from .models import QNNModel, build_model, pca_basis
from .skin import local_frames, rotation_features, world_displacements
from .sobolev import (coefficient_targets, directions, sobolev_loss, sobolev_loss_coefficients, sobolev_targets,
                      tangent_samples)
from .uvmap import uv_samples


@dataclass(frozen=True)
class Split:
    """Pose indices: train, val, test (disjoint, (m,) int64 each)."""
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray


def holdout_split(n: int, n_val: int, seed: int) -> Split:
    """Positions 0..n-1 split by a seeded permutation: its first ``n_val`` validate, the rest
    train (sorted each; no test part). The one rule of the ensemble's and the bench's splits."""
    perm = np.random.default_rng(seed).permutation(n)
    return Split(np.sort(perm[n_val:]), np.sort(perm[:n_val]), np.zeros(0, np.int64))


def pose_split(P: int, fractions=(0.8, 0.1, 0.1), seed: int = 0) -> Split:
    """Random split of P poses by the given fractions (each part non-empty)."""
    if P < 3:
        raise DatasetError(f"need at least 3 poses to split train/val/test, got {P}; generate more poses")
    perm = np.random.default_rng(seed).permutation(P)
    n_val = max(1, int(round(fractions[1] * P)))
    n_test = max(1, int(round(fractions[2] * P)))
    n_train = P - n_val - n_test
    if n_train < 2:
        raise DatasetError(f"{P} poses leave {n_train} for training; generate more poses")
    return Split(np.sort(perm[:n_train]), np.sort(perm[n_train:n_train + n_val]), np.sort(perm[n_train + n_val:]))


def joint_selection(bones, requested=(), dataset_joints=()) -> tuple:
    """Joints feeding the network: ``requested``, else the dataset's, else all bones.

    Returns (names tuple, (J,) int64 indices into ``bones``).
    """
    names = tuple(requested) or tuple(dataset_joints) or tuple(bones)
    missing = [j for j in names if j not in bones]
    if missing:
        raise DatasetError(f"joints {missing} are not bones of the rig ({len(bones)} bones, e.g. "
                           f"{list(bones)[:5]}); fix the joint list of the config")
    return names, np.array([list(bones).index(j) for j in names], np.int64)


@dataclass(frozen=True, eq=False)
class TrainResult:
    """A trained model and how it got there.

    history : {'train': [...], 'val': [...]} mean normalised L2 loss per epoch (values only),
        plus 'sobolev': [...] the derivative term per epoch when ``sobolev_weight > 0``
    """
    model: QNNModel
    kind: str
    model_config: CNNConfig | PCAMLPConfig
    train_config: TrainConfig
    joints: tuple
    joint_index: np.ndarray
    split: Split
    history: dict
    best_epoch: int
    seconds: float
    pca_explained: float | None = None


def _set_threads(n: int) -> None:
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def _batches(N: int, size: int, gen: torch.Generator):
    perm = torch.randperm(N, generator=gen)
    for s in range(0, N, size):
        b = perm[s:s + size]
        if len(b) >= 2:  # BatchNorm needs two samples
            yield b


def train(data: QuasistaticData, kind: str, model_config, train_config: TrainConfig = TrainConfig(),
          split: Split | None = None) -> TrainResult:
    """Fit a model of ``kind`` ('cnn' | 'pca') to ``data``.

    The features are ``rotation_features(theta, joint_index)`` (P, J*9); the
    targets d_local (P, n, 3) normalised by their per-channel train mean/std. With
    ``sobolev_weight > 0`` the loss adds that times the derivative mismatch (``qnn.sobolev``;
    the dataset must carry ``dd_local``).
    """
    cfg = train_config
    _set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    split = split or pose_split(data.n_poses, cfg.fractions, cfg.seed)
    joints, jidx = joint_selection(data.bones, cfg.joints, data.joints)
    X = torch.as_tensor(rotation_features(data.theta, jidx))
    d = data.d_local.astype(np.float64)
    mean = d[split.train].mean((0, 1))
    std = np.maximum(d[split.train].std((0, 1)), 1e-9)
    Y = torch.as_tensor(((d - mean) / std).astype(np.float32))
    sob = sobolev_targets(data, jidx, std) if cfg.sobolev_weight > 0 else None
    explained, pca = None, None
    if kind == "pca":
        pca = pca_basis(Y[split.train].numpy(), model_config.components,
                        None if sob is None else tangent_samples(data, sob, split.train))
        explained = pca["explained"]
    points = uv_samples(data.F, data.face_uv, data.uv, data.n_vertices) if kind == "cnn" else None
    model = build_model(kind, X.shape[1], model_config, points=points, n=data.n_vertices,
                        mean=mean, std=std, pca=pca)
    # a PCA decoder fits the derivatives in its coefficient space: the same loss, c numbers a direction
    coef = coefficient_targets(sob, model.decoder.basis) if sob is not None and kind == "pca" else None
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    gen_dir = torch.Generator().manual_seed(cfg.seed + 1)     # the batch order does not depend on it
    tr, va = torch.as_tensor(split.train), torch.as_tensor(split.val)
    history = {"train": [], "val": []} | ({"sobolev": []} if sob is not None else {})
    best, best_state, best_epoch, stale = np.inf, None, 0, 0
    t0 = time.perf_counter()
    # a bar on a terminal only: in a log every update would be a line
    bar = tqdm(range(cfg.max_epochs), desc=f"qnn[{kind}]", disable=not (cfg.progress and sys.stderr.isatty()),
               leave=False)
    for epoch in bar:
        model.train()
        tot, cnt, tot_s = 0.0, 0, 0.0
        for b in _batches(len(tr), cfg.batch_size, gen):
            idx = tr[b]
            value = torch.mean((model.normalised(X[idx]) - Y[idx]) ** 2)
            loss = value
            if sob is not None:
                s = idx[torch.as_tensor(sob.has[idx.numpy()])]
                if len(s):
                    V = directions(len(s), sob.dX.shape[1], cfg.sobolev_directions, gen_dir)
                    term = (sobolev_loss(model, X[s], sob.dX[s], sob.dY[s], V) if coef is None else
                            sobolev_loss_coefficients(model, X[s], coef.dX[s], coef.dC[s], coef.perp[s], coef.size, V))
                    loss = value + cfg.sobolev_weight * term
                    tot_s += float(term.detach()) * len(idx)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot, cnt = tot + float(value.detach()) * len(idx), cnt + len(idx)
        val = normalised_loss(model, X[va], Y[va])
        if not np.isfinite(val):
            raise FloatingPointError(f"{kind} training diverged at epoch {epoch} (validation loss {val}); "
                                     f"lower TrainConfig.lr (now {cfg.lr:g})")
        history["train"].append(tot / max(cnt, 1))
        history["val"].append(val)
        if sob is not None:
            history["sobolev"].append(tot_s / max(cnt, 1))
        bar.set_postfix(train=f"{history['train'][-1]:.3g}", val=f"{val:.3g}")
        if val < best:
            best, best_epoch, stale = val, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            stale += 1
        if stale >= cfg.patience or (cfg.max_seconds and time.perf_counter() - t0 > cfg.max_seconds):
            break
    model.load_state_dict(best_state)
    model.eval()
    return TrainResult(model, kind, model_config, cfg, joints, jidx, split, history, best_epoch,
                       time.perf_counter() - t0, explained)


def normalised_loss(model: QNNModel, X: torch.Tensor, Y: torch.Tensor, batch: int = 256) -> float:
    """Mean L2 loss of normalised displacements, eval mode, no grad."""
    model.eval()
    with torch.no_grad():
        s = sum(float(torch.sum((model.normalised(X[i:i + batch]) - Y[i:i + batch]) ** 2))
                for i in range(0, len(X), batch))
    return s / max(Y.numel(), 1)


def predict(model: QNNModel, features: np.ndarray, batch: int = 256) -> np.ndarray:
    """d_local (P, n, 3) float64 of features (P, J*9), eval mode, no grad."""
    model.eval()
    X = torch.as_tensor(np.asarray(features, np.float32))
    with torch.no_grad():
        out = [model(X[i:i + batch]).double().numpy() for i in range(0, len(X), batch)]
    return np.concatenate(out) if out else np.zeros((0,) + tuple(model.mean.shape[1:]))


@dataclass(frozen=True)
class ErrorStats:
    """Per-vertex error norms over all poses and vertices, millimetres."""
    mean_mm: float
    p95_mm: float
    max_mm: float

    @classmethod
    def of(cls, err_m: np.ndarray) -> "ErrorStats":
        e = 1000.0 * np.asarray(err_m, np.float64).ravel()
        return cls(float(e.mean()), float(np.percentile(e, 95)), float(e.max()))


@dataclass(frozen=True)
class Evaluation:
    """Skinning alone vs skinning + QNN on held-out poses.

    frame : 'world' (d_world = R d_local, R the local frames) or 'local' (no skinning
    transforms known: the QNN error is measured in the local frame).
    """
    lbs: ErrorStats
    qnn: ErrorStats
    poses: int
    frame: str


def evaluate(model: QNNModel, data: QuasistaticData, joint_index: np.ndarray, idx: np.ndarray,
             transforms: Callable | None = None) -> Evaluation:
    """Vertex errors on poses ``idx``.

    transforms : optional theta (P, b, 3) -> (P, n, 3, 4) blended skinning
        transforms (their polar rotations are the frames); else the dataset's
        ``A_rot`` frames; else the error is taken in the local frame.
    """
    sub = data.subset(np.asarray(idx))
    d_net = predict(model, rotation_features(sub.theta, joint_index))
    lbs = np.linalg.norm(sub.x_qs.astype(np.float64) - sub.x_skin, axis=-1)
    R = local_frames(transforms(sub.theta)) if transforms is not None else sub.A_rot
    if R is not None:
        x = sub.x_skin + world_displacements(np.asarray(R, np.float64), d_net)
        qnn, frame = np.linalg.norm(x - sub.x_qs, axis=-1), "world"
    else:
        qnn, frame = np.linalg.norm(d_net - sub.d_local, axis=-1), "local"
    return Evaluation(ErrorStats.of(lbs), ErrorStats.of(qnn), len(sub.theta), frame)


def interpenetration_counts(X: np.ndarray, a_vertices: np.ndarray,
                            inside: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """Per pose, how many vertices of region A lie inside region B's closed surface.

    X : (P, n, 3) surface positions, a_vertices : (m,) int indices of A,
    inside : (x_pose (n, 3), points (m, 3)) -> (m,) bool, the geometric test
        (e.g. ``closed_surface_inside(F_b)``). Returns (P,) int64.
    """
    a = np.asarray(a_vertices, np.int64)
    return np.array([int(np.count_nonzero(inside(x, x[a]))) for x in np.asarray(X)], np.int64)


def closed_surface_inside(F_b: np.ndarray) -> Callable:
    """An ``inside`` test for ``interpenetration_counts``: points inside the
    closed triangle surface F_b (k, 3) (indices into the pose's vertices), by
    trimesh's ray-parity containment."""
    import trimesh

    F_b = np.asarray(F_b, np.int64)

    def inside(x: np.ndarray, points: np.ndarray) -> np.ndarray:
        return trimesh.Trimesh(x, F_b, process=False).contains(points)
    return inside


def loss_curve_png(history: dict, path, title: str = "QNN training") -> Path:
    """Semilog plot of train / validation loss per epoch, saved to ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    for k, style in (("train", "-"), ("val", "--")):
        if history.get(k):
            ax.semilogy(np.arange(1, len(history[k]) + 1), history[k], style, label=k)
    ax.set_xlabel("epoch")
    ax.set_ylabel("L2 loss (normalised displacement)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
