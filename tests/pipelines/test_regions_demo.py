"""A multi-region scene end to end on the fake physics: regions run, composed, reported, reused."""
import json

import numpy as np
import pytest

import pipeline_fakes as fakes
from learn_fixtures import TINY_QNN
from pipelines.character import composition, grown, region_models, unsampled_bones
from pipelines.demo import character_demo, demo
from tetmesh.scene import SceneError, parse

# two regions of the fake bar, overlapping on 0.1 <= x <= 0.3 (pipeline_fakes.model)
SCENE = {"name": "fakebody", "poses": {"random": 24, "joints": ["lower"], "seed": 3},
         "dynamics": {"fps": 30.0, "seconds": 1.0, "train_motion": "sweep", "test_motion": "sweep"},
         "qnn": {"kinds": ["pca"]}, "compose": {"width": 0.1},
         "regions": [{"name": "up", "bones": ["upper"]}, {"name": "low", "bones": ["lower"]}]}


def test_a_character_runs_each_region_then_composes_them(tmp_path, capsys):
    sc = parse(SCENE)
    first = demo(sc, tmp_path, workers=0, progress=False, physics=fakes.PHYSICS, qnn_settings=TINY_QNN)
    assert set(first["regions"]) == {"up", "low"}
    r = json.loads((tmp_path / "fakebody" / "report.json").read_text())
    models = region_models(sc, tmp_path, fakes.PHYSICS)
    comp = composition(sc, models)
    assert r["surface_vertices"] == comp.n and r["simulated_vertices"] == int(comp.simulated.sum())
    assert [x["name"] for x in r["regions"]] == ["up", "low"]
    # the fake solve does not depend on the region: the regions agree where they overlap
    assert r["overlap_err_mm"] < 1e-9 and r["overlap_pair"] == "up / low"
    # composed skinning error = each vertex's error in (either) region holding it, averaged over the simulated ones
    import h5py
    per_vertex = np.zeros(comp.n)
    for reg, rows, target in zip(sc.regions, comp.rows, comp.target):
        with h5py.File(tmp_path / reg.name / "dynamics.h5", "r") as f:
            g = f["sweep"]
            e = 1000 * np.linalg.norm(g["x_skin"][:] - g["x_D"][:], axis=-1).mean(axis=0)
        per_vertex[target] = e[rows]
    assert r["lbs_err_mm"] == pytest.approx(per_vertex[comp.simulated].mean(), rel=1e-6)
    # the cut error: the grown region (both bones) solves the same fake problem, to the solver's tolerance
    assert all(0 <= x["cut_err_mm"] < 1e-3 for x in r["regions"])
    assert all(0 <= x["cut_err_interior_mm"] < 1e-3 for x in r["regions"])
    # skinning against quasistatic solves at the test motion's frames, recomputed here from the fake
    q = json.loads((tmp_path / "fakebody" / "up" / "qs_motion.json").read_text())
    m = models["fakebody/up"]
    with h5py.File(tmp_path / "fakebody" / "up" / "dynamics.h5", "r") as f:
        th = f["sweep/theta"][:][q["frames"]]
    rows = np.flatnonzero(m.surface_source >= 0)
    n = m.mesh.n_surface
    lbs = [np.linalg.norm((fakes.solve(m, t)[0][:n] - m.skin(t[None])[0][:n])[rows], axis=1) for t in th]
    assert q["lbs_qs_motion_err_mm"] == pytest.approx(1000 * np.mean(lbs), rel=1e-6)
    assert 0 < r["regions"][0]["qnn_qs_motion_err_mm"] == q["qnn_qs_motion_err_mm"]
    assert r["runs"] == 1 and r["first_run_s"] == r["this_run_s"] > 0
    capsys.readouterr()
    second = demo(sc, tmp_path, workers=0, progress=False, physics=fakes.PHYSICS, qnn_settings=TINY_QNN)
    assert all(v["reused"] for run in second["regions"].values() for v in run.values() if isinstance(v, dict))
    assert "reused everything" in capsys.readouterr().out
    r2 = json.loads((tmp_path / "fakebody" / "report.json").read_text())
    assert r2["runs"] == 2 and r2["first_run_s"] == r["first_run_s"] and r2["lbs_err_mm"] == r["lbs_err_mm"]
    assert r2["first_run_resumed"] == 0


