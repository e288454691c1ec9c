import json

import numpy as np
import pytest

from tetmesh import rig
from tetmesh.character import anny_data_dir, load_anny
from tetmesh.procedural import bar


@pytest.fixture(scope="module")
def ge():
    return load_anny("game_engine").skeleton


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_frames_are_rotations_with_y_along_the_bone(ge):
    B = ge.frames
    assert np.allclose(np.swapaxes(B, 1, 2) @ B, np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(B), 1.0)
    assert np.allclose(B[:, :, 1], _unit(ge.tails - ge.heads), atol=1e-12)


def test_roll_turns_x_and_z_about_the_bone():
    h, t = np.zeros((2, 3)), np.array([[0.3, 0.4, 0.5]] * 2)
    B = rig.bone_frames(h, t, np.array([0.0, 0.7]))
    assert np.allclose(B[0, :, 1], B[1, :, 1])
    assert np.isclose(B[0, :, 0] @ B[1, :, 0], np.cos(0.7))
    # a bone along −Y: the degenerate case is a proper rotation too
    Bd = rig.bone_frames(np.zeros((1, 3)), np.array([[0.0, -1.0, 0.0]]), np.zeros(1))[0]
    assert np.allclose(Bd[:, 1], [0, -1, 0]) and np.isclose(np.linalg.det(Bd), 1.0)


def test_euler_xyz_is_z_after_y_after_x():
    th = np.array([0.3, -0.7, 1.1])
    Rx, Ry, Rz = (rig.rodrigues(th[i] * np.eye(3)[i]) for i in range(3))
    assert np.allclose(rig.euler_xyz(th), Rz @ Ry @ Rx, atol=1e-14)


def test_fk_at_rest_is_identity(ge):
    G = rig.forward_kinematics(ge, rig.rest_pose(ge))
    assert G.shape == (1, ge.n_bones, 4, 4)
    assert np.abs(G - np.eye(4)).max() < 1e-14


def test_fk_bends_the_bar_elbow_by_hand():
    skel = bar(length=0.4).skeleton
    th = rig.rest_pose(skel)
    th[0, skel.index("lower"), 0] = np.pi / 2          # +x moves the tail toward the bone's +z (= world +z)
    G = rig.forward_kinematics(skel, th)
    heads, tails = rig.posed_joints(skel, G)
    assert np.allclose(heads[0, 1], [0.2, 0.0, 0.0], atol=1e-14)
    assert np.allclose(tails[0, 1], [0.2, 0.0, 0.2], atol=1e-14)
    assert np.allclose(tails[0, 0], skel.tails[0])     # the parent does not move


def test_fk_moves_descendants_rigidly_and_keeps_lengths(ge):
    rng = np.random.default_rng(1)
    th = np.zeros((1, ge.n_bones, 3))
    j = ge.index("upperarm_l")
    th[0, j] = [0.6, -0.4, 0.9]
    G = rig.forward_kinematics(ge, th)
    heads, tails = rig.posed_joints(ge, G)
    sub = ge.descendants(["upperarm_l"])
    others = np.setdiff1d(np.arange(ge.n_bones), sub)
    assert len(sub) == 18                           # arm, forearm, hand, 15 finger bones
    assert np.abs(G[0, others] - np.eye(4)).max() < 1e-14
    assert np.allclose(G[0, sub], G[0, j], atol=1e-14)   # one rigid map for the whole subtree
    P0 = np.r_[ge.heads[sub], ge.tails[sub]]
    P1 = np.r_[heads[0, sub], tails[0, sub]]
    d0 = np.linalg.norm(P0[:, None] - P0[None], axis=-1)
    d1 = np.linalg.norm(P1[:, None] - P1[None], axis=-1)
    assert np.abs(d0 - d1).max() < 1e-12
    assert np.abs(P1 - P0).max() > 0.1              # and they did move
    assert np.allclose(heads[0, j], ge.heads[j], atol=1e-14)  # about the joint

    # a random pose of every bone keeps every bone length and joint connection
    th = rng.uniform(-1, 1, (3, ge.n_bones, 3))
    heads, tails = rig.posed_joints(ge, rig.forward_kinematics(ge, th))
    assert np.allclose(np.linalg.norm(tails - heads, axis=-1), ge.lengths, atol=1e-12)
    child = np.flatnonzero(ge.parents >= 0)
    # a child's head moves with its parent's transform (it sits in the parent's frame)
    Gp = rig.forward_kinematics(ge, th)[:, ge.parents[child]]
    expect = np.einsum("pbij,bj->pbi", Gp[..., :3, :3], ge.heads[child]) + Gp[..., :3, 3]
    assert np.allclose(heads[:, child], expect, atol=1e-12)


