"""TorchScript export of a trained decoder for use outside Python (C++ via
libtorch ``torch::jit::load``): ``module(rotmats (B, J*9)) -> d_local (B, n, 3)``
in metres, normalisation included. The export is verified against the eager
model on random rotations before it is written.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .infer import QNN
from .skin import euler_matrices


class ExportError(RuntimeError):
    """The exported module does not reproduce the eager model."""


def verification_input(n_joints: int, batch: int = 4, seed: int = 0) -> torch.Tensor:
    """(batch, J*9) float32 flattened rotation matrices of random Euler angles."""
    theta = np.random.default_rng(seed).uniform(-1, 1, (batch, n_joints, 3))
    return torch.as_tensor(euler_matrices(theta).reshape(batch, -1).astype(np.float32))


def export_torchscript(qnn: QNN, path, tol: float = 1e-6) -> Path:
    """Script ``qnn.model`` (eval mode), check it against the eager model
    (max abs difference <= ``tol`` metres), and save it to ``path``."""
    model = qnn.model.eval()
    scripted = torch.jit.script(model)
    x = verification_input(len(qnn.joints))
    with torch.no_grad():
        ref, got = model(x), scripted(x)
    diff = float((ref - got).abs().max())
    if not diff <= tol:
        raise ExportError(f"TorchScript output differs from the eager model by {diff:.3g} m (> {tol:g})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    scripted.save(str(path))
    return path


def load_torchscript(path) -> torch.jit.ScriptModule:
    """A module saved by ``export_torchscript``."""
    return torch.jit.load(str(path), map_location="cpu")