def test_the_bones_that_deform_a_region_but_that_its_poses_leave_at_rest_are_found():
    from types import SimpleNamespace as NS
    from tetmesh.character import load_anny
    ge = load_anny("game_engine").skeleton
    W = np.zeros((3, ge.n_bones))
    W[0, ge.index("calf_l")] = W[0, ge.index("foot_l")] = 0.5
    W[2, ge.index("hand_l")] = 1.0                  # an interior node: not the surface
    model = NS(skeleton=ge, W=W, mesh=NS(n_surface=2))
    assert unsampled_bones(NS(poses=NS(joints=("calf_l",))), model) == ["thigh_l", "foot_l"]
    assert unsampled_bones(NS(poses=NS(joints=("thigh_l", "calf_l", "foot_l"))), model) == []
    assert unsampled_bones(NS(poses=NS(joints=())), model) == []        # every bone is sampled


def test_first_run_seconds_names_the_killed_runs_before_it():
    from pipelines.demo import first_run_seconds
    runs = [{"seconds": None}, {"seconds": 12.0, "reused_everything": False}, {"seconds": 1.0, "reused_everything": True}]
    assert first_run_seconds(runs) == (12.0, 1)
    assert first_run_seconds(runs[1:]) == (12.0, 0)


def test_a_region_bone_the_rig_lacks_is_named_before_any_solve(tmp_path):
    bad = dict(SCENE, regions=[{"name": "up", "bones": ["upper"]}, {"name": "low", "bones": ["lowr"]}])
    with pytest.raises(SceneError, match=r"lowr \(close: lower\).*regions\[1\] \('low'\)"):
        character_demo(parse(bad), tmp_path, workers=0, progress=False, physics=fakes.PHYSICS)
    assert not list(tmp_path.rglob("*.h5"))


def test_a_region_that_cannot_be_meshed_is_named_before_any_solve(tmp_path):
    (tmp_path / "fake.json").write_text(json.dumps({"unmeshable": True}))
    with pytest.raises(SceneError, match=r"regions\[0\] \('up'\) cannot be meshed: .*Change regions\[0\]\.bones"):
        character_demo(parse(SCENE), tmp_path, workers=0, progress=False, physics=fakes.PHYSICS)
    assert not list(tmp_path.rglob("*.h5"))


def test_a_motion_a_region_cannot_perform_is_named_before_any_solve(tmp_path):
    # a motion the dynamics refuse (here one frame long) is found when the regions are built,
    # not when that region's dynamics start after the datasets of the regions before it
    bad = dict(SCENE, dynamics=dict(SCENE["dynamics"], seconds=1 / 30))
    with pytest.raises(SceneError, match=r"regions\[0\] \('up'\): motion 'sweep' has 1 frame.*\[dynamics\]"):
        character_demo(parse(bad), tmp_path, workers=0, progress=False, physics=fakes.PHYSICS)
    assert not list(tmp_path.rglob("*.h5")) and not list(tmp_path.rglob("samples/*.npz"))


def test_a_grown_region_that_cannot_be_solved_leaves_its_cut_error_unmeasured(tmp_path, monkeypatch, capsys):
    # TetGen may leave a flat tet in the grown region: the character report is still written,
    # the region's cut error is None with the reason, and the character's mean is None
    real = fakes.solve

    def solve(model, theta, x0=None):
        if model.scene.name.endswith("low_grown"):
            raise ValueError("2 rest tet(s) have zero or negative volume")
        return real(model, theta, x0)
    monkeypatch.setattr(fakes, "solve", solve)
    demo(parse(SCENE), tmp_path, workers=0, progress=False, physics=fakes.PHYSICS, qnn_settings=TINY_QNN)
    assert "cut error of 'low' not measured: the grown region cannot be solved: 2 rest tet" in capsys.readouterr().out
    r = json.loads((tmp_path / "fakebody" / "report.json").read_text())
    assert [x["cut_err_mm"] is None for x in r["regions"]] == [False, True] and r["cut_err_mm"] is None


def test_the_grown_region_adds_the_bones_around_each_cut():
    sc = parse(SCENE)
    g = grown(sc.regions[0])
    assert g.name == "fakebody/up_grown" and g.region.bones == ("upper", "lower")
    assert grown(sc.regions[1]).region.bones == ("lower", "upper")