def test_fk_vectorised_over_poses_matches_single_poses(ge):
    th = np.random.default_rng(2).uniform(-0.8, 0.8, (5, ge.n_bones, 3))
    tr = np.random.default_rng(3).normal(size=(5, 3))
    G = rig.forward_kinematics(ge, th, tr)
    for p in range(5):
        assert np.array_equal(G[p], rig.forward_kinematics(ge, th[p:p + 1], tr[p:p + 1])[0])


def test_root_translation_translates_everything(ge):
    th = np.random.default_rng(4).uniform(-0.5, 0.5, (2, ge.n_bones, 3))
    t = np.array([[0.1, -0.2, 0.3], [1.0, 2.0, 3.0]])
    G0, G1 = rig.forward_kinematics(ge, th), rig.forward_kinematics(ge, th, t)
    assert np.allclose(G1[..., :3, :3], G0[..., :3, :3])
    assert np.allclose(G1[..., :3, 3], G0[..., :3, 3] + t[:, None], atol=1e-12)


@pytest.mark.parametrize("rig_name, arm, forearm", [("game_engine", "upperarm_l", "lowerarm_l"),
                                                    ("cmu_mb", "LeftArm", "LeftForeArm"),
                                                    ("default", "upperarm01.L", "lowerarm01.L")])
def test_t_pose_file_raises_the_arms_to_horizontal(rig_name, arm, forearm):
    """The asset's own T-pose (Blender Euler XYZ in bone frames) checks the FK convention."""
    skel = load_anny(rig_name).skeleton
    rot = json.loads((anny_data_dir() / "poses" / f"{rig_name}_fk" / "t-pose.json").read_text())
    th = rig.pose_from_angles(skel, rot["bone_rotations"])
    heads, tails = rig.posed_joints(skel, rig.forward_kinematics(skel, th))
    for name in (arm, forearm):
        j = skel.index(name)
        rest = _unit(skel.tails[j] - skel.heads[j])
        posed = _unit(tails[0, j] - heads[0, j])
        assert abs(rest[0]) < 0.7                     # A-pose: ~50° below horizontal
        assert posed[0] > np.cos(np.radians(12))      # T-pose: along +x (the left side)


@pytest.mark.parametrize("rig_name, forearm, shin", [("game_engine", "lowerarm_l", "calf_l"),
                                                     ("cmu_mb", "RightForeArm", "RightLeg"),
                                                     ("default", "lowerarm01.L", "lowerleg01.R")])
def test_hinge_limits_bend_the_anatomical_way(rig_name, forearm, shin):
    """Positive x (flexion) brings the hand toward the shoulder and swings the foot back."""
    skel = load_anny(rig_name).skeleton

    def tail_at(j, angle):
        th = rig.rest_pose(skel)
        th[0, j, 0] = angle
        return rig.posed_joints(skel, rig.forward_kinematics(skel, th))[1][0, j]

    j = skel.index(forearm)
    shoulder = skel.heads[skel.parents[j]]
    lo, hi = skel.limits[j, 0]
    assert hi > np.radians(90) and -np.radians(45) < lo < 0
    d = lambda angle: np.linalg.norm(tail_at(j, angle) - shoulder)
    assert d(hi) < d(0.0) - 0.3 * skel.lengths[j] and d(lo) > d(0.0)   # the rest elbow is bent
    k = skel.index(shin)
    lo, hi = skel.limits[k, 0]
    assert hi > np.radians(90) and -np.radians(45) < lo <= 0
    assert tail_at(k, np.radians(30))[1] - skel.tails[k, 1] > 0.4 * skel.lengths[k]   # +Y is back


def test_t_pose_is_within_the_default_limits():
    skel = load_anny("game_engine").skeleton
    rot = json.loads((anny_data_dir() / "poses" / "game_engine_fk" / "t-pose.json").read_text())
    th = rig.pose_from_angles(skel, rot["bone_rotations"])
    assert np.count_nonzero(th) == 14                   # 10 bones, 14 nonzero angles
    assert rig.within_limits(skel, th).all()


def test_clamp_to_limits(ge):
    th = np.random.default_rng(5).uniform(-4, 4, (20, ge.n_bones, 3))
    c = rig.clamp_to_limits(ge, th)
    lo, hi = ge.limits[None, ..., 0], ge.limits[None, ..., 1]
    assert np.all((c >= lo) & (c <= hi))
    inside = (th >= lo) & (th <= hi)
    assert np.array_equal(c[inside], th[inside])
    assert np.all((c[~inside] == np.broadcast_to(lo, th.shape)[~inside])
                  | (c[~inside] == np.broadcast_to(hi, th.shape)[~inside]))
    assert (~inside).sum() > 100 and rig.within_limits(ge, c).all() and not rig.within_limits(ge, th).any()


