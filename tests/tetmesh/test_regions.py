"""Multi-region scenes ([[regions]]) and their composition onto the whole character surface."""
import numpy as np
import pytest

from tetmesh import scene
from tetmesh.compose import Composition, blend_weight, cap_distance
from tetmesh.scene import SceneError

BASE = {"name": "ch", "character": {"source": "anny"}, "poses": {"random": 10, "joints": ["upperarm_l"]},
        "mesh": {"max_volume": 1e-5}}


def regions(*entries, **top):
    return scene.parse({**BASE, **top, "regions": list(entries)})


def test_regions_are_whole_scenes_with_the_shared_tables_merged():
    s = regions({"name": "a", "bones": ["upperarm_l", "spine_03"], "mesh": {"radius_edge": 2.0}},
                {"name": "b", "bones": ["thigh_l", "calf_l"], "poses": {"random": 3},
                 "contact": {"pairs": [[["thigh_l"], ["calf_l"]]]}},
                contact={"pairs": [[["upperarm_l"], ["spine_03"]]], "dhat": 0.001})
    a, b = s.regions
    assert (a.name, b.name, a.region_name) == ("ch/a", "ch/b", "a")
    assert a.region.bones == ("upperarm_l", "spine_03") and a.mesh.max_volume == 1e-5 and a.mesh.radius_edge == 2.0
    assert b.mesh.radius_edge == scene.MeshSpec().radius_edge and b.poses.random == 3 and a.poses.random == 10
    # the scene-level pair goes to the region holding both parts, with the shared contact settings
    assert a.contact.pairs == ((("upperarm_l",), ("spine_03",)),) and a.contact.dhat == 0.001
    assert b.contact.pairs == ((("thigh_l",), ("calf_l",)),) and b.contact.dhat == 0.001
    assert s.bones_named() >= {"thigh_l", "calf_l", "spine_03"}
    assert "path" not in s.to_dict()["regions"][0]          # where the file lies is not a setting


def test_the_shipped_character_scene_has_its_regions():
    s = scene.load("character")
    assert [r.region_name for r in s.regions] == ["shoulder_l", "shoulder_r", "trunk", "knee_l", "knee_r"]
    assert all(r.path == s.path for r in s.regions)
    assert {r.material for r in s.regions} == {s.material}      # one flesh: regions that overlap agree on it


def test_the_shipped_character_regions_sample_every_bone_that_deforms_them():
    from tetmesh.procedural import from_scene
    from tetmesh.rig import deforming_bones
    from tetmesh.surface import region_surface
    s = scene.load("character")
    ch = from_scene(s.character)
    for r in s.regions:
        surf = region_surface(ch, r.region.bones, r.region.threshold)
        missing = set(deforming_bones(ch.skeleton, surf.W)) - set(r.poses.joints)
        assert not missing, f"{r.region_name}: skinning moves it with {sorted(missing)}, which it does not sample"


@pytest.mark.parametrize("entries,top,needle", [
    ([{"name": "a", "bones": ["upperarm_l"], "contact": {"pairs": [[["upperarm_l"], ["spine_03"]]]}}], {},
     r"regions\[0\] \('a'\)\.contact\.pairs .*spine_03 not in regions\[0\]"),
    ([{"name": "a", "bones": ["upperarm_l"]}], {"contact": {"pairs": [[["upperarm_l"], ["thigh_l"]]]}},
     "no single region holds"),
    ([{"name": "a", "bones": ["x"]}, {"name": "a", "bones": ["y"]}], {}, "two regions are named 'a'"),
    ([{"name": "../up", "bones": ["x"]}], {}, r"regions\[0\] \('\.\./up'\)\.name must be a name"),
    ([{"name": "a"}], {}, r"regions\[0\] \('a'\)\.bones must be a non-empty list"),
    ([{"name": "a", "bones": ["x"], "dynamics": {}}], {}, r"unknown key regions\[0\] \('a'\)\.dynamics"),
    ([{"name": "a", "bones": ["x"], "mesh": {"max_volume": -1.0}}], {}, r"scene 'ch/a': \[mesh\] max_volume"),
    ([{"name": "a", "bones": ["x"]}], {"region": {"bones": ["x"]}}, "either \\[region\\]"),
])
def test_bad_regions_are_named(entries, top, needle):
    with pytest.raises(SceneError, match=needle):
        regions(*entries, **top)


def test_a_single_region_pair_outside_the_region_is_refused():
    with pytest.raises(SceneError, match="thigh_l not in \\[region\\] bones"):
        scene.parse({"name": "x", "region": {"bones": ["upperarm_l"]},
                     "contact": {"pairs": [[["upperarm_l"], ["thigh_l"]]]}})


def _strip(nx=11, ny=3, length=1.0):
    """A flat strip of triangles along x in [0, length]; vertex (i, j) is i * ny + j."""
    x, y = np.meshgrid(np.linspace(0, length, nx), np.linspace(0, 0.1, ny), indexing="ij")
    V = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    q = (np.arange(nx - 1)[:, None] * ny + np.arange(ny - 1)[None]).ravel()
    F = np.vstack([np.column_stack([q, q + ny, q + 1]), np.column_stack([q + 1, q + ny, q + ny + 1])])
    return V, F


def test_cap_distance_is_the_shortest_path_along_edges():
    V, F = _strip()
    cap = V[:, 0] == 0
    d = cap_distance(V, F, cap)
    np.testing.assert_allclose(d, V[:, 0], atol=1e-12)        # straight along the grid lines
    assert np.isinf(cap_distance(V, F, cap, limit=0.25)[V[:, 0] > 0.35]).all()
    assert np.isinf(cap_distance(V, F, np.zeros(len(V), bool))).all()


