import numpy as np
import pytest
import trimesh

from tetmesh import tetgen
from tetmesh.quality import radius_edge_ratios
from tetmesh.tetgen import (SelfIntersectionError, SurfaceError, TetgenError, TetgenSettings,
                            self_intersections, tetrahedralize)


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=2, radius=1.0)


@pytest.fixture(scope="module")
def sphere_mesh(sphere):
    return tetrahedralize(sphere.vertices, sphere.faces, TetgenSettings(max_volume=0.01, radius_edge=1.5))


def overlapping_boxes():
    a, b = trimesh.creation.box(), trimesh.creation.box()
    b.apply_translation([0.5, 0.3, 0.2])
    return trimesh.util.concatenate([a, b])


def test_boundary_preserved(sphere, sphere_mesh):
    m = sphere_mesh
    assert m.n_surface == len(sphere.vertices)
    assert m.n_nodes > m.n_surface                       # interior Steiner points were added
    np.testing.assert_array_equal(m.X[:m.n_surface], sphere.vertices)
    np.testing.assert_array_equal(m.F, sphere.faces)     # outward input faces come back unchanged


def test_volumes_positive_and_quality_bound(sphere_mesh):
    assert sphere_mesh.volumes().min() > 0
    assert radius_edge_ratios(sphere_mesh.X, sphere_mesh.T).max() <= 1.5 + 1e-6
    assert sphere_mesh.volumes().max() <= 0.01 * (1 + 1e-9)


def test_inward_faces_are_returned_outward(sphere):
    F_in = sphere.faces[:, ::-1]
    m = tetrahedralize(sphere.vertices, F_in, TetgenSettings(check_intersections=False))
    np.testing.assert_array_equal(np.sort(m.F, axis=1), np.sort(F_in, axis=1))
    assert trimesh.Trimesh(m.X[:m.n_surface], m.F, process=False).volume > 0


def test_workdir_receives_files_on_success(sphere, tmp_path):
    tetrahedralize(sphere.vertices, sphere.faces, workdir=tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"surface.smesh", "surface.1.node", "surface.1.ele"}


def test_open_surface_is_rejected_and_nothing_written(sphere, tmp_path):
    F = sphere.faces[1:]
    V = sphere.vertices
    with pytest.raises(SurfaceError, match=r"not watertight: 3 open edges"):
        tetrahedralize(V, F, workdir=tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_self_intersection_lists_faces(tmp_path):
    m = overlapping_boxes()
    with pytest.raises(SelfIntersectionError) as e:
        tetrahedralize(m.vertices, m.faces, workdir=tmp_path / "out")
    faces = e.value.faces
    assert len(faces) == 12 and set(faces) & set(range(12)) and set(faces) & set(range(12, 24))
    assert "12 faces" in str(e.value) and str(faces[0]) in str(e.value)
    assert not (tmp_path / "out").exists()
    np.testing.assert_array_equal(self_intersections(m.vertices, m.faces), faces)


def test_clean_surface_has_no_intersections(sphere):
    assert len(self_intersections(sphere.vertices, sphere.faces)) == 0


def test_tetgen_abort_message_is_surfaced():
    m = overlapping_boxes()
    with pytest.raises(TetgenError) as e:
        tetrahedralize(m.vertices, m.faces, TetgenSettings(check_intersections=False))
    assert e.value.returncode not in (0, None)
    assert "intersect" in e.value.message and "intersect" in str(e.value)


def test_missing_binary_says_how_to_install(sphere, monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(TetgenError, match="apt-get install tetgen"):
        tetrahedralize(sphere.vertices, sphere.faces)
    monkeypatch.undo()
    monkeypatch.setattr(tetgen, "TETGEN", "tetgen-not-installed")
    with pytest.raises(TetgenError, match="make install"):
        tetrahedralize(sphere.vertices, sphere.faces)


@pytest.mark.parametrize("kw", [dict(radius_edge=0.9), dict(min_dihedral=35.0), dict(max_volume=-1.0)])
def test_bad_settings(sphere, kw):
    with pytest.raises(ValueError):
        tetrahedralize(sphere.vertices, sphere.faces, TetgenSettings(**kw))


def test_unused_vertex_is_rejected(sphere):
    V = np.vstack([sphere.vertices, [[0.0, 0.0, 0.0]]])
    with pytest.raises(SurfaceError, match="used by no face"):
        tetrahedralize(V, sphere.faces)
