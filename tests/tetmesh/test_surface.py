from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from tetmesh.procedural import bar
from tetmesh.quality import quality
from tetmesh.surface import region_surface, subtree
from tetmesh.tetgen import TetgenSettings, tetrahedralize


def limb3():
    """An ellipsoid along z, three chained bones (z = -0.4..-0.13..0.13..0.4), smooth weights."""
    s = trimesh.creation.icosphere(subdivisions=4)
    V, F = s.vertices * [0.08, 0.08, 0.45], s.faces
    cuts = np.array([-0.4, -0.13, 0.13, 0.4])
    z = V[:, 2]
    ramp = lambda c: np.clip((z - c) / 0.06 + 0.5, 0, 1)          # noqa: E731
    a, b = ramp(cuts[1]), ramp(cuts[2])
    W = np.column_stack([1 - a, a - b, b])
    sk = SimpleNamespace(names=("lo", "mid", "hi"), parents=np.array([-1, 0, 1]),
                         heads=np.column_stack([np.zeros((3, 2)), cuts[:3]]),
                         tails=np.column_stack([np.zeros((3, 2)), cuts[1:]]))
    return SimpleNamespace(V=V, F=F, W=W, skeleton=sk)


def closed(r):
    m = trimesh.Trimesh(r.V, r.F, process=False)
    return m.is_watertight and m.is_winding_consistent and m.volume > 0


def test_subtree():
    np.testing.assert_array_equal(subtree(np.array([-1, 0, 1, 0, 3]), 3), [0, 0, 0, 1, 1])


def test_middle_bone_cut_twice_and_capped():
    c = limb3()
    r = region_surface(c, ("mid",), 0.5)
    assert closed(r)
    z = r.V[:, 2]
    # both planes sit at the joints (weights switch there): caps are flat at z = -0.13 and 0.13
    assert np.abs(z).max() == pytest.approx(0.13, abs=1e-9)
    np.testing.assert_allclose(np.abs(z[r.cap]), 0.13, atol=1e-12)
    assert r.cap.sum() > 40 and not r.cap[np.abs(np.abs(z) - 0.13) > 1e-9].any()
    # retained vertices are the character's (a snapped vertex moves only along the cut normal)
    kept = r.source >= 0
    np.testing.assert_allclose(r.V[kept][:, :2], c.V[r.source[kept]][:, :2], atol=1e-15)
    np.testing.assert_allclose(r.W[kept & ~r.cap], c.W[r.source[kept & ~r.cap]], atol=1e-15)
    # new ring vertices: weights interpolated, rows still sum to 1
    np.testing.assert_allclose(r.W.sum(1), 1, atol=1e-12)
    assert (r.source < 0).sum() > 0 and np.all(r.cap[r.source < 0])


def test_leaf_region_one_cap_and_meshes():
    c = limb3()
    r = region_surface(c, ("hi",))
    assert closed(r)
    assert r.V[:, 2].min() == pytest.approx(0.13, abs=1e-9) and r.V[:, 2].max() > 0.4
    m = tetrahedralize(r.V, r.F, TetgenSettings(check_intersections=False))
    assert m.volumes().min() > 0 and m.n_surface == len(r.V)


def test_procedural_bar_elbow_cut():
    c = bar()
    r = region_surface(c, ("upper",))
    assert closed(r)
    elbow = c.skeleton.heads[c.skeleton.names.index("lower")]
    axis = elbow - c.skeleton.heads[c.skeleton.names.index("upper")]
    axis /= np.linalg.norm(axis)
    t = (r.V - elbow) @ axis
    assert t.max() < 1e-9 and np.all(np.abs(t[r.cap]) < 1e-9) and r.cap.any()
    # the cap is a quality triangulation with interior points, not an ear-clipped fan of slivers
    cap_faces = r.F[r.cap[r.F].all(axis=1)]
    assert min_angle(r.V, cap_faces) > 10.0 and np.unique(cap_faces).size > r.cap[r.source >= 0].sum()
    m = tetrahedralize(r.V, r.F, TetgenSettings(max_volume=4e-7, radius_edge=1.6, check_intersections=False))
    assert quality(m)["min_dihedral_deg"] > 3.0


def min_angle(V, F) -> float:
    P = V[F]
    a, b = P[:, [1, 2, 0]] - P, P[:, [2, 0, 1]] - P
    c = (a * b).sum(2) / np.linalg.norm(a, axis=2) / np.linalg.norm(b, axis=2)
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))).min())


def test_whole_surface_and_bad_inputs():
    c = limb3()
    r = region_surface(c, ())
    np.testing.assert_array_equal(r.F, c.F)
    np.testing.assert_array_equal(r.source, np.arange(len(c.V)))
    assert not r.cap.any()
    with pytest.raises(ValueError, match="not in the rig"):
        region_surface(c, ("tail",))
    with pytest.raises(ValueError, match="threshold"):
        region_surface(c, ("mid",), threshold=0.0)


@pytest.fixture(scope="module")
def anny():
    from tetmesh.character import load_anny
    return load_anny("game_engine")


def test_anny_arm_region(anny):
    c = anny
    bones = ("upperarm_l", "clavicle_l", "spine_03", "spine_02")
    names = list(c.skeleton.names)
    r = region_surface(c, bones, 0.5)
    assert closed(r)
    region = c.W[:, [names.index(b) for b in bones]].sum(1) >= 0.5
    kept = np.zeros(len(c.V), bool)
    kept[r.source[r.source >= 0]] = True
    assert kept[region].mean() > 0.95
    # nothing of the head or the legs; of the forearm only the elbow crease a plane across the
    # bent elbow cannot separate (~1 % of the region); the right chest is kept up to the armpit
    for far, at_most in (("lowerarm_l", 25), ("head", 0), ("thigh_l", 0), ("thigh_r", 0), ("upperarm_r", 5)):
        assert (c.W[kept, names.index(far)] >= 0.5).sum() <= at_most, far
    assert r.V[:, 0].min() < -0.12 and r.cap.sum() > 100


def test_anny_leg_region_leaves_the_other_leg(anny):
    # an infinite plane across the hip joint has both legs on its region side: the
    # plane must sit below the crotch and the right leg must not come along
    c = anny
    names = list(c.skeleton.names)
    r = region_surface(c, ("thigh_l", "calf_l"))
    assert closed(r)
    kept = r.source[r.source >= 0]
    # (a flat cut at the ankle keeps a few heel vertices: < 10 % of the foot's 325)
    for far, at_most in (("thigh_r", 5), ("calf_r", 0), ("foot_l", 30), ("spine_01", 5)):
        assert (c.W[kept, names.index(far)] >= 0.5).sum() <= at_most, far
    region = c.W[:, [names.index("thigh_l"), names.index("calf_l")]].sum(1) >= 0.5
    assert np.isin(np.flatnonzero(region), kept).mean() > 0.75
