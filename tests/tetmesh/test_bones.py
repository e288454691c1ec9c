from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from tetmesh.bones import capsules, pinned_nodes, segment_distances
from tetmesh.tetgen import TetgenSettings, tetrahedralize

R = 0.1


@pytest.fixture(scope="module")
def limb():
    """A capsule of radius 0.1 along z with two bones on its axis and one outside it."""
    s = trimesh.creation.capsule(height=0.6, radius=R, count=[24, 24])
    s.apply_translation(-s.bounds.mean(axis=0))
    mesh = tetrahedralize(s.vertices, s.faces, TetgenSettings(max_volume=2e-5, check_intersections=False))
    sk = SimpleNamespace(names=("lower", "upper", "outside"),
                         heads=np.array([[0, 0, -0.3], [0, 0, 0.0], [1.0, 0, 0]]),
                         tails=np.array([[0, 0, 0.0], [0, 0, 0.3], [1.2, 0, 0]]))
    return s, mesh, sk


def test_segment_distances():
    a, b = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]])
    P = np.array([[0.5, 2, 0], [-3, 4, 0], [1, 0, 0], [2, 0, 0]])
    np.testing.assert_allclose(segment_distances(P, a, b)[:, 0], [2, 5, 0, 1])
    np.testing.assert_allclose(segment_distances(P, a, a)[:, 0], np.linalg.norm(P, axis=1))


def test_capsule_radius_from_thickness(limb):
    s, mesh, sk = limb
    caps = capsules(sk, s.vertices, s.faces, ("lower", "upper", "outside"), radius_scale=0.4)
    assert set(caps.bone) == {0, 1}                               # the outside bone gets none
    assert len(caps.bone) == 8                                    # 4 pieces per bone
    # the flesh is 0.1 thick all along the axis (a little less between the facets)
    np.testing.assert_allclose(caps.radius, 0.4 * R, rtol=0.03)


def test_pinned_nodes_inside_capsules_not_on_surface(limb):
    s, mesh, sk = limb
    caps = capsules(sk, s.vertices, s.faces, ["lower", "upper"], radius_scale=0.5)
    nodes, bone = pinned_nodes(mesh, caps)
    assert len(nodes) > 10
    assert nodes.min() >= mesh.n_surface
    d = segment_distances(mesh.X, caps.a, caps.b) / caps.radius
    inside = d.min(axis=1) < 1
    inside[:mesh.n_surface] = False
    np.testing.assert_array_equal(nodes, np.flatnonzero(inside))  # exactly the interior nodes inside
    z = mesh.X[nodes, 2]
    assert np.all(bone[z < -0.01] == 0) and np.all(bone[z > 0.01] == 1)


def test_bad_inputs(limb):
    s, mesh, sk = limb
    with pytest.raises(ValueError, match="not in the rig"):
        capsules(sk, s.vertices, s.faces, ["femur"], 0.4)
    with pytest.raises(ValueError, match="radius_scale"):
        capsules(sk, s.vertices, s.faces, ["lower"], 1.5)


def test_procedural_bar_pins_both_bones():
    from tetmesh.procedural import bar
    c = bar()
    mesh = tetrahedralize(c.V, c.F, TetgenSettings(max_volume=4e-7, radius_edge=1.6, check_intersections=False))
    caps = capsules(c.skeleton, c.V, c.F, c.skeleton.names, radius_scale=0.4)
    nodes, bone = pinned_nodes(mesh, caps)
    assert set(bone) == {0, 1} and nodes.min() >= mesh.n_surface
    assert np.all(caps.radius < 0.4 * 0.05 * 1.01)                # never more than 0.4 x the radius
    # pinned nodes sit on their bone's side of the elbow
    elbow = c.skeleton.heads[1]
    axis = (c.skeleton.tails[1] - c.skeleton.heads[0]) / np.linalg.norm(c.skeleton.tails[1] - c.skeleton.heads[0])
    t = (mesh.X[nodes] - elbow) @ axis
    assert np.all(t[bone == 0] < 0.01) and np.all(t[bone == 1] > -0.01)


@pytest.fixture(scope="module")
def cube():
    """The unit cube [-0.5, 0.5]^3 meshed with interior nodes."""
    s = trimesh.creation.box((1.0, 1.0, 1.0)).subdivide().subdivide().subdivide()
    return tetrahedralize(s.vertices, s.faces, TetgenSettings(max_volume=1e-3, check_intersections=False))


def test_core_nodes_are_the_nodes_deeper_than_the_depth(cube):
    from tetmesh.bones import core_nodes
    P = cube.X[cube.n_surface:]
    depth = 0.5 - np.abs(P).max(axis=1)                       # distance to the nearest cube face
    assert (depth > 0.2).sum() >= 5 and (depth < 0.2).sum() >= 5
    got = core_nodes(cube, cube.F, 0.2)
    np.testing.assert_array_equal(got, cube.n_surface + np.flatnonzero(depth > 0.2))


def test_a_cap_is_not_flesh_so_nodes_beside_it_can_be_deep(cube):
    from tetmesh.bones import core_nodes
    top = (cube.X[cube.F][:, :, 2] > 0.5 - 1e-9).all(axis=1)  # the top face: a region's cut
    P = cube.X[cube.n_surface:]
    depth = np.minimum(0.5 - np.abs(P[:, :2]).max(axis=1), P[:, 2] + 0.5)
    got = core_nodes(cube, cube.F[~top], 0.2)
    np.testing.assert_array_equal(got, cube.n_surface + np.flatnonzero(depth > 0.2))
    near_top = cube.n_surface + np.flatnonzero((P[:, 2] > 0.35) & (depth > 0.2))
    assert len(near_top) and np.isin(near_top, got).all()     # within 0.15 of the cut, yet deep
    assert not np.isin(near_top, core_nodes(cube, cube.F, 0.2)).any()
    with pytest.raises(ValueError, match="must be > 0"):
        core_nodes(cube, cube.F, 0.0)
    with pytest.raises(ValueError, match="every surface triangle is a cap"):
        core_nodes(cube, cube.F[:0], 0.1)
