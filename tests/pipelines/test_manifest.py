import numpy as np

from pipelines import manifest as cache
from tetmesh.scene import parse


def test_sample_key_depends_on_every_input():
    th = np.zeros((2, 3))
    base = cache.sample_key("in", "mesh", th, "code")
    assert base == cache.sample_key("in", "mesh", th.copy(), "code")
    th2 = th.copy()
    th2[1, 2] = np.nextafter(0.0, 1.0)          # one ulp of one angle
    others = [cache.sample_key("in2", "mesh", th, "code"), cache.sample_key("in", "mesh2", th, "code"),
              cache.sample_key("in", "mesh", th2, "code"), cache.sample_key("in", "mesh", th, "code2"),
              cache.sample_key("in", "mesh", th, "code", "solver-b"),
              cache.sample_key("in", "mesh", th.reshape(3, 2), "code")]
    assert len({base, *others}) == 7


def test_material_change_changes_quasistatic_inputs_but_dynamics_fps_does_not():
    a = parse({"name": "s"})
    b = parse({"name": "s", "material": {"youngs": 4.0e4}})
    c = parse({"name": "s", "dynamics": {"fps": 60.0}})
    dig = lambda s, st: cache.inputs_digest(cache.physics_inputs(s, st))
    assert dig(a, "quasistatic") != dig(b, "quasistatic")
    assert dig(a, "quasistatic") == dig(c, "quasistatic")
    assert dig(a, "dynamics") != dig(c, "dynamics")


def test_code_version_follows_source_text(tmp_path):
    (tmp_path / "pipelines").mkdir()
    (tmp_path / "fem").mkdir()
    (tmp_path / "pipelines" / "samples.py").write_text("a = 1\n")
    (tmp_path / "fem" / "newton.py").write_text("b = 1\n")
    v1 = cache.code_version("quasistatic", tmp_path)
    assert v1 == cache.code_version("quasistatic", tmp_path)
    (tmp_path / "fem" / "newton.py").write_text('"""Docs."""\n# a comment\nb = 1  # why\n')
    assert cache.code_version("quasistatic", tmp_path) == v1          # documentation only
    (tmp_path / "fem" / "newton.py").write_text("b = 2\n")
    assert cache.code_version("quasistatic", tmp_path) != v1


def test_changes_names_the_setting_and_ignores_list_vs_tuple():
    old = {"material": {"youngs": 3.0e4, "poisson": 0.45}, "pins": {"bones": ["a", "b"]}}
    new = {"material": {"youngs": 4.0e4, "poisson": 0.45}, "pins": {"bones": ("a", "b")}}
    assert cache.changes(old, new) == ["material.youngs: 30000.0 -> 40000.0"]
    assert cache.changes(None, new) == []
