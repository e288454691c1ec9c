"""Rotations and a minimal linear-blend skin the network needs around itself.

The network input is each joint's local rotation as a flattened 3x3 matrix
(NOTES §3: a continuous representation, unlike Euler angles). ``SkinRig``
is a self-contained LBS of the region's surface, so a saved model can produce
``x_net = skin(θ) + A(θ) d_net(θ)`` without the character asset; a caller
holding the real rig passes its own ``transforms`` callable instead.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def euler_matrices(theta: np.ndarray) -> np.ndarray:
    """Rotation matrices of Euler XYZ angles (X applied first: R = Rz Ry Rx),
    the rig's own convention (``tetmesh.rig.euler_xyz``).

    theta : (..., 3) float radians -> (..., 3, 3) float64
    """
    from tetmesh.rig import euler_xyz
    return euler_xyz(theta)


def rotation_features(theta: np.ndarray, joint_index: np.ndarray) -> np.ndarray:
    """Network input: flattened rotation matrices of the chosen joints.

    theta : (P, b, 3) Euler XYZ, joint_index : (J,) int -> (P, J*9) float32
    """
    return flat_features(euler_matrices(np.asarray(theta)[:, joint_index]))


def flat_features(R: np.ndarray) -> np.ndarray:
    """The network input of the joints' rotations R (P, J, 3, 3): (P, J*9) float32."""
    return R.reshape(len(R), -1).astype(np.float32)


_GENERATORS = np.array([[[0, 0, 0], [0, 0, -1], [0, 1, 0]],       # d/dθ Rx(θ) = K_x Rx(θ)
                        [[0, 0, 1], [0, 0, 0], [-1, 0, 0]],
                        [[0, -1, 0], [1, 0, 0], [0, 0, 0]]], np.float64)


def rotation_feature_derivatives(theta: np.ndarray, joint_index: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """d rotation_features / d theta[p].ravel()[columns], exactly: with R = Rz Ry Rx,
    dR/dθx = R K_x, dR/dθy = Rz K_y Rzᵀ R, dR/dθz = K_z R.

    theta : (P, b, 3), joint_index : (J,), columns : (k,) int indices into theta[p].ravel()
    -> (P, k, J*9) float64; zero for a column whose bone is not an input joint.
    """
    theta = np.asarray(theta, np.float64)
    jidx, cols = list(np.asarray(joint_index, np.int64)), np.asarray(columns, np.int64)
    out = np.zeros((len(theta), len(cols), 9 * len(jidx)))
    for c, col in enumerate(cols):
        bone, axis = divmod(int(col), 3)
        if bone not in jidx:
            continue
        t = theta[:, bone]
        R = euler_matrices(t)
        K = _GENERATORS[axis]
        if axis == 0:
            dR = R @ K
        elif axis == 2:
            dR = K @ R
        else:
            Rz = euler_matrices(t * np.array([0.0, 0.0, 1.0]))
            dR = Rz @ K @ np.swapaxes(Rz, -1, -2) @ R
        j = jidx.index(bone)
        out[:, c, 9 * j:9 * j + 9] = dR.reshape(len(t), 9)
    return out


def skinned_positions(A: np.ndarray, V: np.ndarray) -> np.ndarray:
    """x = A [V; 1].  A : (P, n, 3, 4), V : (n, 3) -> (P, n, 3)."""
    return np.einsum("pnij,nj->pni", A[..., :3], V) + A[..., 3]


def local_frames(A: np.ndarray) -> np.ndarray:
    """Local skinning frames: the polar rotation R of each blended transform A = R S
    (``tetmesh.skinning.polar_rotations``), the frame the dataset stage expresses d_local in
    (pipelines.store: d_local = Rᵀ (x_qs − x_skin)).

    A : (..., 3, 3) or (..., 3, 4) -> (..., 3, 3) float64
    """
    from tetmesh.skinning import polar_rotations
    return polar_rotations(A)


def world_displacements(R: np.ndarray, d_local: np.ndarray) -> np.ndarray:
    """d_world = R d_local.  R : (P, n, 3, 3) local frames, d_local : (P, n, 3) -> (P, n, 3)."""
    return np.einsum("pnij,pnj->pni", R, d_local)


@dataclass(frozen=True, eq=False)
class SkinRig:
    """Linear blend skinning of the region's surface.

    V : (n, 3) float64 rest surface vertices
    W : (n, b) float64 skinning weights, rows sum to 1
    parents : (b,) int64, parents[i] < i, -1 for a root
    heads : (b, 3) float64 rest joint positions; bone i rotates by
        ``euler_matrices(theta[:, i])`` about its head, in the rest frame,
        composed onto its parent's transform.
    """
    V: np.ndarray
    W: np.ndarray
    parents: np.ndarray
    heads: np.ndarray

    def __post_init__(self):
        for k, dt in (("V", np.float64), ("W", np.float64), ("parents", np.int64), ("heads", np.float64)):
            object.__setattr__(self, k, np.ascontiguousarray(getattr(self, k), dtype=dt))
        n, b = self.W.shape
        if self.V.shape != (n, 3) or self.heads.shape != (b, 3) or self.parents.shape != (b,):
            raise ValueError(f"SkinRig shapes: V {self.V.shape} must be ({n}, 3), heads {self.heads.shape} "
                             f"({b}, 3), parents {self.parents.shape} ({b},)")
        if np.any(self.parents >= np.arange(b)):
            raise ValueError("SkinRig parents must precede their children (parents[i] < i); reorder the bones")

    def bone_transforms(self, theta: np.ndarray) -> np.ndarray:
        """G : (P, b, 4, 4) rest-relative bone transforms of poses theta (P, b, 3)."""
        theta = np.asarray(theta, np.float64)
        P, b = theta.shape[0], len(self.parents)
        R = euler_matrices(theta)
        L = np.tile(np.eye(4), (P, b, 1, 1))
        L[:, :, :3, :3] = R
        L[:, :, :3, 3] = self.heads - np.einsum("pbij,bj->pbi", R, self.heads)
        G = np.empty_like(L)
        for i, p in enumerate(self.parents):  # bones, not vertices: b is small
            G[:, i] = L[:, i] if p < 0 else G[:, p] @ L[:, i]
        return G

    def transforms(self, theta: np.ndarray) -> np.ndarray:
        """A : (P, n, 3, 4) blended per-vertex affine transforms."""
        G = self.bone_transforms(theta)
        return np.einsum("nb,pbij->pnij", self.W, G[:, :, :3, :])

    def to_arrays(self) -> dict:
        return {"V": self.V, "W": self.W, "parents": self.parents, "heads": self.heads}
