"""Motion frames checked before any solve, on a coarse MakeHuman arm and the real CMU clips."""
import json
import tomllib

import h5py
import numpy as np
import pytest

from pipelines import motion_check, poses
from pipelines.bvh import read_bvh
from pipelines.learn import motion_data
from pipelines.motion_check import MotionCheckError, checked_motion, frame_steps
from pipelines.retarget import retarget_bvh
from pipelines.samples import load_model, simulate_segment, skin_penetration
from tetmesh.scene import SCENE_DIR, parse

JACKS, BOXING = "cmu_13_30_jumping_jacks", "cmu_13_18_boxing"


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    """The arm scene at a coarse resolution (a few thousand tets)."""
    data = tomllib.loads((SCENE_DIR / "arm.toml").read_text())
    data["mesh"]["max_volume"] = 3e-5
    scene = parse(data, "arm_coarse")
    return scene, load_model(scene, tmp_path_factory.mktemp("arm"))


def clip(skel, name, seconds=2.0, **kw):
    path = next(d / f"{name}.bvh" for d in poses.motion_dirs() if (d / f"{name}.bvh").exists())
    return retarget_bvh(read_bvh(path), skel, fps=30, seconds=seconds, **kw)


def test_tpose_played_as_frame_0_is_refused_by_frame_number(arm):
    scene, model = arm
    with pytest.raises(MotionCheckError, match=r"up to 0\.\d+ m in one frame \(frame 1;.*max_frame_step"):
        checked_motion(model, scene, clip(model.skeleton, BOXING, seconds=0.5, start=0))
    m, corr = checked_motion(model, scene, clip(model.skeleton, BOXING))
    assert corr is None and frame_steps(model, m).max() <= scene.dynamics.max_frame_step


def test_jumping_jacks_are_separated_to_the_limit_by_a_small_ramped_rotation(arm):
    scene, model = arm
    limit = scene.poses.max_skin_penetration
    m = clip(model.skeleton, JACKS)
    before = skin_penetration(model, m.theta)
    assert before.max() > 1.5 * limit                 # the retargeted clip drives the arm into the torso
    fixed, corr = checked_motion(model, scene, m)
    after = skin_penetration(model, fixed.theta)
    assert after.max() <= limit * (1 + 1e-6)
    changed = np.flatnonzero(np.abs(fixed.theta - m.theta).max(axis=(1, 2)) > 0)
    assert list(changed) == list(corr.frames)
    # only the moving side's top bone turns, a few degrees, and only near the frames that needed it
    moved = np.flatnonzero(np.abs(fixed.theta - m.theta).max(axis=(0, 2)) > 0)
    assert [model.skeleton.names[b] for b in moved] == ["upperarm_l"]
    assert 0 < np.degrees(corr.max_angle) < 15
    w = int(round(motion_check.RAMP_SECONDS * m.fps))
    near = np.flatnonzero(before > limit)
    assert all(np.abs(near - f).min() <= w for f in changed)
    # the ramp adds no jump
    assert frame_steps(model, fixed).max() <= frame_steps(model, m).max() + 0.01


def test_a_frame_no_rotation_separates_is_refused_by_number(arm, monkeypatch):
    scene, model = arm
    monkeypatch.setattr(motion_check, "MAX_ANGLE", 1e-3)
    with pytest.raises(MotionCheckError, match=r"at frames \[\d+.*upperarm_l.*max_skin_penetration"):
        checked_motion(model, scene, clip(model.skeleton, JACKS))


def test_a_motion_shorter_than_two_frames_is_named(arm, tmp_path):
    scene, model = arm
    one = clip(model.skeleton, BOXING, seconds=1 / 30)
    assert len(one.theta) == 1
    with pytest.raises(MotionCheckError, match="at least two"):
        checked_motion(model, scene, one)
    p = tmp_path / "dynamics.h5"
    with h5py.File(p, "w") as f:
        f.attrs["fps"] = 30.0
        f.attrs["truncated_motions"] = json.dumps({BOXING: {"frames": 1, "of": 60, "reason": "frame 1: stalled"}})
        g = f.create_group(BOXING)
        for k, shape in (("theta", (1, 2, 3)), ("x_skin", (1, 4, 3)), ("x_D", (1, 4, 3)), ("t", (1,))):
            g[k] = np.zeros(shape)
    with pytest.raises(ValueError, match=rf"{BOXING}.*1 frame.*frames 0-0 of 60.*stalled.*at least two"):
        motion_data(p, BOXING)


@pytest.mark.parametrize("name", [JACKS, BOXING])
def test_first_frames_of_both_clips_converge(arm, name):
    scene, model = arm
    m, _ = checked_motion(model, scene, clip(model.skeleton, name, seconds=0.5))
    X, st, _ = simulate_segment(model, m.theta[:4], m.fps, None, m.root_translation[:4])
    assert all(st["converged"]) and np.isfinite(X).all()
    assert max(st["iterations"][1:]) > 0          # the frames really moved the flesh


def test_a_segment_is_the_same_on_one_and_two_threads(arm):
    """Nothing that decides ground truth depends on threads or timing: the same frames give
    the same iterations and positions to 1e-12 of the motion (threads reorder sums)."""
    import numba
    from threadpoolctl import threadpool_limits
    scene, model = arm
    m, _ = checked_motion(model, scene, clip(model.skeleton, JACKS, seconds=0.5))
    runs = []
    for threads in (1, 2):
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        with threadpool_limits(threads):
            runs.append(simulate_segment(model, m.theta[:4], m.fps, None, m.root_translation[:4]))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    (X1, s1, _), (X2, s2, _) = runs
    assert s1["iterations"] == s2["iterations"] and all(s1["converged"])
    travel = np.abs(X1[-1] - X1[0]).max()
    assert travel > 1e-3 and np.abs(X1 - X2).max() <= 1e-12 * max(travel, 1.0) + 1e-12
