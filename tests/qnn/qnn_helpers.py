"""Helpers shared by the qnn tests (a uniquely named module, unlike conftest)."""
import numpy as np

from qnn.config import CNNConfig, PCAMLPConfig

SMALL_CNN = CNNConfig(hidden=64, base_channels=16, base_resolution=8, blocks=3)   # 64 px
SMALL_PCA = PCAMLPConfig(components=12, hidden=(64, 64))
FAST = dict(patience=10, progress=False, batch_size=16, lr=3e-3)


def flat_grid(m: int):
    """A flat unit square split into 2 m² triangles, uv = (x, y) scaled into
    [0.05, 0.95]², with a UV seam: the column x = 0.5 is duplicated and the
    right half shifted by +0.1 in u (a 3 px gap at 32 px)."""
    t = np.linspace(0, 1, m + 1)
    X, Y = np.meshgrid(t, t)
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    a = i * (m + 1) + j
    F = np.concatenate([np.stack([a, a + 1, a + m + 2], -1), np.stack([a, a + m + 2, a + m + 1], -1)]).reshape(-1, 3)
    uv = 0.05 + 0.8 * V[:, :2]
    right = V[:, 0] > 0.5 + 1e-12
    seam = np.abs(V[:, 0] - 0.5) < 1e-12
    uv = uv + 0.1 * right[:, None] * np.array([1.0, 0.0])
    # the seam column gets a second uv entry used by the faces of the right half
    extra = np.flatnonzero(seam)
    uv2 = np.concatenate([uv, uv[extra] + np.array([0.1, 0.0])])
    remap = np.arange(len(V))
    remap[extra] = len(V) + np.arange(len(extra))
    face_right = V[F].mean(1)[:, 0] > 0.5
    face_uv = F.copy()
    face_uv[face_right] = remap[F[face_right]]
    return V, F, uv2, face_uv
