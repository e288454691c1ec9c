import numpy as np

from qnn.skin import SkinRig, euler_matrices, rotation_features
from qnn.synthetic import bar_displacements, bar_poses, bar_rig, bar_surface


def _axis(i, a):
    c, s = np.cos(a), np.sin(a)
    R = np.eye(3)
    j, k = [(1, 2), (0, 2), (0, 1)][i]
    R[j, j], R[j, k], R[k, j], R[k, k] = c, -s, s, c
    if i == 1:
        R[0, 2], R[2, 0] = s, -s
    return R


def test_euler_xyz_is_rz_ry_rx():
    t = np.array([0.3, -0.7, 1.1])
    R = euler_matrices(t)
    assert np.allclose(R, _axis(2, t[2]) @ _axis(1, t[1]) @ _axis(0, t[0]))
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_features_are_flattened_rotations_of_chosen_joints():
    th = np.random.default_rng(1).normal(size=(4, 3, 3))
    X = rotation_features(th, np.array([2, 0]))
    assert X.shape == (4, 18) and X.dtype == np.float32
    assert np.allclose(X[:, :9].reshape(4, 3, 3), euler_matrices(th[:, 2]), atol=1e-6)


def test_rigid_weights_give_rigid_transforms():
    s = bar_surface(8)
    rig = SkinRig(s.V, np.tile([0.0, 1.0], (len(s.V), 1)), np.array([-1, 0]), np.array([[0, 0, 0], [0.2, 0, 0.0]]))
    th = bar_poses(3, seed=2)
    A = rig.transforms(th)
    G = rig.bone_transforms(th)
    assert np.allclose(A, G[:, None, 1, :3, :])
    # the elbow head stays where bone 0 carries it
    head = np.append(rig.heads[1], 1.0)
    assert np.allclose(G[:, 1] @ head, G[:, 0] @ head)


def test_synthetic_map_is_nonlinear_and_vanishes_at_rest():
    s = bar_surface(12)
    assert np.abs(bar_displacements(s, np.zeros((1, 2, 3)))).max() < 1e-12
    th = bar_poses(2, seed=0)
    th[1, 1] = 2 * th[0, 1]
    d = bar_displacements(s, th)
    assert np.abs(d[0]).max() > 1e-3
    assert np.abs(d[1] - 2 * d[0]).max() > 0.2 * np.abs(d[0]).max()   # not linear in theta
    W = bar_rig(s).W
    assert np.allclose(W.sum(1), 1.0)


def test_local_frames_are_the_polar_rotation():
    from qnn.skin import local_frames
    rng = np.random.default_rng(4)
    R0 = euler_matrices(rng.uniform(-2, 2, (6, 3)))
    S0 = np.eye(3) * 0.8 + 0.1 * np.ones((3, 3))                 # symmetric positive definite
    A = np.concatenate([R0 @ S0, rng.normal(size=(6, 3, 1))], -1)  # (6, 3, 4) affine
    R = local_frames(A)
    assert np.allclose(R, R0)
    assert np.allclose(np.linalg.det(R), 1.0)
    # a blend of two rotations (LBS) is not a rotation, its frame is
    blend = 0.5 * (R0[:3] + R0[3:])
    Rb = local_frames(blend)
    assert np.abs(np.linalg.det(blend) - 1).max() > 1e-3
    assert np.allclose(Rb @ np.swapaxes(Rb, 1, 2), np.eye(3))
    S = np.swapaxes(Rb, 1, 2) @ blend
    assert np.allclose(S, np.swapaxes(S, 1, 2))
