import numpy as np
import pytest

from pipelines import poses
from pipelines.bvh import BvhClip, BvhError, read_bvh, world_transforms
from pipelines.retarget import (BVH_TO_ZUP, CMU_IGNORED, CMU_TO_GAME_ENGINE, RetargetError,
                                retarget_bvh)
from tetmesh.character import load_anny
from tetmesh.rig import forward_kinematics, posed_joints, within_limits

CLIPS = ["cmu_13_30_jumping_jacks", "cmu_13_18_boxing"]


def clip_path(name):
    return next(d / f"{name}.bvh" for d in poses.motion_dirs() if (d / f"{name}.bvh").exists())


@pytest.fixture(scope="module")
def rig():
    return load_anny("game_engine").skeleton


@pytest.fixture(scope="module")
def jacks():
    return read_bvh(clip_path(CLIPS[0]))


@pytest.mark.parametrize("name", CLIPS)
def test_reader_on_shipped_clips(name):
    c = read_bvh(clip_path(name))
    assert c.n_frames == 900 and len(c.names) == 31 and c.motion.shape == (900, 96)
    assert abs(c.frame_time - 1 / 120) < 1e-6
    assert c.names[:3] == ("Hips", "LHipJoint", "LeftUpLeg") and c.names[-1] == "RThumb"
    assert c.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")


def test_reader_matches_bvhio(jacks):
    import bvhio
    root = bvhio.readAsHierarchy(str(clip_path(CLIPS[0])))
    _, pos = world_transforms(jacks)
    for f in (0, 333, 899):
        root.loadPose(f)
        for name in ("LeftHand", "Head", "RightToeBase"):
            ref = np.array(root.filter(name)[0].PositionWorld)
            np.testing.assert_allclose(pos[f, jacks.names.index(name)], ref, atol=2e-4)


def test_nan_angle_names_frame_and_joint(tmp_path, jacks):
    lines = clip_path(CLIPS[0]).read_text().splitlines()
    first = lines.index("MOTION") + 3
    col = int(jacks.channel_index()[jacks.names.index("LeftArm")]) + 1
    vals = lines[first + 4].split()
    vals[col] = "nan"
    lines[first + 4] = " ".join(vals)
    p = tmp_path / "bad.bvh"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(BvhError, match=r"frame 5, joint 'LeftArm'"):
        read_bvh(p)


def test_unknown_joints_are_named(jacks, rig):
    with pytest.raises(RetargetError, match="LHipJoint.*RThumb"):
        retarget_bvh(jacks, rig, ignore=())
    with pytest.raises(RetargetError, match="LThumb"):
        retarget_bvh(jacks, rig, ignore=tuple(n for n in CMU_IGNORED if n != "LThumb"))


@pytest.mark.parametrize("name", CLIPS)
def test_retargeted_clip_is_finite_and_within_limits(name, rig):
    m = retarget_bvh(read_bvh(clip_path(name)), rig, fps=30)
    assert m.theta.shape == (225, rig.n_bones, 3) and np.isfinite(m.theta).all()
    assert within_limits(rig, m.theta).all()
    mapped = [rig.index(b) for b in CMU_TO_GAME_ENGINE.values()]
    assert np.abs(m.theta[:, mapped]).max(axis=(0, 2)).min() > 0        # every mapped bone moves
    assert m.clamped < 0.2
    assert set(m.unmapped) == set(CMU_IGNORED)
    assert np.abs(m.root_translation).max() < 0.5                        # metres, not BVH units


def test_resampling_hits_source_frames(jacks, rig):
    m120 = retarget_bvh(jacks, rig, clamp=False)
    m30 = retarget_bvh(jacks, rig, fps=30, clamp=False)
    assert m120.theta.shape[0] == 899                       # the reference frame is not played
    # "Frame Time: .0083333" is 1/120 rounded: frame 4k sits 4.8e-7·k frames off the source frame
    np.testing.assert_allclose(m30.theta, m120.theta[::4], atol=1e-3)
    assert np.abs(m30.theta - m120.theta[1::4]).max() > 10 * np.abs(m30.theta - m120.theta[::4]).max()


def test_tpose_reference_maps_to_arms_out_and_raw_deltas_to_zero(jacks, rig):
    m = retarget_bvh(jacks, rig, fps=120, seconds=0.1, start=0, clamp=False)
    h, t = posed_joints(rig, forward_kinematics(rig, m.theta[:1]))
    k = rig.index("upperarm_l")
    d = (t - h)[0, k] / np.linalg.norm((t - h)[0, k])
    assert d[0] > 0.95                                # T-pose: the arm points out along +x
    raw = retarget_bvh(jacks, rig, fps=120, seconds=0.1, start=0, align_rest=False, clamp=False)
    np.testing.assert_allclose(raw.theta[0], 0.0, atol=1e-12)


@pytest.mark.parametrize("name", CLIPS)
def test_clips_start_at_their_first_real_frame(name, rig):
    """The CMU reference T-pose aligns the skeletons but is not motion frame 0: the default
    motion is the reference-included one shifted by one source frame, translation from there."""
    clip = read_bvh(clip_path(name))
    both = retarget_bvh(clip, rig, seconds=0.3, start=0, clamp=False)     # at the clip's own rate
    m = retarget_bvh(clip, rig, seconds=0.2, clamp=False)
    np.testing.assert_allclose(m.theta, both.theta[1:len(m.theta) + 1], atol=1e-9)
    np.testing.assert_allclose(m.root_translation, both.root_translation[1:len(m.theta) + 1]
                               - both.root_translation[1], atol=1e-9)
    with pytest.raises(RetargetError, match="frames of the clip"):
        retarget_bvh(clip, rig, start=clip.n_frames)