def test_blend_weight_is_a_c1_ramp():
    t = np.linspace(0, 2, 201)
    w = blend_weight(t, 1.0)
    assert w[0] == 0 and np.all(w[t >= 1] == 1) and np.all(np.diff(w) >= 0)
    e = 1e-6
    slope = lambda x: (blend_weight(x + e, 1.0) - blend_weight(x - e, 1.0)) / (2 * e)  # noqa: E731
    assert abs(slope(1.0)) < 1e-5 and blend_weight(e, 1.0) < 1e-11 and slope(0.5) == pytest.approx(1.5)


def _two_regions(width=0.2):
    """Left part x <= 0.6 (cap at 0.6) and right part x >= 0.4 (cap at 0.4) of one strip."""
    V, F = _strip(nx=51)
    parts = []
    for name, keep, at in (("left", V[:, 0] <= 0.6 + 1e-9, 0.6), ("right", V[:, 0] >= 0.4 - 1e-9, 0.4)):
        idx = np.flatnonzero(keep)
        remap = np.full(len(V), -1)
        remap[idx] = np.arange(len(idx))
        f = remap[F[np.all(keep[F], axis=1)]]
        parts.append((name, V[idx], f, idx, np.isclose(V[idx, 0], at)))
    return V, Composition.of(len(V), parts, width), parts


def test_a_vertex_one_region_holds_takes_its_solved_displacement():
    V, c, parts = _two_regions()
    u = [np.tile([0.0, 0.0, 1.0], (len(p[1]), 1)) for p in parts]
    u[1] = u[1] * 2.0
    x = c.compose(V, u)
    only_left, only_right = V[:, 0] < 0.4 - 1e-9, V[:, 0] > 0.6 + 1e-9
    np.testing.assert_allclose(x[only_left, 2], 1.0)
    np.testing.assert_allclose(x[only_right, 2], 2.0)
    mid = ~only_left & ~only_right & c.simulated
    assert np.all((x[mid, 2] >= 1.0 - 1e-12) & (x[mid, 2] <= 2.0 + 1e-12))   # a convex combination between
    # the caps: each region's weight is 0 there
    w = dict(zip(c.names, c.weight))
    assert np.all(w["left"][np.isclose(parts[0][1][:, 0], 0.6)] == 0)
    assert np.all(w["right"][np.isclose(parts[1][1][:, 0], 0.4)] == 0)


def test_regions_that_agree_compose_to_their_field_and_disagree_by_their_difference():
    V, c, parts = _two_regions()
    field = lambda P: np.column_stack([np.sin(3 * P[:, 0]), P[:, 1], 0 * P[:, 0]])  # noqa: E731
    u = [field(p[1]) for p in parts]
    x = c.compose(np.zeros_like(V), u)
    np.testing.assert_allclose(x[c.simulated], field(V)[c.simulated], atol=1e-14)
    assert c.overlap(u) == (0.0, "left / right")
    u[1] = u[1] + np.array([0.0, 0.0, 0.003])
    worst, pair = c.overlap(u)
    assert worst == pytest.approx(0.003) and pair == "left / right"


def test_composition_has_no_seam_where_displacements_vanish_at_the_caps():
    """Each region's displacement is zero at its caps (caps follow skinning): the composed
    field changes across an edge by no more than the fields' own slope allows."""
    V, c, parts = _two_regions(width=0.1)
    d = {"left": lambda P: 0.6 - P[:, 0], "right": lambda P: 2.0 * (P[:, 0] - 0.4)}   # 0 at the caps
    u = [np.column_stack([0 * p[1][:, 0], 0 * p[1][:, 0], d[p[0]](p[1])]) for p in parts]
    x = c.compose(np.zeros_like(V), u)[:, 2]
    E = np.unique(np.sort(parts[0][2][:, :2], axis=1), axis=0)
    _, F = _strip(nx=51)
    E = np.unique(np.sort(np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [0, 2]]]), axis=1), axis=0)
    h = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    jump = np.abs(x[E[:, 0]] - x[E[:, 1]])
    # fields of slope <= 2 blended by weights of slope <= 1.5 / width over values <= 0.4: bounded, no jump
    assert np.all(jump <= (2.0 + 1.5 / 0.1 * 0.4 * 2) * h + 1e-12)
    assert jump.max() < 0.2 * np.abs(x).max()


def test_a_character_vertex_twice_on_one_region_is_refused():
    V, F = _strip()
    src = np.arange(len(V))
    src[1] = 0
    with pytest.raises(ValueError, match="appears twice"):
        Composition.of(len(V), [("bad", V, F, src, V[:, 0] == 0)], 0.1)


def test_regions_that_share_no_weighted_vertex_have_no_overlap():
    V, F = _strip()
    left, right = np.flatnonzero(V[:, 0] <= 0.5), np.flatnonzero(V[:, 0] > 0.5)
    parts = [(n, V[i], F[np.all(np.isin(F, i), axis=1)].copy(), i, np.zeros(len(i), bool)) for n, i in
             (("a", left), ("b", right))]
    for (_, _, f, i, _) in parts:                          # local row numbers
        f[:] = np.searchsorted(i, f)
    c = Composition.of(len(V), parts, 0.1)
    assert c.overlap([np.ones((len(p[3]), 3)) for p in parts]) == (0.0, "")
