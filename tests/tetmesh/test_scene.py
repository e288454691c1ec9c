import pytest

from tetmesh import scene
from tetmesh.scene import SceneError


@pytest.mark.parametrize("name", ["bar", "blob", "arm", "shoulder", "torso", "body", "character"])
def test_shipped_scenes_load(name):
    s = scene.load(name)
    assert s.name == name
    assert s.material.mu > 0 and s.material.lam > s.material.mu  # nu=0.45: lam >> mu


def test_lame_parameters_from_youngs_and_poisson():
    m = scene.MaterialSpec(youngs=1.0, poisson=0.3)
    assert m.mu == pytest.approx(0.38461538461538464)
    assert m.lam == pytest.approx(0.5769230769230769)


def test_unknown_key_is_named():
    with pytest.raises(SceneError, match=r"mesh\.maxvolume"):
        scene.parse({"name": "x", "mesh": {"maxvolume": 1.0}})


def test_unknown_table_is_named():
    with pytest.raises(SceneError, match="meshes"):
        scene.parse({"name": "x", "meshes": {}})


@pytest.mark.parametrize("table,key,value,needle", [
    ("material", "youngs", -1.0, "youngs must be > 0"),
    ("material", "poisson", 0.5, "poisson"),
    ("material", "density", 0.0, "density"),
    ("material", "youngs", "soft", "must be a number"),
    ("dynamics", "fps", 0.0, "fps"),
    ("mesh", "radius_edge", 0.9, "radius_edge"),
    ("pins", "mode", "glue", "mode must be"),
    ("character", "rig", "mixamo2", "rig must be"),
    ("poses", "random", 2.5, "must be an integer"),
    ("poses", "max_skin_penetration", -0.01, "max_skin_penetration"),
    ("dynamics", "integrator", "rk4", "integrator must be 'backward_euler' or 'bdf2'"),
])
def test_bad_values_name_the_key(table, key, value, needle):
    with pytest.raises(SceneError, match=needle):
        scene.parse({"name": "x", table: {key: value}})


def test_bad_contact_pair_shape():
    with pytest.raises(SceneError, match="contact.pairs"):
        scene.parse({"name": "x", "contact": {"pairs": [[["a"]]]}})


def test_missing_scene_lists_shipped_ones():
    with pytest.raises(SceneError, match="bar"):
        scene.load("no_such_scene")


def test_invalid_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("name = \n")
    with pytest.raises(SceneError, match="not valid TOML"):
        scene.load(p)


def test_digest_tracks_material_only_when_asked():
    a = scene.parse({"name": "x"})
    b = scene.parse({"name": "x", "material": {"youngs": 4e4}})
    assert a.digest() != b.digest()
    assert a.digest("mesh") == b.digest("mesh")
    assert a.digest("material") != b.digest("material")


def test_bones_named_collects_every_table():
    s = scene.load("arm")
    assert {"upperarm_l", "spine_02", "clavicle_l", "spine_03"} <= s.bones_named()


@pytest.mark.parametrize("table,key,value", [("material", "youngs", float("inf")),
                                             ("dynamics", "seconds", float("inf")),
                                             ("material", "poisson", float("nan")),
                                             ("character", "length", float("-inf"))])
def test_scene_numbers_must_be_finite(table, key, value):
    with pytest.raises(SceneError, match=f"{table}.{key} must be a finite number"):
        scene.parse({"name": "x", table: {key: value}})


def test_a_toml_inf_is_refused_with_the_key(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('name = "s"\n[material]\nyoungs = inf\n')
    with pytest.raises(SceneError, match="material.youngs must be a finite number"):
        scene.load(p)


def test_a_directory_is_not_a_scene(tmp_path):
    with pytest.raises(SceneError, match="is a directory: pass a scene name"):
        scene.load(tmp_path)


def test_a_loaded_scene_knows_its_file_but_its_settings_do_not():
    s = scene.load("bar")
    assert s.path == str(scene.path_of("bar").resolve())
    assert "path" not in s.to_dict()
    import dataclasses
    assert s.digest() == dataclasses.replace(s, path="/elsewhere/bar.toml").digest()
    with pytest.raises(SceneError, match="unknown top-level key 'path'"):
        scene.parse({"name": "x", "path": "/tmp/x.toml"})


def test_the_scene_accepts_the_integrators_the_dynamics_run():
    # tetmesh does not import fem: the scene keeps its own list, which must be fem's
    from fem.dynamics.simulate import INTEGRATORS
    for name in INTEGRATORS:
        assert scene.parse({"name": "x", "dynamics": {"integrator": name}}).dynamics.integrator == name
