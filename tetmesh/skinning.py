"""Linear blend and dual-quaternion skinning, vectorised over vertices and poses.

``W (n, b)`` are skinning weights (dense or scipy sparse, rows summing to 1);
``G (P, b, 4, 4)`` the bone transforms of ``rig.forward_kinematics``.
LBS blends the matrices (x_skin = Σ_j w_j G_j x, the paper's skinned
positions); DQS (Kavan et al. 2007) blends unit dual quaternions instead, which
keeps a twisted joint from collapsing ("candy wrapper").

The skinning frame of a vertex is the rotation R of the polar decomposition A = R S of its
blended transform (``polar_rotations``; ``polar_rotation_derivative`` gives dR,
``local_displacement_derivative`` the derivative of a displacement in that frame): the one
place qnn, the dataset and the report take it from.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def _checked(W, G, V=None):
    G = np.asarray(G, dtype=np.float64)
    if G.ndim != 4 or G.shape[2:] != (4, 4):
        raise ValueError(f"G must be (P, b, 4, 4) bone transforms, got {G.shape} "
                         "(a single pose: pass G[None])")
    b = G.shape[1]
    if W.ndim != 2 or W.shape[1] != b:
        raise ValueError(f"W must be (n, {b}) weights matching G's {b} bones, got {W.shape}")
    if V is not None:
        V = np.asarray(V, dtype=np.float64)
        if V.shape != (W.shape[0], 3):
            raise ValueError(f"V must be (n, 3) = ({W.shape[0]}, 3) to match W, got {V.shape}")
    return W, G, V


def _weights(W):
    return W.tocsr() if sp.issparse(W) else np.asarray(W, dtype=np.float64)


def lbs_transforms(W, G) -> np.ndarray:
    """Per-vertex blended affine maps.

    Parameters
    ----------
    W : (n, b) float64 dense or scipy sparse weights.
    G : (P, b, 4, 4) float64 bone transforms.

    Returns
    -------
    A : (P, n, 3, 4) float64, ``A_i = Σ_j W_ij G_j[:3, :]``; a world
        displacement maps to the skinning frame by ``A[:3, :3]⁻¹ d``.
    """
    W, G, _ = _checked(_weights(W), G)
    P, b = G.shape[:2]
    # (b, P*12): one (sparse) matrix product covers every pose at once.
    Gb = np.ascontiguousarray(G[:, :, :3, :].transpose(1, 0, 2, 3)).reshape(b, P * 12)
    A = np.asarray(W @ Gb)
    return A.reshape(-1, P, 3, 4).transpose(1, 0, 2, 3)


def lbs(V, W, G) -> np.ndarray:
    """Linear blend skinning.

    Parameters
    ----------
    V : (n, 3) float64 rest positions.
    W : (n, b) float64 dense or scipy sparse weights.
    G : (P, b, 4, 4) float64 bone transforms.

    Returns
    -------
    (P, n, 3) float64 skinned positions.
    """
    W, G, V = _checked(_weights(W), G, V)
    A = lbs_transforms(W, G)
    return np.einsum("pnij,nj->pni", A[..., :3], V) + A[..., 3]


_FRAME_KERNEL = []


def _frame_kernel():
    import numba

    @numba.njit(cache=True)
    def frame(indptr, indices, data, V, G, slot, x, A):   # per vertex: a = Σ w_j G_j, x = a [v; 1]
        a = np.empty(12)                                   # once: no allocation per vertex
        for i in range(V.shape[0]):
            a[:] = 0.0
            for p in range(indptr[i], indptr[i + 1]):
                j, w = indices[p], data[p]
                for c in range(12):
                    a[c] += w * G[j, c]
            for r in range(3):
                x[i, r] = a[4 * r] * V[i, 0] + a[4 * r + 1] * V[i, 1] + a[4 * r + 2] * V[i, 2] + a[4 * r + 3]
            if slot[i] >= 0:
                for c in range(12):
                    A[slot[i], c] = a[c]
    return frame


class FrameSkinner:
    """One pose at a time, in one compiled pass over the weights: the skinned positions of
    every vertex and the blended transforms of ``rows`` only (what a runtime needs per frame).

    V : (n, 3) rest positions; W : (n, b) weights (dense or sparse); rows : (k,) vertex indices.
    ``__call__(G)`` with G (b, 4, 4) -> x (n, 3), A (k, 3, 4); equal to ``lbs`` and
    ``lbs_transforms`` up to the order of the sums.
    """

    def __init__(self, V, W, rows):
        W = sp.csr_matrix(_weights(W), dtype=np.float64)
        self.V = np.ascontiguousarray(V, np.float64)
        if self.V.shape != (W.shape[0], 3):
            raise ValueError(f"V must be (n, 3) = ({W.shape[0]}, 3) to match W, got {self.V.shape}")
        self.W, self.rows = W, np.asarray(rows, np.int64)
        self.slot = np.full(W.shape[0], -1, np.int64)
        self.slot[self.rows] = np.arange(len(self.rows))
        if not _FRAME_KERNEL:
            _FRAME_KERNEL.append(_frame_kernel())

    def __call__(self, G) -> tuple[np.ndarray, np.ndarray]:
        G = np.asarray(G, np.float64)
        if G.shape != (self.W.shape[1], 4, 4):
            raise ValueError(f"G must be ({self.W.shape[1]}, 4, 4) bone transforms of one pose, got {G.shape}")
        x, A = np.empty((len(self.V), 3)), np.empty((len(self.rows), 12))
        _FRAME_KERNEL[0](self.W.indptr, self.W.indices, self.W.data, self.V,
                         np.ascontiguousarray(G[:, :3, :]).reshape(-1, 12), self.slot, x, A)
        return x, A.reshape(-1, 3, 4)


def _quat_mul(a, b):
    """Hamilton product of (…, 4) quaternions stored (w, x, y, z)."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    return np.concatenate([aw * bw - np.sum(av * bv, -1, keepdims=True),
                           aw * bv + bw * av + np.cross(av, bv)], axis=-1)


