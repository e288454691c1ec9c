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
from pipelines.model_physics import skin_penetration
from pipelines.samples import load_model, simulate_segment
from tetmesh.scene import SCENE_DIR, parse

JACKS, BOXING = "cmu_13_30_jumping_jacks", "cmu_13_18_boxing"


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    """The arm scene at a coarse resolution (a few thousand tets)."""
    data = tomllib.loads((SCENE_DIR / "arm.toml").read_text())
    data["mesh"]["max_volume"] = 3e-5
    scene, out = parse(data, "arm_coarse"), tmp_path_factory.mktemp("arm")
    return scene, load_model(scene, out), out


def clip(skel, name, seconds=2.0, **kw):
    path = next(d / f"{name}.bvh" for d in poses.motion_dirs() if (d / f"{name}.bvh").exists())
    return retarget_bvh(read_bvh(path), skel, fps=30, seconds=seconds, **kw)


def test_tpose_played_as_frame_0_is_refused_by_frame_number(arm):
    scene, model, _ = arm
    with pytest.raises(MotionCheckError, match=r"up to 0\.\d+ m in one frame \(frame 1;.*max_frame_step"):
        checked_motion(model, scene, clip(model.skeleton, BOXING, seconds=0.5, start=0))
    m, corr = checked_motion(model, scene, clip(model.skeleton, BOXING))
    assert corr is None and frame_steps(model, m).max() <= scene.dynamics.max_frame_step


def test_jumping_jacks_are_separated_to_the_limit_by_a_small_ramped_rotation(arm):
    scene, model, _ = arm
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


def test_training_frames_of_a_motion_are_the_separated_frames_the_dynamics_simulate(arm, tmp_path):
    import dataclasses
    from pipelines.stages.training import training_thetas
    scene, model, _ = arm
    sc = dataclasses.replace(scene, poses=dataclasses.replace(scene.poses, random=2, motions=(JACKS,)))
    th = training_thetas(sc, model, tmp_path)
    raw = poses.motion(JACKS, model.skeleton, fps=sc.dynamics.fps, seconds=None, joints=sc.poses.joints)
    frames = th[2:]
    assert len(frames) == len(raw.theta) and skin_penetration(model, raw.theta).max() > 1.5 * sc.poses.max_skin_penetration
    assert skin_penetration(model, frames).max() <= sc.poses.max_skin_penetration * (1 + 1e-6)
    np.testing.assert_array_equal(frames, motion_check.separated(model, sc, raw)[0].theta)


def test_the_stage_workers_filter_the_training_draws_as_this_process_does(arm, tmp_path):
    import contextlib
    import dataclasses
    from pipelines.stages.quasistatic import _depths, _Workers
    from pipelines.stages.training import training_thetas
    from pipelines.tasks import default_physics
    scene, model, out = arm
    sc = dataclasses.replace(scene, poses=dataclasses.replace(scene.poses, random=40, amplitude=1.0))
    here = training_thetas(sc, model, tmp_path / "here")
    with contextlib.ExitStack() as stack:
        workers = _Workers(stack, 2, None, out)
        there = training_thetas(sc, model, tmp_path / "there", depths=_depths(default_physics(), sc, out, workers,
                                                                            progress=False))
        assert workers._client is not None                       # the draws went to the workers
    np.testing.assert_array_equal(here, there)
    drawn = poses.random_poses(model.skeleton, 40, sc.poses.joints, 1.0, sc.poses.seed)
    assert not np.array_equal(here[:40], drawn)                  # the filter rejected some draws


def test_training_frames_no_rotation_separates_are_left_out(arm, tmp_path, monkeypatch):
    import dataclasses
    from pipelines.stages.training import training_thetas
    scene, model, _ = arm
    monkeypatch.setattr(motion_check, "MAX_ANGLE", 1e-3)         # no correction is possible
    sc = dataclasses.replace(scene, poses=dataclasses.replace(scene.poses, random=2, motions=(JACKS,)))
    raw = poses.motion(JACKS, model.skeleton, fps=sc.dynamics.fps, seconds=None, joints=sc.poses.joints)
    pen = skin_penetration(model, raw.theta)
    keep = pen <= sc.poses.max_skin_penetration
    frames = training_thetas(sc, model, tmp_path)[2:]
    assert 0 < keep.sum() < len(keep) and np.array_equal(frames, raw.theta[keep])


def test_with_whole_surface_contact_the_named_pairs_decide_the_motion_check(arm):
    # the skin's own folds (armpit, elbow crease) intersect in skinning; no shoulder rotation
    # undoes those, so the pose filter and the motion check measure the named pairs only
    import dataclasses
    scene, model, _ = arm
    ws = dataclasses.replace(scene, contact=dataclasses.replace(scene.contact, whole_surface=True))
    whole = dataclasses.replace(model, scene=ws)
    m = clip(model.skeleton, JACKS)
    np.testing.assert_array_equal(skin_penetration(whole, m.theta), skin_penetration(model, m.theta))
    a, b = checked_motion(whole, ws, m)[0], checked_motion(model, scene, m)[0]
    np.testing.assert_array_equal(a.theta, b.theta)


def test_a_frame_no_rotation_separates_is_refused_by_number(arm, monkeypatch):
    scene, model, _ = arm
    monkeypatch.setattr(motion_check, "MAX_ANGLE", 1e-3)
    with pytest.raises(MotionCheckError, match=r"at frames \[\d+.*upperarm_l.*max_skin_penetration"):
        checked_motion(model, scene, clip(model.skeleton, JACKS))


