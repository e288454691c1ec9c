"""Gradient-enhanced (Sobolev) training: the network's derivatives along the sampled joint
angles fitted to the dataset's exact sensitivity ``dd_local`` (Czarnecki et al. 2017).

The network takes rotation features X(θ), so its derivative along a direction v of the
sampled angles is the forward-mode product J_net(X) (dX/dθ v) (chain rule through the
feature map); targets are divided by the output std, so the term is in the value loss's units.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.func import jvp

from .data import DatasetError, QuasistaticData
from .models import PixelDecoder, QNNModel
from .skin import rotation_feature_derivatives, rotation_features


@dataclass(frozen=True, eq=False)
class SobolevTargets:
    """Per-pose derivative data in the network's units, along the k sampled angles it takes.

    dX : (P, k, in) float32 feature derivatives, dY : (P, k, n, 3) float32 dd_local / std,
    has : (P,) bool the pose has a sensitivity, columns : (k,) int64 into theta[p].ravel().
    """
    dX: torch.Tensor
    dY: torch.Tensor
    has: np.ndarray
    columns: np.ndarray


def used_columns(data: QuasistaticData, joint_index: np.ndarray) -> np.ndarray:
    """(k,) positions in ``data.sens_columns`` of the angles of the network's input joints."""
    data.require_sensitivity()
    used = np.flatnonzero(np.isin(data.sens_columns // 3, np.asarray(joint_index)))
    if len(used) == 0:
        raise DatasetError(f"{data.scene}: none of the sensitivity's angles (theta columns "
                           f"{data.sens_columns.tolist()}) is of the network's joints; add their bones "
                           f"to TrainConfig.joints or set sobolev_weight = 0")
    return used


def sobolev_targets(data: QuasistaticData, joint_index: np.ndarray, std: np.ndarray) -> SobolevTargets:
    """Derivative targets of ``data`` for a network on ``joint_index`` with output std (3,)."""
    used = used_columns(data, joint_index)
    cols = data.sens_columns[used]
    dX = rotation_feature_derivatives(data.theta, joint_index, cols)
    dY = data.dd_local[:, used] / np.asarray(std, np.float32)
    return SobolevTargets(torch.as_tensor(dX, dtype=torch.float32), torch.as_tensor(dY, dtype=torch.float32),
                          np.asarray(data.has_sens, bool), cols)


def tangent_samples(data: QuasistaticData, sob: SobolevTargets, rows: np.ndarray) -> np.ndarray:
    """(M, n, 3) first-order samples of the normalised field for a PCA basis: each of the
    ``rows`` poses' derivative along each sampled angle, times that angle's spread (std) over
    the rows, the change one typical step of the angle makes (``qnn.models.pca_basis``)."""
    rows = np.asarray(rows, np.int64)
    spread = data.theta.reshape(len(data.theta), -1)[np.ix_(rows, sob.columns)].std(axis=0)
    rows = rows[sob.has[rows]]
    dY = sob.dY[torch.as_tensor(rows)].numpy().astype(np.float64) * spread[None, :, None, None]
    return dY.reshape(-1, dY.shape[2], 3)


def normalised_jvp(model: QNNModel, X: torch.Tensor, T: torch.Tensor):
    """(normalised(X), its derivative along T), both (B, n, 3), by forward mode.

    The pixel decoder's UV read-back is linear in the image (and grid_sample has no forward
    AD), so the image's tangent is read back like the image."""
    dec = model.decoder
    if isinstance(dec, PixelDecoder):
        img, dimg = jvp(dec.image, (X,), (T,))
        return dec.readback(img), dec.readback(dimg)
    return jvp(model.normalised, (X,), (T,))


def directions(B: int, k: int, r: int, gen: torch.Generator, dtype=torch.float32) -> torch.Tensor:
    """(B, m, k) unit directions in the k sampled angles: r random ones per pose, or the k
    axes (the full Jacobian) when r = 0 or r >= k."""
    if r == 0 or r >= k:
        return torch.eye(k, dtype=dtype).expand(B, k, k)
    V = torch.randn(B, r, k, generator=gen, dtype=dtype)
    return V / torch.linalg.norm(V, dim=-1, keepdim=True)


def sobolev_loss(model: QNNModel, X: torch.Tensor, dX: torch.Tensor, dY: torch.Tensor, V: torch.Tensor):
    """Mean squared mismatch of the network's directional derivatives against the targets.

    X : (B, in), dX : (B, k, in), dY : (B, k, n, 3), V : (B, m, k) directions.
    """
    B, m = V.shape[:2]
    T = torch.einsum("bmk,bki->bmi", V, dX).reshape(B * m, -1)
    target = torch.einsum("bmk,bknc->bmnc", V, dY)
    d = _deployed(model, lambda: normalised_jvp(model, X.repeat_interleave(m, 0), T)[1])
    return torch.mean((d.reshape(target.shape) - target) ** 2)


def _deployed(model: QNNModel, fn):
    """``fn()`` with ``model`` in eval mode, then its mode back: the deployed map's derivative
    (batch statistics would couple the poses)."""
    was = model.training
    model.eval()
    try:
        return fn()
    finally:
        model.train(was)


@dataclass(frozen=True, eq=False)
class CoefficientTargets:
    """``SobolevTargets`` of a PCA decoder in its coefficient space (its basis rows are
    orthonormal): dX (P, k, in) as there, dC (P, k, c) = dY basisᵀ, and perp (P, k, k) float64
    the Gram matrix of what the basis misses, dY − dC basis. For a derivative d = dc basis,
    |v·dY − d|² = |v·dC − dc|² + vᵀ perp v exactly, so a step touches c numbers a direction,
    not the n*3 of the surface; ``size`` is n*3 (the mean's denominator)."""
    dX: torch.Tensor
    dC: torch.Tensor
    perp: torch.Tensor
    size: int


def coefficient_targets(sob: SobolevTargets, basis: torch.Tensor, chunk: int = 32) -> CoefficientTargets:
    """``sob`` projected onto the rows of ``basis`` (c, n*3), in chunks of poses."""
    B = basis.double()
    P, k = sob.dY.shape[:2]
    dC, perp = torch.zeros(P, k, B.shape[0], dtype=torch.float64), torch.zeros(P, k, k, dtype=torch.float64)
    for s in range(0, P, chunk):
        y = sob.dY[s:s + chunk].reshape(-1, k, B.shape[1]).double()
        c = y @ B.T
        r = y - c @ B
        dC[s:s + chunk], perp[s:s + chunk] = c, r @ r.transpose(1, 2)
    return CoefficientTargets(sob.dX, dC.float(), perp, int(B.shape[1]))


def sobolev_loss_coefficients(model: QNNModel, X: torch.Tensor, dX: torch.Tensor, dC: torch.Tensor,
                              perp: torch.Tensor, size: int, V: torch.Tensor):
    """``sobolev_loss`` of a PCA+MLP ``model`` from ``CoefficientTargets`` rows: the same value
    (to rounding) and gradient, without forming the surface-sized derivatives.
    X : (B, in), dX : (B, k, in), dC : (B, k, c), perp : (B, k, k), V : (B, m, k)."""
    B, m = V.shape[:2]
    dec = model.decoder
    T = torch.einsum("bmk,bki->bmi", V, dX).reshape(B * m, -1)
    target = torch.einsum("bmk,bkc->bmc", V, dC)
    dc = _deployed(model, lambda: jvp(dec.coefficients, (X.repeat_interleave(m, 0),), (T,))[1])
    missed = torch.einsum("bmk,bkl,bml->", V.double(), perp, V.double())
    return (torch.sum((dc.reshape(target.shape) - target) ** 2) + missed.to(dc.dtype)) / (B * m * size)


def sensitivity_error(model: QNNModel, data: QuasistaticData, joint_index: np.ndarray, idx: np.ndarray,
                      batch: int = 64) -> float:
    """RMS (m/rad) of the network's d d_local / dθ against ``dd_local`` over the poses ``idx``
    that have one, along every sampled angle of the network's joints."""
    used = used_columns(data, joint_index)
    sub = data.subset(np.asarray(idx)[data.has_sens[idx]])
    cols = sub.sens_columns[used]
    X = torch.as_tensor(rotation_features(sub.theta, joint_index))
    dX = torch.as_tensor(rotation_feature_derivatives(sub.theta, joint_index, cols), dtype=torch.float32)
    std = model.std.reshape(1, 1, 3)
    model.eval()
    tot, cnt = 0.0, 0
    with torch.no_grad():
        for s in range(0, len(X), batch):
            x, dx = X[s:s + batch], dX[s:s + batch]
            B, k = dx.shape[:2]
            _, d = normalised_jvp(model, x.repeat_interleave(k, 0), dx.reshape(B * k, -1))
            err = d.reshape(B, k, -1, 3) * std - torch.as_tensor(sub.dd_local[s:s + batch][:, used])
            tot, cnt = tot + float(torch.sum(err.double() ** 2)), cnt + err.numel()
    return float(np.sqrt(tot / max(cnt, 1)))
