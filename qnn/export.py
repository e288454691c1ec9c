"""Export of a trained decoder for use outside Python, verified against the
eager model on random rotations before it is written:
``module(rotmats (B, J*9)) -> d_local (B, n, 3)`` in metres, normalisation included.

- TorchScript (C++ via libtorch ``torch::jit::load``);
- ONNX (any engine with an ONNX runtime), input ``rotations``, output
  ``d_local``, the batch axis dynamic; the joint names, model kind and vertex
  count ride along as metadata. Checked with ``onnxruntime``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import warnings

from .infer import QNN
from .onnxrt import ONNX_INPUT, ONNX_OUTPUT, onnx_d_local, onnx_session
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


ONNX_OPSET = 17


class _ScatterReadback(torch.nn.Module):
    """``UVReadback`` with ``scatter_add`` for ``index_add_``: the same sums, but one
    the ONNX exporter maps to ScatterElements(reduction="add") (its index_add
    export overwrites repeated indices instead of accumulating them)."""

    def __init__(self, rb):
        super().__init__()
        self.rb = rb

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        rb, B = self.rb, img.shape[0]
        s = torch.nn.functional.grid_sample(img, rb.grid.expand(B, -1, -1, -1), mode="bilinear",
                                            padding_mode="border", align_corners=False)[:, :, 0].transpose(1, 2)
        idx = rb.uv_vertex.reshape(1, -1, 1).expand(B, -1, s.shape[2])
        out = torch.zeros(B, rb.n, s.shape[2], dtype=s.dtype, device=s.device)
        return out.scatter_add(1, idx, s) * rb.inv_count


def exportable(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of a QNN model (eval mode) whose UV read-back exports to ONNX faithfully."""
    import copy
    from .models import UVReadback
    m = copy.deepcopy(model).eval()
    for name, sub in list(m.named_modules()):
        if isinstance(sub, UVReadback):
            parent = m.get_submodule(name.rsplit(".", 1)[0]) if "." in name else m
            setattr(parent, name.rsplit(".", 1)[-1], _ScatterReadback(sub))
    return m


def export_onnx(qnn: QNN, path, tol: float = 1e-5) -> Path:
    """Write ``qnn.model`` (eval mode) as ONNX and check it with onnxruntime.

    The TorchScript-based exporter (``dynamo=False``) needs no onnxscript.
    Raises ExportError when the runtime's output differs from the eager
    model's by more than ``tol`` metres on random rotations (batch 1 and 5).
    """
    import onnx
    model = exportable(qnn.model)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    x = verification_input(len(qnn.joints))
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")          # the legacy exporter's deprecation notices
        torch.onnx.export(model, (x,), str(tmp), input_names=[ONNX_INPUT], output_names=[ONNX_OUTPUT],
                          dynamic_axes={ONNX_INPUT: {0: "batch"}, ONNX_OUTPUT: {0: "batch"}},
                          opset_version=ONNX_OPSET, dynamo=False)
    m = onnx.load(str(tmp))
    onnx.helper.set_model_props(m, {"fleshforge.joints": ",".join(qnn.joints), "fleshforge.kind": qnn.kind,
                                    "fleshforge.n_vertices": str(qnn.n_vertices), "fleshforge.scene": qnn.scene,
                                    "fleshforge.rig": qnn.rig, "fleshforge.units": "metres"})
    onnx.save(m, str(tmp))
    diff = onnx_max_diff(qnn, tmp)
    if not diff <= tol:
        tmp.unlink()
        raise ExportError(f"ONNX output differs from the eager model by {diff:.3g} m (> {tol:g})")
    tmp.replace(path)
    return path


def onnx_max_diff(qnn: QNN, path, batches=(1, 5)) -> float:
    """Largest |ONNX − eager| (metres) over random rotations of each batch size."""
    sess = onnx_session(path)
    diff = 0.0
    for B in batches:
        x = verification_input(len(qnn.joints), batch=B, seed=B)
        with torch.no_grad():
            ref = qnn.model.eval()(x).numpy()
        diff = max(diff, float(np.abs(onnx_d_local(sess, x.numpy()) - ref).max()))
    return diff