def test_a_motion_shorter_than_two_frames_is_named(arm, tmp_path):
    scene, model, _ = arm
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
    scene, model, _ = arm
    m, _ = checked_motion(model, scene, clip(model.skeleton, name, seconds=0.5))
    X, st, _ = simulate_segment(model, m.theta[:4], m.fps, None, m.root_translation[:4])
    assert all(st["converged"]) and np.isfinite(X).all()
    assert max(st["iterations"][1:]) > 0          # the frames really moved the flesh


SEGMENT = """
import sys, tomllib, numpy as np
from pipelines import poses
from pipelines.motion_check import checked_motion
from pipelines.samples import load_model, simulate_segment
from tetmesh.scene import SCENE_DIR, parse
data = tomllib.loads((SCENE_DIR / "arm.toml").read_text())
data["mesh"]["max_volume"] = 3e-5
scene = parse(data, "arm_coarse")
model = load_model(scene, sys.argv[1])
m, _ = checked_motion(model, scene, poses.motion("cmu_13_30_jumping_jacks", model.skeleton, fps=30, seconds=0.2))
X, st, _ = simulate_segment(model, m.theta[:2], m.fps, None, m.root_translation[:2])
np.savez(sys.argv[2], X=X, iterations=np.array(st["iterations"]), converged=np.array(st["converged"]))
"""


def test_a_segment_is_the_same_on_one_and_two_threads(arm, tmp_path):
    """Nothing that decides ground truth depends on threads or timing: the same frames solved
    in processes with 1 and 2 threads (numba, MKL, BLAS) give the same Newton iterations and
    positions to 1e-12 of the motion (threads reorder sums)."""
    import os
    import subprocess
    import sys
    scene, model, out_dir = arm
    runs = []
    for threads in (1, 2):
        env = dict(os.environ, NUMBA_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
                   OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
        out = tmp_path / f"t{threads}.npz"
        subprocess.run([sys.executable, "-c", SEGMENT, str(out_dir), str(out)], env=env, check=True,
                       cwd=os.getcwd())
        runs.append(np.load(out))
    one, two = runs
    assert np.array_equal(one["iterations"], two["iterations"]) and one["converged"].all()
    travel = np.abs(one["X"][-1] - one["X"][0]).max()
    assert travel > 1e-3 and np.abs(one["X"] - two["X"]).max() <= 1e-12 * max(travel, 1.0) + 1e-12


def test_the_correction_angle_is_one_past_which_every_larger_angle_separates(monkeypatch):
    # a depth that leaves the contact band at a lone angle and comes back: not the answer
    monkeypatch.setattr(motion_check, "_rotated", lambda skel, th, movers, axes, a: np.full((1, 3), a))
    lone = motion_check.MAX_ANGLE / 2                         # where a bisection looks first
    depth = lambda th: np.where(np.isclose(th[:, 0, 0], lone) | (th[:, 0, 0] > 0.9), 0.0, 0.05)
    a, = motion_check._smallest_angles(None, np.zeros((1, 1, 3)), [0], np.zeros((1, 1, 3)), 0.01, depth)
    assert 0.9 < a <= 0.9 + motion_check.MAX_ANGLE / motion_check.GRID
    inside = lambda th: np.full(len(th), 0.05)
    assert motion_check._smallest_angles(None, np.zeros((2, 1, 3)), [0], np.zeros((2, 1, 3)), 0.01, inside) == [None, None]


def test_the_separation_measures_every_frame_grid_in_one_batch_and_equals_the_default(arm):
    # the frames' angle grids go out together (the dataset stage sends a batch to its workers):
    # the calls do not grow with the frames to correct, and the numbers are skin_penetration's
    scene, model, _ = arm
    raw = poses.motion(JACKS, model.skeleton, fps=scene.dynamics.fps, seconds=None, joints=scene.poses.joints)
    calls = []

    def depths(th):
        calls.append(len(th))
        return skin_penetration(model, th)
    got, corr = motion_check.separated(model, scene, raw, depths=depths)
    want, corr0 = motion_check.separated(model, scene, raw)
    np.testing.assert_array_equal(got.theta, want.theta)
    assert corr == corr0 and len(corr.frames) > 2
    bad = int((skin_penetration(model, raw.theta) > scene.poses.max_skin_penetration).sum())
    assert bad > 2 and calls[1] == bad * (motion_check.GRID + 1)
    assert len(calls) <= 2 + motion_check.REPAIRS + 1


def test_a_stored_motion_check_is_read_back_and_redone_when_its_limits_change(arm, tmp_path, monkeypatch):
    import dataclasses
    import importlib
    stage = importlib.import_module("pipelines.stages.dynamics")   # the package exports the stage function by that name
    scene, model, _ = arm
    first = stage.checked_motions(scene, model, tmp_path)
    calls = []
    monkeypatch.setattr(stage, "checked_motion", lambda *a: calls.append(a) or checked_motion(*a))
    again = stage.checked_motions(scene, model, tmp_path)
    assert not calls and first.keys() == again.keys()
    for k in first:
        np.testing.assert_array_equal(first[k][0].theta, again[k][0].theta)
        assert first[k][1] == again[k][1]
    looser = dataclasses.replace(scene, poses=dataclasses.replace(scene.poses, max_skin_penetration=0.05))
    stage.checked_motions(looser, model, tmp_path)
    assert len(calls) == len(first)
