import numpy as np
import pytest
import scipy.sparse as sp

from tetmesh import rig, skinning
from tetmesh.character import load_anny
from tetmesh.procedural import bar


@pytest.fixture(scope="module")
def body():
    return load_anny("game_engine")


def _volume(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0


def _random_rotations(rng, k):
    q = rng.normal(size=(k, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def _quat_matrix(q):
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def test_skinning_at_rest_is_the_rest_shape(body):
    s = body.skeleton
    G = rig.forward_kinematics(s, rig.rest_pose(s))
    for W in (body.W, sp.csr_matrix(body.W)):
        assert np.abs(skinning.lbs(body.V, W, G)[0] - body.V).max() < 1e-14
        assert np.abs(skinning.dqs(body.V, W, G)[0] - body.V).max() < 1e-14
    A = skinning.lbs_transforms(body.W, G)
    assert A.shape == (1, body.n_vertices, 3, 4)
    assert np.abs(A[0] - np.eye(4)[:3]).max() < 1e-14


def test_lbs_dense_and_sparse_agree_and_match_the_blended_transforms(body):
    s = body.skeleton
    th = rig.random_poses(s, 3, amplitude=0.5, seed=1)
    G = rig.forward_kinematics(s, th)
    x = skinning.lbs(body.V, body.W, G)
    assert np.abs(x - skinning.lbs(body.V, sp.csr_matrix(body.W), G)).max() < 1e-13
    A = skinning.lbs_transforms(body.W, G)
    i = 1234
    Ai = np.einsum("j,pjab->pab", body.W[i], G[:, :, :3, :])
    assert np.allclose(A[:, i], Ai, atol=1e-14)
    assert np.allclose(x[:, i], Ai[..., :3] @ body.V[i] + Ai[..., 3], atol=1e-14)
    assert np.abs(x - body.V).max() > 0.05


def test_the_frame_skinner_matches_lbs_and_the_transforms_of_its_rows(body):
    s = body.skeleton
    G = rig.forward_kinematics(s, rig.random_poses(s, 2, amplitude=0.5, seed=3))
    rows = np.array([7, 1234, 5, 9000])                  # any order, a subset
    fs = skinning.FrameSkinner(body.V, body.W, rows)
    for p in range(2):
        x, A = fs(G[p])
        assert np.abs(x - skinning.lbs(body.V, body.W, G[p:p + 1])[0]).max() < 1e-13
        assert np.abs(A - skinning.lbs_transforms(body.W, G[p:p + 1])[0][rows]).max() < 1e-14
    assert np.abs(x - body.V).max() > 0.05
    with pytest.raises(ValueError, match=r"one pose"):
        fs(G)
    with pytest.raises(ValueError, match=r"V must be"):
        skinning.FrameSkinner(body.V[:-1], body.W, rows)


def test_lbs_and_dqs_agree_on_single_bone_vertices(body):
    s = body.skeleton
    th = rig.random_poses(s, 4, amplitude=0.8, seed=2)
    G = rig.forward_kinematics(s, th)
    rigid = np.isclose(body.W.max(1), 1.0)
    assert rigid.sum() > 1000
    xl, xd = skinning.lbs(body.V, body.W, G), skinning.dqs(body.V, body.W, G)
    assert np.abs(xl[:, rigid] - xd[:, rigid]).max() < 1e-12
    assert np.abs(xl[:, ~rigid] - xd[:, ~rigid]).max() > 1e-4      # and differ where blended


def test_dqs_of_one_rigid_motion_is_that_motion(body):
    """Every bone with the same rigid map: DQS must reproduce it whatever the weights."""
    rng = np.random.default_rng(3)
    R = _random_rotations(rng, 1)[0]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, -0.1, 0.2]
    G = np.broadcast_to(T, (1, body.n_bones, 4, 4)).copy()
    x = skinning.dqs(body.V, body.W, G)
    assert np.abs(x[0] - (body.V @ R.T + T[:3, 3])).max() < 1e-12


def test_dqs_antipodality_fix():
    """Two bones turned 179° and 181° about z: nearly the same rotation, opposite quaternion signs."""
    V = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.5]])
    W = np.full((2, 2), 0.5)
    G = np.tile(np.eye(4), (1, 2, 1, 1))
    for j, deg in enumerate((179.0, 181.0)):
        G[0, j, :3, :3] = rig.rodrigues(np.radians(deg) * np.array([0.0, 0.0, 1.0]))
    q = skinning.dual_quaternions(G)[0, :, :4]
    assert q[0] @ q[1] < 0                                    # the trap is set
    x = skinning.dqs(V, W, G)[0]
    assert np.allclose(x, [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.5]], atol=1e-12)   # 180° about z


