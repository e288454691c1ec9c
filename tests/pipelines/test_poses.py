import numpy as np
import pytest

import pipeline_fakes as fakes
from pipelines import keyframes, poses, walkcycle
from pipelines.motion import MotionError
from tetmesh.character import load_anny
from tetmesh.rig import euler_xyz, forward_kinematics, posed_joints, within_limits
from pipelines.retarget import euler_xyz_angles


@pytest.fixture(scope="module")
def rig():
    return load_anny("game_engine").skeleton


def test_random_poses_seeded_within_limits(rig):
    a = poses.random_poses(rig, 50, joints=("upperarm_l", "lowerarm_l"), seed=1)
    assert np.array_equal(a, poses.random_poses(rig, 50, joints=("upperarm_l", "lowerarm_l"), seed=1))
    assert not np.array_equal(a, poses.random_poses(rig, 50, joints=("upperarm_l", "lowerarm_l"), seed=2))
    assert within_limits(rig, a).all()
    moved = np.flatnonzero(np.abs(a).max(axis=(0, 2)) > 0)
    assert [rig.names[j] for j in moved] == sorted(["upperarm_l", "lowerarm_l"], key=rig.names.index)
    # the samples fill the range, not a corner of it
    k = rig.index("upperarm_l")
    span = a[:, k].max(0) - a[:, k].min(0)
    assert (span > 0.8 * np.diff(rig.limits[k], axis=1)[:, 0]).all()


KF = """rig game_engine
duration 1.0
interpolation cubic
loop true
0.0 upperarm_l 0 0 0
0.25 upperarm_l 10 0 -40
0.5 upperarm_l 0 0 -80
0.75 upperarm_l -10 0 -40
0.0 @root 0 0 0
0.5 @root 0 0 0.1
"""


def test_keyframe_round_trip_and_interpolation(rig):
    kf = keyframes.parse_keyframes(KF)
    again = keyframes.parse_keyframes(keyframes.format_keyframes(kf))
    assert again.tracks.keys() == kf.tracks.keys() and (again.duration, again.loop) == (1.0, True)
    for b in kf.tracks:
        np.testing.assert_array_equal(again.tracks[b][0], kf.tracks[b][0])
        np.testing.assert_array_equal(again.tracks[b][1], kf.tracks[b][1])
    m = keyframes.sample_keyframes(kf, rig, fps=8, seconds=2.0, name="t", rig="game_engine")
    k = rig.index("upperarm_l")
    assert m.theta.shape == (16, rig.n_bones, 3)
    np.testing.assert_allclose(np.degrees(m.theta[[0, 2, 4, 6], k, 2]), [0, -40, -80, -40], atol=1e-9)
    np.testing.assert_allclose(m.theta[8:], m.theta[:8], atol=1e-12)       # loops with period 1 s
    np.testing.assert_allclose(m.root_translation[4], [0, 0, 0.1])
    lin = keyframes.parse_keyframes(KF.replace("cubic", "linear"))
    ml = keyframes.sample_keyframes(lin, rig, fps=8)
    np.testing.assert_allclose(np.degrees(ml.theta[1, k, 2]), -20.0)       # halfway between keys


def test_keyframe_errors_name_the_problem(rig):
    with pytest.raises(MotionError, match="elbow_left"):
        keyframes.sample_keyframes(keyframes.parse_keyframes("duration 1\n0 elbow_left 0 0 0\n"), rig, fps=10)
    with pytest.raises(MotionError, match=r":2: NaN/inf .*upperarm_l"):
        keyframes.parse_keyframes("duration 1\n0 upperarm_l nan 0 0\n")
    with pytest.raises(MotionError, match="duration"):
        keyframes.parse_keyframes("0 upperarm_l 0 0 0\n")


@pytest.mark.parametrize("name", ["jumping_jacks", "shadow_boxing"])
def test_shipped_keyframed_motions(rig, name):
    m = poses.motion(name, rig, fps=30, seconds=2.0)
    assert m.theta.shape == (60, rig.n_bones, 3) and within_limits(rig, m.theta).all()
    h, t = posed_joints(rig, forward_kinematics(rig, m.theta, m.root_translation))
    k = rig.index("upperarm_l")
    d = (t - h)[:, k] / np.linalg.norm((t - h)[:, k], axis=1)[:, None]
    assert np.degrees(np.arccos(np.clip(d @ d.T, -1, 1))).max() > 60     # the arm really moves


def test_walkcycle_maps_bones_and_reports_ik(rig):
    path = walkcycle.walkcycle_files()[0]
    m = poses.motion(path.stem, rig, fps=30, seconds=3.0)
    assert m.theta.shape == (90, rig.n_bones, 3) and np.isfinite(m.theta).all()
    assert {"left_hand_ik", "right_foot_ik"} <= set(m.unmapped)
    assert np.abs(m.theta[:, rig.index("spine_02")]).max() > 0.01          # the torso sways
    assert np.abs(m.root_translation).max() < 0.1                           # looped in place


def test_sweep_and_training_poses():
    sk = fakes.skeleton()
    m = poses.sweep(sk, fps=30, seconds=2.0)
    assert within_limits(sk, m.theta).all() and np.abs(m.theta[:, 1]).max() > 0.3
    from tetmesh.scene import parse
    sc = parse({"name": "s", "poses": {"random": 5, "joints": ["lower"], "motions": ["sweep"]},
                "dynamics": {"fps": 10.0}})
    assert poses.training_poses(sc, sk).shape == (5 + 20, 2, 3)


def test_rejected_random_poses_are_replaced_by_later_draws_of_the_seed():
    sk = fakes.skeleton()
    from tetmesh.scene import parse
    sc = parse({"name": "s", "poses": {"random": 6, "joints": ["lower"]}})
    plain = poses.training_poses(sc, sk)
    pool = poses.random_poses(sk, 60, ["lower"], 1.0, 0)
    assert np.array_equal(pool[:6], plain)                       # the draws are prefix-stable
    accept = lambda th: th[:, 1, 0] > 0.0                        # keep one sign of one angle
    kept = poses.training_poses(sc, sk, accept=accept)
    assert kept.shape == plain.shape and accept(kept).all()
    assert np.array_equal(kept, pool[accept(pool)][:6])          # the first accepted draws, in order
    tested = []
    poses.training_poses(sc, sk, accept=lambda th: tested.extend(map(bytes, th)) or accept(th))
    assert len(tested) > 6 and len(set(tested)) == len(tested)   # more than one round, each draw tested once
    with pytest.raises(ValueError, match="max_skin_penetration"):
        poses.training_poses(sc, sk, accept=lambda th: np.zeros(len(th), bool))


def test_unknown_motion_lists_available(rig):
    with pytest.raises(MotionError, match="jumping_jacks"):
        poses.motion("no_such_motion", rig, fps=30)


def test_euler_angles_invert_rig_convention():
    th = np.random.default_rng(0).uniform(-1.5, 1.5, size=(200, 3))
    np.testing.assert_allclose(euler_xyz_angles(euler_xyz(th)), th, atol=1e-10)