def test_a_stage_on_a_multi_region_scene_runs_each_region(monkeypatch, tmp_path, capsys):
    from pipelines import cli
    monkeypatch.setenv("FLESHFORGE_PHYSICS", "pipeline_fakes:PHYSICS")
    p = tmp_path / "fakebody.toml"
    p.write_text('name = "fakebody"\n[poses]\nrandom = 6\njoints = ["lower"]\n'
                 '[[regions]]\nname = "up"\nbones = ["upper"]\n[[regions]]\nname = "low"\nbones = ["lower"]\n')
    out = tmp_path / "out"
    assert cli.main(["dataset", "--scene", str(p), "--out", str(out), "--workers", "0"]) == 0
    said = capsys.readouterr().out
    assert "region 'up'" in said and "region 'low'" in said
    for r in ("up", "low"):
        assert (out / "fakebody" / r / "quasistatic.h5").exists()
    assert not (out / "fakebody" / "quasistatic.h5").exists()      # the character itself is no region


def test_the_whole_body_runtime_streams_the_composed_springs_of_every_region(tmp_path):
    # per frame, two frames behind its input: the composition of each region's springs
    # trajectory over the whole motion, run offline on skinning + the same QNN
    from pipelines.runtime import BodyRuntime, RegionRuntime
    from qnn.skin import rotation_features
    from springs.runtime import FrameStepper, run
    from tetmesh.rig import forward_kinematics
    from tetmesh.skinning import lbs, lbs_transforms, polar_rotations
    sc = parse(SCENE)
    models = region_models(sc, tmp_path, fakes.PHYSICS)
    comp = composition(sc, models)
    ch = next(iter(models.values())).character
    skel, rng = ch.skeleton, np.random.default_rng(5)
    regions = []
    for m in models.values():
        J, n = 2, m.mesh.n_surface
        M = rng.normal(size=(J * 9, n * 3)) * 2e-3
        regions.append(RegionRuntime(np.arange(J), lambda f, M=M, n=n: np.tanh(f @ M).reshape(len(f), n, 3),
                                     rng.uniform(20, 400, n), rng.uniform(0.5, 5, n)))
    import tetmesh.compose
    # the whole bar (every vertex simulated), and its upper region alone (the rest skinned)
    upper = tetmesh.compose.Composition(comp.n, comp.rows[:1], comp.target[:1], comp.weight[:1], comp.names[:1])
    for c, regs in ((comp, regions), (upper, regions[:1])):
        rt = BodyRuntime(skel, ch.V, ch.W, c, regs, fps=30.0)

        def offline(theta):
            G = forward_kinematics(skel, theta)
            x, A, u = lbs(ch.V, ch.W, G), lbs_transforms(ch.W, G), []
            for g, rows, t in zip(regs, c.rows, c.target):
                d = g.d_local(rotation_features(theta, g.joint_index))[:, rows]
                net = x[:, t] + np.einsum("fnij,fnj->fni", polar_rotations(A[:, t]), d)
                full = np.zeros((len(theta), len(g.ks), 3))
                full[:, rows] = run(FrameStepper(g.ks[rows], g.kd[rows], 1 / 30.0), net).x - x[:, t]
                u.append(full)
            return x, c.compose(x, u)

        for N in (9, 3, 2):              # steady state, and the motions too short for one
            theta = np.zeros((N, skel.n_bones, 3))
            theta[:, :2] = 0.3 * np.sin(np.linspace(0, 2, N))[:, None, None] * rng.normal(size=(2, 3))
            x, want = offline(theta)
            got = rt.play(theta)
            assert got.shape == want.shape == (N, comp.n, 3)
            moved = np.linalg.norm(want - x, axis=-1)
            assert moved.max() > 1e-4 and np.all(moved[:, ~c.simulated] == 0)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert comp.simulated.all() and not upper.simulated.all()
    from pipelines.runtime import BundleError
    for bad in (theta[:1], theta[:, :1], np.where(np.arange(N)[:, None, None] == 1, np.nan, theta)):
        with pytest.raises(BundleError, match=r"theta must be \(N >= 2"):
            rt.play(bad)


def test_a_grown_region_falls_back_to_one_added_bone_fewer_and_never_to_none():
    from types import SimpleNamespace as NS
    from pipelines.character import grown_fallbacks
    region = NS(region=NS(bones=("thigh_l", "calf_l")))
    assert grown_fallbacks(region, ("thigh_l", "calf_l", "pelvis", "foot_l")) == [
        ("thigh_l", "calf_l", "pelvis", "foot_l"), ("thigh_l", "calf_l", "pelvis"), ("thigh_l", "calf_l", "foot_l")]
    assert grown_fallbacks(region, ("thigh_l", "calf_l", "pelvis")) == [("thigh_l", "calf_l", "pelvis")]