def test_rotation_quaternions_round_trip_including_half_turns():
    rng = np.random.default_rng(4)
    R = _random_rotations(rng, 200)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = np.r_[R, rig.rodrigues(np.pi * axes), rig.rodrigues((np.pi - 1e-9) * axes), np.eye(3)[None]]
    q = skinning.rotation_quaternions(R)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.abs(_quat_matrix(q) - R).max() < 1e-12


def test_dqs_preserves_volume_better_than_lbs_at_a_twisted_elbow():
    """Candy wrapper: twist the bar's lower bone 90° about its own axis (θ_y)."""
    c = bar(length=0.4, radius=0.05, resolution=32)
    s = c.skeleton
    th = rig.rest_pose(s)
    th[0, s.index("lower"), 1] = np.pi / 2
    G = rig.forward_kinematics(s, th)
    v0 = _volume(c.V, c.F)
    v_lbs = _volume(skinning.lbs(c.V, c.W, G)[0], c.F)
    v_dqs = _volume(skinning.dqs(c.V, c.W, G)[0], c.F)
    loss_lbs, loss_dqs = 1 - v_lbs / v0, 1 - v_dqs / v0
    # measured: LBS loses 6.4 % of the volume, DQS 0.006 % (at 180°: 13 % vs 0.3 %)
    assert loss_lbs > 0.03
    assert abs(loss_dqs) < 0.1 * loss_lbs
    # at the joint the LBS section shrinks by cos(45°) (half-way blend), DQS keeps the radius
    mid = np.abs(c.V[:, 0] - 0.2) < 1e-9
    r_lbs = np.linalg.norm(skinning.lbs(c.V, c.W, G)[0, mid, 1:], axis=1)
    r_dqs = np.linalg.norm(skinning.dqs(c.V, c.W, G)[0, mid, 1:], axis=1)
    assert np.allclose(r_lbs, 0.05 * np.cos(np.pi / 4), rtol=1e-9)
    assert np.allclose(r_dqs, 0.05, rtol=1e-9)


def test_skinning_vectorised_over_poses(body):
    s = body.skeleton
    G = rig.forward_kinematics(s, rig.random_poses(s, 3, amplitude=0.7, seed=5))
    xl, xd = skinning.lbs(body.V, body.W, G), skinning.dqs(body.V, body.W, G, max_block=10 ** 5)
    for p in range(3):
        assert np.array_equal(xl[p], skinning.lbs(body.V, body.W, G[p:p + 1])[0])
        assert np.abs(xd[p] - skinning.dqs(body.V, body.W, G[p:p + 1])[0]).max() < 1e-14


def test_sparse_influences_sorted_dominant_first():
    W = np.array([[0.2, 0.0, 0.8], [1.0, 0.0, 0.0], [0.3, 0.3, 0.4]])
    bones, w = skinning.sparse_influences(W)
    assert bones.shape == (3, 3)
    assert bones[0, 0] == 2 and bones[1, 0] == 0 and bones[2, 0] == 2
    assert np.allclose(w.sum(1), 1.0) and np.all(np.diff(w, axis=1) <= 0)