def rotation_quaternions(R) -> np.ndarray:
    """(…, 4) unit quaternions (w, x, y, z) of (…, 3, 3) rotations (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    d = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], axis=-1)
    k = np.argmax(d, axis=-1)
    # Four candidate formulas; each is well conditioned when its pivot is largest.
    r = {n: R[..., i, j] for n, (i, j) in
         {"xx": (0, 0), "yy": (1, 1), "zz": (2, 2), "xy": (0, 1), "yx": (1, 0), "xz": (0, 2),
          "zx": (2, 0), "yz": (1, 2), "zy": (2, 1)}.items()}
    c0 = np.stack([1 + tr, r["zy"] - r["yz"], r["xz"] - r["zx"], r["yx"] - r["xy"]], -1)
    c1 = np.stack([r["zy"] - r["yz"], 1 + r["xx"] - r["yy"] - r["zz"], r["xy"] + r["yx"], r["xz"] + r["zx"]], -1)
    c2 = np.stack([r["xz"] - r["zx"], r["xy"] + r["yx"], 1 - r["xx"] + r["yy"] - r["zz"], r["yz"] + r["zy"]], -1)
    c3 = np.stack([r["yx"] - r["xy"], r["xz"] + r["zx"], r["yz"] + r["zy"], 1 - r["xx"] - r["yy"] + r["zz"]], -1)
    q = np.choose(k[..., None], [c0, c1, c2, c3])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def dual_quaternions(G, atol: float = 1e-6) -> np.ndarray:
    """(…, 8) unit dual quaternions (real w,x,y,z | dual w,x,y,z) of rigid (…, 4, 4) maps.

    Raises ValueError when a transform is not a rotation plus translation
    (DQS cannot represent scale or shear).
    """
    G = np.asarray(G, float)
    R, t = G[..., :3, :3], G[..., :3, 3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(initial=0.0)
    if err > atol or np.any(np.linalg.det(R) <= 0):
        raise ValueError(f"dual-quaternion skinning needs rigid transforms (R orthonormal, det +1); "
                         f"max |RᵀR − I| = {err:.2e}: use lbs for scaled or sheared bones")
    qr = rotation_quaternions(R)
    tq = np.concatenate([np.zeros(t.shape[:-1] + (1,)), t], axis=-1)
    qd = 0.5 * _quat_mul(tq, qr)
    return np.concatenate([qr, qd], axis=-1)


def sparse_influences(W) -> tuple[np.ndarray, np.ndarray]:
    """Padded per-vertex influences ``(bones (n, K) int64, weights (n, K) float64)``.

    K is the largest number of nonzero weights of any vertex; padding entries
    have weight 0 and bone 0. Columns are sorted by decreasing weight, so
    column 0 is each vertex's dominant bone.
    """
    Wc = sp.csr_matrix(W)
    Wc.eliminate_zeros()
    n = Wc.shape[0]
    counts = np.diff(Wc.indptr)
    K = max(int(counts.max(initial=0)), 1)
    rows = np.repeat(np.arange(n), counts)
    slot = np.arange(Wc.nnz) - np.repeat(Wc.indptr[:-1], counts)
    bones = np.zeros((n, K), dtype=np.int64)
    weights = np.zeros((n, K))
    bones[rows, slot] = Wc.indices
    weights[rows, slot] = Wc.data
    order = np.argsort(-weights, axis=1, kind="stable")
    return np.take_along_axis(bones, order, 1), np.take_along_axis(weights, order, 1)


def dqs(V, W, G, max_block: int = 2 ** 22) -> np.ndarray:
    """Dual-quaternion skinning (Kavan, Collins, Žára, O'Sullivan 2007).

    Each vertex blends its bones' unit dual quaternions, after flipping those
    on the opposite hemisphere of its dominant bone's (antipodality: q and −q
    are the same rotation, but blend differently), normalises by the real
    part's norm and applies the result (their Algorithm 1).

    Parameters
    ----------
    V : (n, 3) float64 rest positions.
    W : (n, b) float64 dense or scipy sparse weights.
    G : (P, b, 4, 4) float64 rigid bone transforms.
    max_block : bound on P·n·K per block (memory), poses are processed in blocks.

    Returns
    -------
    (P, n, 3) float64 skinned positions.
    """
    W, G, V = _checked(_weights(W), G, V)
    bones, w = sparse_influences(W)
    dq = dual_quaternions(G)                       # (P, b, 8)
    P = G.shape[0]
    n, K = bones.shape
    step = max(1, max_block // max(n * K, 1))
    out = np.empty((P, n, 3))
    for p0 in range(0, P, step):                   # memory blocks only; each is vectorised
        q = dq[p0:p0 + step][:, bones]             # (p, n, K, 8)
        sign = np.where(np.sum(q[..., :4] * q[:, :, :1, :4], -1) < 0, -1.0, 1.0)
        blend = np.einsum("pnk,pnkc->pnc", sign * w[None], q)
        norm = np.linalg.norm(blend[..., :4], axis=-1, keepdims=True)
        blend /= norm
        w0, r0 = blend[..., :1], blend[..., 1:4]
        we, re = blend[..., 4:5], blend[..., 5:8]
        v = V[None]
        out[p0:p0 + step] = (v + 2.0 * np.cross(r0, np.cross(r0, v) + w0 * v)
                             + 2.0 * (w0 * re - we * r0 + np.cross(r0, re)))
    return out


# --- the skinning frame: polar rotation of the blended transform ------------------

def polar_rotations(A: np.ndarray, method: str = "svd", tol: float = 1e-13, max_iters: int = 30) -> np.ndarray:
    """Rotation factor R (det +1) of the polar decomposition A = R S, S symmetric.

    A : (..., 3, 3) or (..., 3, 4) float (an affine A: its 3x3 part) -> (..., 3, 3) float64.
    method : 'svd' (any A; R = U V^T with the last singular vector flipped where det < 0) or
        'newton' (Higham's iteration R <- (R + R^-T) / 2 in a compiled per-matrix loop, for
        near-rotations such as blended skinning transforms: a few iterations, no batched SVD;
        ``ValueError`` for det <= 0 or no convergence in ``max_iters``).
    """
    M = np.asarray(A, np.float64)[..., :3, :3]
    if method == "newton":
        return _polar_newton(M, tol, max_iters)
    if method != "svd":
        raise ValueError(f"polar_rotations method must be 'svd' or 'newton', got {method!r}")
    U, _, Vt = np.linalg.svd(M)
    flip = np.linalg.det(U @ Vt) < 0
    if np.any(flip):
        U = U.copy()
        U[flip, :, -1] *= -1
    return U @ Vt


def polar_rotation_derivative(A: np.ndarray, dA: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """Angular velocity w of the polar rotation along dA: dR = R [w]x.

    From R^T dA - dA^T R = [w]x S + S [w]x with S = R^T A: (tr S I - S) w = axial(R^T dA - dA^T R).

    A : (N, 3, 3) transforms; dA : (k, N, 3, 3) k directions; R : their polar rotations (computed
    when None) -> w (k, N, 3) in the local frame.
    """
    A = np.asarray(A, np.float64)[..., :3, :3]
    R = polar_rotations(A) if R is None else R
    S = np.einsum("nji,njk->nik", R, A)
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    G = np.trace(S, axis1=1, axis2=2)[:, None, None] * np.eye(3) - S     # (N, 3, 3)
    M = np.einsum("nji,cnjk->cnik", R, np.asarray(dA, np.float64)[..., :3, :3])
    axial = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    return np.einsum("nij,cnj->cni", np.linalg.inv(G), axial)     # one inverse per node, not per direction



def local_displacement_derivative(A: np.ndarray, dA: np.ndarray, d: np.ndarray, dd: np.ndarray) -> np.ndarray:
    """Derivative of the skinning-frame displacement D = R^T d along k directions.

    dD = -w x D + R^T dd, with w the polar rotation's angular velocity (``polar_rotation_derivative``).

    A : (N, 3, 3) or (N, 3, 4) blended transforms; dA : (k, N, 3, 3|4) their derivatives;
    d : (N, 3) world displacement x - x_skin; dd : (k, N, 3) its derivatives -> dD (k, N, 3).
    """
    R = polar_rotations(A)
    w = polar_rotation_derivative(A, dA, R)
    D = np.einsum("nji,nj->ni", R, np.asarray(d, np.float64))
    return -np.cross(w, D[None]) + np.einsum("nji,cnj->cni", R, np.asarray(dd, np.float64))


_POLAR_KERNEL = []


def _polar_kernel():
    import numba

    @numba.njit(cache=True)
    def polar(M, out, tol, max_iters):   # per matrix: R <- (R + R^-T) / 2, R^-T = cofactor / det
        ok = True
        for k in range(M.shape[0]):      # scalars only: no allocation per matrix
            a, b, c = M[k, 0, 0], M[k, 0, 1], M[k, 0, 2]
            d, e, f = M[k, 1, 0], M[k, 1, 1], M[k, 1, 2]
            g, h, i = M[k, 2, 0], M[k, 2, 1], M[k, 2, 2]
            for _ in range(max_iters):
                ca, cb, cc = e * i - f * h, f * g - d * i, d * h - e * g
                cd, ce, cf = c * h - b * i, a * i - c * g, b * g - a * h
                cg, ch, ci = b * f - c * e, c * d - a * f, a * e - b * d
                det = a * ca + b * cb + c * cc
                if det <= 0.0:
                    ok = False
                    break
                s = 0.5 / det
                na, nb, nc = 0.5 * a + s * ca, 0.5 * b + s * cb, 0.5 * c + s * cc
                nd, ne, nf = 0.5 * d + s * cd, 0.5 * e + s * ce, 0.5 * f + s * cf
                ng, nh, ni = 0.5 * g + s * cg, 0.5 * h + s * ch, 0.5 * i + s * ci
                change = max(abs(na - a), abs(nb - b), abs(nc - c), abs(nd - d), abs(ne - e),
                             abs(nf - f), abs(ng - g), abs(nh - h), abs(ni - i))
                a, b, c, d, e, f, g, h, i = na, nb, nc, nd, ne, nf, ng, nh, ni
                if change < tol:
                    break
            else:
                ok = False                   # no convergence in max_iters (a near-singular blend)
            out[k, 0, 0], out[k, 0, 1], out[k, 0, 2] = a, b, c
            out[k, 1, 0], out[k, 1, 1], out[k, 1, 2] = d, e, f
            out[k, 2, 0], out[k, 2, 1], out[k, 2, 2] = g, h, i
        return ok
    return polar


def _polar_newton(M: np.ndarray, tol: float, max_iters: int) -> np.ndarray:
    if not _POLAR_KERNEL:
        _POLAR_KERNEL.append(_polar_kernel())
    flat = np.ascontiguousarray(M.reshape(-1, 3, 3))
    out = np.empty_like(flat)
    if not _POLAR_KERNEL[0](flat, out, tol, max_iters):
        raise ValueError("polar_rotations: a transform with det <= 0 has no rotation factor (or its "
                         f"Newton iteration did not converge in {max_iters} steps); check the skinning "
                         "weights, or use method='svd'")
    return out.reshape(M.shape)
