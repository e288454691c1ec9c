import dataclasses

import numpy as np
import pytest

from tetmesh import build, scene
from tetmesh.scene import SceneError


@pytest.fixture(scope="module")
def bar_model(tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    return build.scene_model("bar", out, verbose=False), out


def test_bar_model_is_complete(bar_model):
    m, out = bar_model
    assert 500 < m.mesh.n_tets < 20000
    np.testing.assert_allclose(m.W.sum(axis=1), 1.0, atol=1e-9)
    assert m.W.min() >= 0
    assert m.kinematic.any() and not m.kinematic.all()
    # pinned nodes are interior nodes; no surface vertex of the bar is a cap
    assert not m.kinematic[: m.mesh.n_surface].any()
    assert (out / "bar" / "model.npz").exists() and (out / "bar" / "mesh.vtu").exists()
    assert (out / "bar" / "quality.json").exists() and (out / "bar" / "model.png").exists()


def test_second_call_reuses_the_stored_model(bar_model, capsys):
    m, out = bar_model
    again = build.scene_model("bar", out)
    assert "reused" in capsys.readouterr().out
    np.testing.assert_array_equal(again.mesh.T, m.mesh.T)
    np.testing.assert_array_equal(again.kinematic, m.kinematic)


def test_changed_mesh_settings_change_the_key():
    s = scene.load("bar")
    s2 = dataclasses.replace(s, mesh=dataclasses.replace(s.mesh, max_volume=1e-6))
    s3 = dataclasses.replace(s, material=dataclasses.replace(s.material, youngs=1e5))
    assert build.scene_key(s) != build.scene_key(s2)
    assert build.scene_key(s) == build.scene_key(s3)  # material does not change geometry


def test_skinning_at_rest_is_identity(bar_model):
    m, _ = bar_model
    x = m.skin(np.zeros((1, len(m.skeleton.names), 3)))
    np.testing.assert_allclose(x[0], m.mesh.X, atol=1e-12)


def test_nan_pose_is_refused(bar_model):
    m, _ = bar_model
    th = np.zeros((1, len(m.skeleton.names), 3))
    th[0, 0, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        m.skin(th)


def test_unknown_bone_is_named(tmp_path):
    s = scene.parse({"name": "badbar", "character": {"source": "procedural", "shape": "bar"},
                     "pins": {"bones": ["no_such_bone"]}})
    with pytest.raises(SceneError, match="no_such_bone"):
        build.scene_model(s, tmp_path, verbose=False)
    assert not (tmp_path / "badbar" / "model.npz").exists()


def test_a_rigid_core_pins_the_deep_nodes_to_the_bone_weighting_them_most(bar_model, tmp_path):
    from tetmesh.bones import core_nodes
    m, _ = bar_model
    s = scene.load("bar")
    depth = 0.6 * m.mesh.X[:m.mesh.n_surface, 1].max()           # 0.6 of the bar's radius
    cored = build.scene_model(dataclasses.replace(s, pins=dataclasses.replace(s.pins, core_depth=depth)),
                              tmp_path, verbose=False)
    assert cored.key != m.key
    deep = core_nodes(cored.mesh, cored.mesh.F, depth)
    assert len(deep) > 0 and cored.kinematic[deep].all()
    assert cored.kinematic.sum() > m.kinematic.sum()
    capsule = deep[cored.pinned_bone[deep] != cored.W[deep].argmax(axis=1)]
    r = np.linalg.norm(cored.mesh.X[capsule][:, 1:], axis=1)      # those differ only inside a capsule
    assert np.all(r < 0.5 * m.mesh.X[:m.mesh.n_surface, 1].max())
    with pytest.raises(SceneError, match="core_depth"):
        scene.parse({"name": "b", "character": {"source": "procedural", "shape": "bar"}, "pins": {"core_depth": -0.01}})