def test_skinning_shape_and_rigidity_errors():
    c = bar()
    G = rig.forward_kinematics(c.skeleton, rig.rest_pose(c.skeleton))
    with pytest.raises(ValueError, match=r"G\[None\]"):
        skinning.lbs(c.V, c.W, G[0])
    with pytest.raises(ValueError, match="W must be"):
        skinning.lbs(c.V, c.W[:, :1], G)
    with pytest.raises(ValueError, match="V must be"):
        skinning.dqs(c.V[:-1], c.W, G)
    S = G.copy()
    S[0, 1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="rigid"):
        skinning.dqs(c.V, c.W, S)


def test_polar_rotations_newton_matches_svd_and_refuses_reflections():
    from tetmesh.skinning import polar_rotations
    rng = np.random.default_rng(0)
    M = np.eye(3) + 0.3 * rng.normal(size=(2, 50, 3, 3))
    M = M[np.linalg.det(M) > 0][None]
    R = polar_rotations(M, method="newton")
    assert np.abs(R - polar_rotations(M)).max() < 1e-10
    assert np.abs(np.einsum("...ji,...jk->...ik", R, R) - np.eye(3)).max() < 1e-10
    S = np.einsum("...ji,...jk->...ik", R, M)
    assert np.abs(S - np.swapaxes(S, -1, -2)).max() < 1e-10          # A = R S, S symmetric
    with pytest.raises(ValueError, match="det <= 0"):
        polar_rotations(np.diag([1.0, 1.0, -1.0])[None], method="newton")
    with pytest.raises(ValueError, match="did not converge in 2 steps"):   # a near-singular blend
        polar_rotations(np.diag([1.0, 1.0, 1e-6])[None], method="newton", max_iters=2)
    with pytest.raises(ValueError, match="'svd' or 'newton'"):
        polar_rotations(M, method="qr")


def test_polar_rotation_derivative_matches_finite_differences():
    from tetmesh.skinning import polar_rotation_derivative, polar_rotations
    rng = np.random.default_rng(3)
    A = np.eye(3) + 0.4 * rng.normal(size=(20, 3, 3))
    A = A[np.linalg.det(A) > 0]
    dA = rng.normal(size=(2,) + A.shape)
    w = polar_rotation_derivative(A, dA)
    R = polar_rotations(A)
    eps = 1e-6
    dR = (polar_rotations(A + eps * dA) - polar_rotations(A - eps * dA)) / (2 * eps)   # (2, N, 3, 3)
    RtdR = np.einsum("nji,cnjk->cnik", R, dR)                                          # = [w]x
    fd = np.stack([RtdR[..., 2, 1], RtdR[..., 0, 2], RtdR[..., 1, 0]], -1)
    assert np.abs(fd).max() > 1e-2                                                    # not trivial
    assert np.abs(w - fd).max() < 1e-6 * np.abs(fd).max()


def test_local_displacement_derivative_matches_finite_differences():
    """D = R(A)^T d along A + t dA, d + t dd (affine (N, 3, 4) transforms, as skinning gives)."""
    from tetmesh.skinning import local_displacement_derivative, polar_rotations
    rng = np.random.default_rng(4)
    A = np.concatenate([np.eye(3) + 0.3 * rng.normal(size=(16, 3, 3)), rng.normal(size=(16, 3, 1))], -1)
    A = A[np.linalg.det(A[..., :3]) > 0]
    dA, d = rng.normal(size=(3,) + A.shape), rng.normal(size=(len(A), 3))
    dd = rng.normal(size=(3, len(A), 3))
    J = local_displacement_derivative(A, dA, d, dd)
    eps = 1e-6
    D = lambda t: np.einsum("cnji,cnj->cni", polar_rotations(A + t * dA), d + t * dd)
    fd = (D(eps) - D(-eps)) / (2 * eps)
    assert J.shape == (3, len(A), 3) and np.abs(fd).max() > 1e-1              # not trivial
    assert np.abs(J - fd).max() < 1e-6 * np.abs(fd).max()