@pytest.mark.parametrize("name", CLIPS)
def test_retargeted_clips_have_no_jump(name, rig):
    """Per-frame world motion of the left shoulder and elbow and the chest (what the arm
    region's kinematic nodes follow) at 30 fps stays below 0.1 m, the default [dynamics]
    max_frame_step; with the T-pose as frame 0 it is 0.19 m or more."""
    upper = [rig.index(b) for b in ("clavicle_l", "upperarm_l", "spine_02", "spine_03")]

    def step(m):
        h, t = posed_joints(rig, forward_kinematics(rig, m.theta, m.root_translation))
        return np.linalg.norm(np.diff(t[:, upper], axis=0), axis=2).max()

    clip = read_bvh(clip_path(name))
    assert step(retarget_bvh(clip, rig, fps=30, seconds=2.0)) < 0.1
    assert step(retarget_bvh(clip, rig, fps=30, seconds=2.0, start=0)) > 0.19


CHAIN = [("Hips", "pelvis", None), ("LowerBack", "spine_01", "Hips"), ("Spine", "spine_02", "LowerBack"),
         ("Spine1", "spine_03", "Spine"), ("Neck", "neck_01", "Spine1"), ("Head", "head", "Neck"),
         ("LeftShoulder", "clavicle_l", "Spine1"), ("LeftArm", "upperarm_l", "LeftShoulder"),
         ("LeftForeArm", "lowerarm_l", "LeftArm"), ("LeftHand", "hand_l", "LeftForeArm")]


def rig_as_bvh(rig, arm_deg=0.0) -> BvhClip:
    """The target rig's own rest pose written as a BVH clip (Y-up), frame 1 rotating LeftArm."""
    names = [c[0] for c in CHAIN]
    bone = {c[0]: rig.index(c[1]) for c in CHAIN}
    pos = {}
    for J, _, P in CHAIN:
        b = bone[J]
        if P is None:
            pos[J] = rig.heads[b]
            continue
        pb = bone[P]
        kids = [c[0] for c in CHAIN if c[2] == P]
        axis = rig.tails[pb] - rig.heads[pb]
        cos = lambda k: (rig.heads[bone[k]] - rig.heads[pb]) @ axis / np.linalg.norm(rig.heads[bone[k]] - rig.heads[pb])
        cont = max(kids, key=cos)
        pos[J] = pos[P] + (axis if J == cont else rig.heads[b] - rig.heads[pb])
    Ct = BVH_TO_ZUP.T
    offs = np.array([Ct @ (pos[J] - (pos[P] if P else 0)) for J, _, P in CHAIN])
    ends = np.full((len(CHAIN), 3), np.nan)
    for i, (J, _, _) in enumerate(CHAIN):
        if not any(c[2] == J for c in CHAIN):
            ends[i] = Ct @ (rig.tails[bone[J]] - rig.heads[bone[J]])
    chans = tuple(("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation") if P is None
                  else ("Zrotation", "Yrotation", "Xrotation") for _, _, P in CHAIN)
    motion = np.zeros((2, 6 + 3 * (len(CHAIN) - 1)))
    motion[:, :3] = Ct @ pos["Hips"]
    la = 6 + 3 * (names.index("LeftArm") - 1)
    motion[1, la], motion[1, la + 1] = arm_deg, 0.5 * arm_deg
    parents = np.array([names.index(P) if P else -1 for _, _, P in CHAIN])
    return BvhClip(tuple(names), parents, offs, ends, chans, motion, 1 / 30)


def test_rig_rest_written_as_bvh_retargets_to_zero_pose(rig):
    clip = rig_as_bvh(rig, arm_deg=40.0)
    mapping = {J: b for J, b, _ in CHAIN}
    m = retarget_bvh(clip, rig, mapping=mapping, ignore=(), start=0, clamp=False)
    np.testing.assert_allclose(m.theta[0], 0.0, atol=1e-9)
    # frame 1: the target arm points where the source arm points
    GR, Gt = world_transforms(clip)
    h, t = posed_joints(rig, forward_kinematics(rig, m.theta[1:]))
    for J, b in (("LeftArm", "upperarm_l"), ("LeftForeArm", "lowerarm_l")):
        j = clip.names.index(J)
        src = BVH_TO_ZUP @ (Gt[1, j + 1] - Gt[1, j])
        k = rig.index(b)
        dst = t[0, k] - h[0, k]
        cosang = src @ dst / np.linalg.norm(src) / np.linalg.norm(dst)
        assert cosang > 1 - 1e-9
    assert np.abs(m.theta[1]).max() > 0.3


def test_motion_resolver_reads_the_scene_motions(rig):
    m = poses.motion("cmu_13_18_boxing", rig, fps=30, seconds=2.0)
    assert m.theta.shape == (60, rig.n_bones, 3) and m.fps == 30


def test_rotations_are_resampled_along_the_geodesic_and_held_past_the_end():
    from pipelines.retarget import resample_rotations
    from tetmesh.rig import euler_xyz
    R = np.stack([euler_xyz(np.array([0.0, 0.0, 0.0])), euler_xyz(np.array([0.0, 0.0, 2.0]))])[:, None]
    out = resample_rotations(R, 1.0, 4.0, 6)                       # t = 0, 1/4, ..., 1, and 5/4 (held)
    angles = np.arctan2(out[:, 0, 1, 0], out[:, 0, 0, 0])
    np.testing.assert_allclose(angles, [0.0, 0.5, 1.0, 1.5, 2.0, 2.0], atol=1e-12)   # nlerp: 0.43 at t = 1/4