def test_random_poses_seeded_within_scaled_limits(ge):
    joints = ["upperarm_l", "lowerarm_l", "clavicle_l"]
    th = rig.random_poses(ge, 4000, joints, amplitude=0.5, seed=7)
    assert th.shape == (4000, ge.n_bones, 3)
    idx = ge.indices(joints)
    others = np.setdiff1d(np.arange(ge.n_bones), idx)
    assert np.all(th[:, others] == 0)
    lim = 0.5 * ge.limits[idx]
    assert np.all((th[:, idx] >= lim[..., 0]) & (th[:, idx] <= lim[..., 1]))
    span = lim[..., 1] - lim[..., 0]
    assert np.all(th[:, idx].min(0) < lim[..., 0] + 0.01 * span)    # fills the range
    assert np.all(th[:, idx].max(0) > lim[..., 1] - 0.01 * span)
    assert np.array_equal(th, rig.random_poses(ge, 4000, joints, amplitude=0.5, seed=7))
    assert not np.array_equal(th, rig.random_poses(ge, 4000, joints, amplitude=0.5, seed=8))


def test_random_poses_default_moves_every_bone_with_a_range(ge):
    skel = bar().skeleton
    th = rig.random_poses(skel, 50, seed=0)
    assert np.all(th[:, skel.index("upper")] == 0) and np.all(th[:, skel.index("lower")] != 0)
    th = rig.random_poses(ge, 10, seed=0)
    still = [ge.names[j] for j in range(ge.n_bones) if np.all(th[:, j] == 0)]
    assert still == ["Root", "pelvis"]                  # the global orientation stays put
    assert rig.within_limits(ge, th).all()


def test_deforming_bones_are_the_weighted_ones_and_their_ancestors_below_the_free_root(ge):
    W = np.zeros((3, ge.n_bones))
    W[0, ge.index("hand_l")] = 0.3                 # pulls in lowerarm, upperarm, clavicle, spines
    W[0, ge.index("pelvis")] = 0.7                 # free: its rotation is rigid
    W[1, ge.index("thigh_r")] = 0.19               # below the threshold
    W[1, ge.index("calf_r")] = 0.81
    W[2, ge.index("neck_01")] = 1.0
    got = rig.deforming_bones(ge, W)
    assert got == ("spine_01", "spine_02", "spine_03", "clavicle_l", "upperarm_l", "lowerarm_l", "hand_l",
                   "neck_01", "thigh_r", "calf_r")       # thigh_r as calf_r's ancestor, in rig order
    assert "thigh_r" not in rig.deforming_bones(ge, W[[0, 2]])
    assert rig.deforming_bones(ge, W, min_weight=0.9) == ("spine_01", "spine_02", "spine_03", "neck_01")
    with pytest.raises(ValueError, match="skinning weights"):
        rig.deforming_bones(ge, W[:, :5])


def test_unknown_bone_lists_close_names(ge):
    with pytest.raises(ValueError, match="upperarm_l"):
        ge.index("uperarm_l")
    with pytest.raises(ValueError, match="unknown bone"):
        rig.random_poses(ge, 3, ["no_such_bone"])


def test_bad_theta_errors(ge):
    b = ge.n_bones
    with pytest.raises(ValueError, match=r"theta\[None\]"):
        rig.forward_kinematics(ge, np.zeros((b, 3)))
    with pytest.raises(ValueError, match=r"\(P, 53, 3\)"):
        rig.forward_kinematics(ge, np.zeros((1, b - 1, 3)))
    th = np.zeros((2, b, 3))
    th[1, ge.index("hand_l"), 2] = np.nan
    with pytest.raises(ValueError, match="hand_l"):
        rig.forward_kinematics(ge, th)
    with pytest.raises(ValueError, match="root_translation"):
        rig.forward_kinematics(ge, np.zeros((2, b, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="amplitude"):
        rig.random_poses(ge, 2, amplitude=1.5)
    with pytest.raises(ValueError, match="3 Euler"):
        rig.pose_from_angles(ge, {"hand_l": [0.1, 0.2]})
    with pytest.raises(ValueError, match="hand_l"):
        rig.pose_from_angles(ge, {"hand_L": [0.1, 0.2, 0.3]})


def test_skeleton_validates_order_and_shapes():
    s = bar().skeleton
    with pytest.raises(ValueError, match="topological"):
        rig.Skeleton(names=("a", "b"), parents=np.array([1, -1]), heads=s.heads, tails=s.tails,
                     frames=s.frames, limits=s.limits)
    with pytest.raises(ValueError, match="limits"):
        rig.Skeleton(names=s.names, parents=s.parents, heads=s.heads, tails=s.tails,
                     frames=s.frames, limits=s.limits[:, :2])
    with pytest.raises(ValueError, match="zero length"):
        rig.bone_frames(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1))
