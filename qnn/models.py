"""The two quasistatic networks behind one interface:
``model(rotmats (B, J*9)) -> d_local (B, n, 3)`` in metres, local skinning frame.

- ``PixelDecoder``: Jin et al. 2020's pixel CNN (NOTES §3) producing a UV
  displacement image, read back at the vertices' UVs by ``UVReadback``
  (bilinear ``grid_sample`` + seam averaging), so the loss is on vertices.
- ``PCADecoder``: an MLP to the coefficients of a PCA basis of the training
  displacements (the simpler alternative the paper names).

Both decoders work in normalised units; ``QNNModel`` wraps one with the
per-channel mean/std of the training targets (buffers, saved in checkpoints).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn
import torch.nn.functional as Fn

from .config import CNNConfig, PCAMLPConfig


class UVReadback(nn.Module):
    """Image (B, C, R, R) -> per-vertex values (B, n, C): bilinear samples at
    the s read-back points (align_corners=False, border clamp: the numpy
    ``qnn.uvmap.sample`` convention), averaged over each vertex's copies.

    uv : (s, 2) float sample points, uv_vertex : (s,) int64 their vertices
    (``qnn.uvmap.uv_samples``).
    """

    def __init__(self, uv: np.ndarray, uv_vertex: np.ndarray, n: int):
        super().__init__()
        uv_vertex = np.asarray(uv_vertex, np.int64)
        count = np.bincount(uv_vertex, minlength=n)
        if np.any(count == 0):
            raise ValueError(f"{int((count == 0).sum())} vertices have no UV entry; every vertex needs one")
        grid = torch.as_tensor(2.0 * np.asarray(uv, np.float32) - 1.0).reshape(1, 1, -1, 2)
        self.register_buffer("grid", grid)
        self.register_buffer("uv_vertex", torch.as_tensor(uv_vertex))
        self.register_buffer("inv_count", torch.as_tensor(1.0 / count, dtype=torch.float32).reshape(1, -1, 1))
        self.n = int(n)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        B = img.shape[0]
        s = Fn.grid_sample(img, self.grid.expand(B, -1, -1, -1), mode="bilinear",
                           padding_mode="border", align_corners=False)       # (B, C, 1, u)
        s = s[:, :, 0].transpose(1, 2)                                        # (B, u, C)
        out = torch.zeros(B, self.n, s.shape[2], dtype=s.dtype, device=s.device)
        return out.index_add_(1, self.uv_vertex, s) * self.inv_count


class PixelDecoder(nn.Module):
    """Rotations (B, in) -> normalised displacement image (B, 3, R, R) -> (B, n, 3).

    Linear(in, hidden)+BN+ReLU, Linear(hidden, C·r·r), reshape + BN, then
    ``blocks`` x [ReLU, ConvTranspose2d(4, 2, 1), BN] halving channels, then
    ReLU + Conv3x3 to 3 channels (NOTES §3; defaults 64x16x16 -> 8x128x128).
    """

    def __init__(self, in_features: int, cfg: CNNConfig, readback: UVReadback):
        super().__init__()
        C, r = cfg.base_channels, cfg.base_resolution
        self.C, self.r = C, r
        self.fc = nn.Sequential(nn.Linear(in_features, cfg.hidden), nn.BatchNorm1d(cfg.hidden), nn.ReLU(),
                                nn.Linear(cfg.hidden, C * r * r))
        self.bn0 = nn.BatchNorm2d(C)
        layers = []
        for i in range(cfg.blocks):
            cin, cout = C // 2 ** i, C // 2 ** (i + 1)
            layers += [nn.ReLU(), nn.ConvTranspose2d(cin, cout, 4, 2, 1), nn.BatchNorm2d(cout)]
        layers += [nn.ReLU(), nn.Conv2d(C // 2 ** cfg.blocks, 3, 3, padding=1)]
        self.up = nn.Sequential(*layers)
        self.readback = readback

    def image(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in) -> (B, 3, R, R) normalised displacement image."""
        h = self.bn0(self.fc(x).reshape(-1, self.C, self.r, self.r))
        return self.up(h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.readback(self.image(x))


class PCADecoder(nn.Module):
    """Rotations (B, in) -> MLP -> k PCA coefficients -> (B, n, 3) normalised.

    basis : (k, n*3) orthonormal rows, scale : (k,) std of each coefficient
    (singular value / sqrt(N)), so the MLP predicts unit-variance coefficients.
    mean : (n*3,) mean normalised displacement.
    """

    def __init__(self, in_features: int, cfg: PCAMLPConfig, basis: torch.Tensor, scale: torch.Tensor,
                 mean: torch.Tensor):
        super().__init__()
        k = basis.shape[0]
        widths = (in_features,) + tuple(cfg.hidden)
        layers = []
        for a, b in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(widths[-1], k))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("basis", basis.float())
        self.register_buffer("scale", scale.float())
        self.register_buffer("mean", mean.float())
        self.n = basis.shape[1] // 3

    def coefficients(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in) -> (B, k) PCA coefficients."""
        return self.mlp(x) * self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (self.mean + self.coefficients(x) @ self.basis).reshape(-1, self.n, 3)


def default_components(poses: int, angles: int = 0) -> int:
    """Default PCA mode count: a third of the basis's samples, at most 32. The samples are the
    training poses' values and, when the basis takes derivatives (``tangents`` of
    :func:`pca_basis`), their derivatives along each of ``angles`` sampled angles."""
    return int(max(1, min(32, poses * (1 + angles) // 3)))


def leading_modes(A: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The min(k, rows, cols) largest singular values of ``A`` (M, D), largest first, and their
    right singular vectors (k, D), each signed so that its largest entry is positive.

    Only the k leading triplets are needed: past 2e6 entries, with 4k below the smaller
    dimension, they come from a Lanczos solve to machine precision (``scipy.sparse.linalg.svds``,
    seeded start) at a fraction of a full SVD's cost; smaller problems take the full SVD."""
    A = np.asarray(A, np.float64)
    k = int(min(k, *A.shape))
    if 4 * k >= min(A.shape) or A.size <= 2_000_000:
        _, s, Vt = np.linalg.svd(A, full_matrices=False)
        s, Vt = s[:k], Vt[:k]
    else:
        from scipy.sparse.linalg import svds
        _, s, Vt = svds(A, k=k, v0=np.random.default_rng(0).standard_normal(min(A.shape)))
        order = np.argsort(s)[::-1]
        s, Vt = s[order], Vt[order]
    sign = np.sign(Vt[np.arange(len(Vt)), np.argmax(np.abs(Vt), axis=1)])
    return s, Vt * np.where(sign == 0, 1.0, sign)[:, None]


