import numpy as np
import pytest

from tetmesh import procedural, rig, scene, skinning
from tetmesh.procedural import bar, blob, from_scene


def _face_normals(c):
    p = c.V[c.F]
    return np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p.mean(axis=1)


@pytest.mark.parametrize("make", [bar, blob])
@pytest.mark.parametrize("resolution", [6, 24, 40])
def test_closed_outward_surfaces(make, resolution):
    c = make(resolution=resolution)
    m = c.surface()
    assert m.is_watertight and m.is_winding_consistent and m.euler_number == 2
    assert c.volume() > 0
    n, centre = _face_normals(c)
    assert np.all(np.linalg.norm(n, axis=1) > 0)        # no degenerate triangles
    if c.name == "bar":    # outward = away from the (shortened) axis segment
        L, r = 0.4, 0.05
        axis = np.c_[np.clip(centre[:, 0], r / 2, L - r / 2), np.zeros((len(centre), 2))]
        assert np.all(np.einsum("ij,ij->i", n, centre - axis) > 0)
    else:                  # a convex ellipsoid about the origin
        assert np.all(np.einsum("ij,ij->i", n, centre) > 0)


def test_volumes_converge_to_the_analytic_ones():
    err_bar = [abs(bar(resolution=k).volume() / (np.pi * 0.05 ** 2 * 0.4) - 1) for k in (12, 24, 48)]
    err_blob = [abs(blob(resolution=k).volume() / (4 / 3 * np.pi * 0.15 * 0.08 ** 2) - 1) for k in (12, 24, 48)]
    for e in (err_bar, err_blob):
        assert e[2] < e[1] < e[0] and e[1] < 0.03
        # inscribed polygons: the error falls ~4x per doubling (second order)
        assert 3.0 < e[0] / e[1] < 5.0 and 3.0 < e[1] / e[2] < 5.0


@pytest.mark.parametrize("make", [bar, blob])
def test_triangles_are_well_shaped(make):
    """No slivers for TetGen: every angle >= 25° (measured minimum 30°), edges within 3x."""
    p = make().V[make().F]
    e = [p[:, (i + 1) % 3] - p[:, i] for i in range(3)]
    cos = [np.einsum("ij,ij->i", e[i], -e[i - 1]) / np.linalg.norm(e[i], axis=1)
           / np.linalg.norm(e[i - 1], axis=1) for i in range(3)]
    assert np.degrees(np.arccos(np.clip(np.max(cos, axis=0), -1, 1))).min() > 25.0
    length = np.linalg.norm(np.stack(e), axis=2)
    assert length.max() / length.min() < 3.0


@pytest.mark.parametrize("make", [bar, blob])
def test_weights_sum_to_one_and_blend_smoothly(make):
    c = make()
    assert c.W.shape == (c.n_vertices, 2)
    assert np.abs(c.W.sum(1) - 1).max() < 1e-15 and c.W.min() >= 0
    x = c.V[:, 0]
    order = np.argsort(x)
    w = c.W[order, 1]
    assert np.all(np.diff(w) >= -1e-15)                 # monotone along the bone axis
    assert w[0] == 0.0 and w[-1] == 1.0
    blend = (c.W[:, 1] > 0) & (c.W[:, 1] < 1)
    assert blend.sum() > 3 * 6                          # several rings blend (smooth, not a step)


def test_bar_skeleton_is_an_elbow_at_the_middle():
    c = bar(length=0.5, radius=0.04)
    s = c.skeleton
    assert s.names == ("upper", "lower") and s.parents.tolist() == [-1, 0]
    assert np.allclose(s.tails[0], s.heads[1]) and np.allclose(s.heads[1], [0.25, 0, 0])
    assert np.allclose(c.V[:, 0].min(), 0.0) and np.allclose(c.V[:, 0].max(), 0.5)
    mid = np.isclose(c.V[:, 0], 0.25)
    assert mid.sum() > 0 and np.allclose(c.W[mid, 1], 0.5)
    far = c.V[:, 0] < 0.25 - 0.04
    assert np.all(c.W[far, 0] == 1.0)


def test_blob_moves_with_its_root():
    c = blob()
    s = c.skeleton
    th = rig.rest_pose(s)
    t = np.array([[0.0, 0.0, 0.3]])
    x = skinning.lbs(c.V, c.W, rig.forward_kinematics(s, th, t))[0]
    assert np.allclose(x, c.V + t)
    assert c.W[:, s.index("mass")].mean() > 0.7          # most of the flesh is on the mass bone


@pytest.mark.parametrize("make", [bar, blob])
def test_uvs_in_the_unit_square_without_flips(make):
    c = make()
    assert c.face_uv.shape == c.F.shape
    assert c.uv.min() >= 0 and c.uv.max() <= 1
    t = c.uv[c.face_uv]
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area = 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    assert np.all(area > 0)                              # one orientation: no folded charts
    assert 0.9 < area.sum() <= 1.0 + 1e-12               # and no overlaps (the chart fills the square)
    assert len(c.uv) > c.n_vertices                      # the seam duplicates uvs


def test_random_bar_poses_bend_only_the_elbow():
    c = bar()
    th = rig.random_poses(c.skeleton, 20, seed=3)
    assert rig.within_limits(c.skeleton, th).all()
    G = rig.forward_kinematics(c.skeleton, th)
    x = skinning.lbs(c.V, c.W, G)
    still = c.W[:, 0] == 1.0
    assert np.abs(x[:, still] - c.V[still]).max() < 1e-15
    assert np.abs(x[:, ~still] - c.V[~still]).max() > 0.05


def test_from_scene_dispatches():
    s = scene.load("bar")
    c = from_scene(s.character)
    assert c.name == "bar" and np.isclose(np.ptp(c.V[:, 0]), s.character.length)
    c = from_scene(scene.load("blob").character)
    assert c.name == "blob" and np.isclose(np.ptp(c.V[:, 1]), 2 * 0.08, rtol=0.01)
    a = from_scene(scene.load("arm").character)
    assert a.name == "anny_game_engine" and a.n_vertices == 13380


def test_bad_dimensions_are_errors():
    with pytest.raises(ValueError, match="radius"):
        bar(radius=-0.1)
    with pytest.raises(ValueError, match="length"):
        blob(length=float("nan"))
    with pytest.raises(ValueError, match="resolution"):
        bar(resolution=4)
    with pytest.raises(ValueError, match="shape"):
        from_scene(scene.CharacterSpec(source="procedural", shape="torus"))


def test_smoothstep_is_c1():
    s = np.linspace(-0.5, 1.5, 2001)
    f = procedural.smoothstep(s)
    df = np.gradient(f, s)
    assert f[0] == 0 and f[-1] == 1 and np.isclose(procedural.smoothstep(0.5), 0.5)
    assert np.abs(np.diff(df)).max() < 1e-2             # no jump in the slope
