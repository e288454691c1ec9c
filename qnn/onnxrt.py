"""Running an exported QNN with onnxruntime, without torch (the engine side of
``qnn.export.export_onnx``): input ``rotations`` (B, J*9) float32, output
``d_local`` (B, n, 3) float32 metres."""
from __future__ import annotations

import numpy as np

ONNX_INPUT, ONNX_OUTPUT = "rotations", "d_local"


def onnx_session(path):
    """An ``onnxruntime.InferenceSession`` (CPU, one thread) of an exported QNN."""
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def onnx_d_local(session, rotations: np.ndarray) -> np.ndarray:
    """(B, n, 3) float32 displacements of (B, J*9) rotation features through an ONNX session."""
    return session.run([ONNX_OUTPUT], {ONNX_INPUT: np.ascontiguousarray(rotations, np.float32)})[0]