def pca_basis(y: np.ndarray, k: int, tangents: np.ndarray | None = None) -> dict:
    """PCA of normalised training targets y (N, n, 3) by SVD.

    ``tangents`` (M, n, 3), optional: first-order samples of the same field (a pose's
    derivative along one angle times that angle's spread), stacked under the centred values
    before the SVD, so that a few poses with their derivatives span the modes that many poses
    would (gradient-enhanced PCA).

    Returns basis (k', n*3), scale (k',), mean (n*3,) as float32 tensors,
    k' = min(k, rows, n*3), and ``explained`` the captured variance fraction of y.
    """
    Y = np.asarray(y, np.float64).reshape(len(y), -1)
    mean = Y.mean(0)
    Yc = Y - mean
    A = Yc
    if tangents is not None and len(tangents):
        A = np.vstack([Yc, np.asarray(tangents, np.float64).reshape(len(tangents), -1)])
    s, Vt = leading_modes(A, k)
    captured, var = ((Yc @ Vt.T) ** 2).sum(), (Yc ** 2).sum()
    return {"basis": torch.as_tensor(Vt, dtype=torch.float32),
            "scale": torch.as_tensor(np.maximum(s, 1e-12) / np.sqrt(len(A)), dtype=torch.float32),
            "mean": torch.as_tensor(mean, dtype=torch.float32),
            "explained": float(captured / max(var, 1e-300))}


class QNNModel(nn.Module):
    """A decoder plus the target normalisation: ``forward`` gives metres.

    mean, std : (3,) per-channel statistics of the training d_local.
    """

    def __init__(self, decoder: nn.Module, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.decoder = decoder
        self.register_buffer("mean", mean.float().reshape(1, 1, 3))
        self.register_buffer("std", std.float().reshape(1, 1, 3))

    def normalised(self, x: torch.Tensor) -> torch.Tensor:
        """(B, J*9) -> (B, n, 3) normalised displacements (the training loss lives here)."""
        return self.decoder(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(x) * self.std + self.mean


def build_model(kind: str, in_features: int, cfg, *, points=None, n: int | None = None,
                mean=None, std=None, pca: dict | None = None) -> QNNModel:
    """Construct a ``QNNModel`` of ``kind`` 'cnn' (needs ``points``, a
    ``qnn.uvmap.UVSamples``, and n vertices) or 'pca' (needs ``pca`` from
    ``pca_basis``); mean, std : (3,) normalisation."""
    mean = torch.as_tensor(np.zeros(3) if mean is None else mean, dtype=torch.float32)
    std = torch.as_tensor(np.ones(3) if std is None else std, dtype=torch.float32)
    if kind == "cnn":
        if not isinstance(cfg, CNNConfig):
            raise ValueError(f"kind 'cnn' needs a CNNConfig, got {type(cfg).__name__}")
        dec = PixelDecoder(in_features, cfg, UVReadback(points.uv, points.vertex, n))
    elif kind == "pca":
        if not isinstance(cfg, PCAMLPConfig):
            raise ValueError(f"kind 'pca' needs a PCAMLPConfig, got {type(cfg).__name__}")
        dec = PCADecoder(in_features, cfg, pca["basis"], pca["scale"], pca["mean"])
    else:
        raise ValueError(f"model kind must be 'cnn' or 'pca', got {kind!r}")
    return QNNModel(dec, mean, std)
