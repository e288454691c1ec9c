import meshio
import numpy as np
import pytest
import trimesh

from tetmesh.tetgen import TetgenSettings, tetrahedralize
from tetmesh.vtu import skinning_fields, write_vtu


@pytest.fixture(scope="module")
def mesh():
    s = trimesh.creation.icosphere(subdivisions=1)
    return tetrahedralize(s.vertices, s.faces, TetgenSettings(max_volume=0.05, check_intersections=False))


def test_round_trip(mesh, tmp_path):
    n = mesh.n_nodes
    W = np.random.default_rng(0).random((n, 5))
    W /= W.sum(1, keepdims=True)
    pinned = np.full(n, -1)
    pinned[mesh.n_surface:][::3] = 2
    kin = np.zeros(n, bool)
    kin[:4] = True
    fields = skinning_fields(W, ["a", "b", "c", "d", "e"], kinematic=kin, pinned_bone=pinned, top=2)
    write_vtu(tmp_path / "m.vtu", mesh, fields)
    m = meshio.read(tmp_path / "m.vtu")
    np.testing.assert_array_equal(m.points, mesh.X)
    np.testing.assert_array_equal(m.cells_dict["tetra"], mesh.T)
    np.testing.assert_allclose(m.point_data["weights"], W)
    np.testing.assert_array_equal(m.point_data["dominant_bone"], W.argmax(1))
    np.testing.assert_array_equal(m.point_data["kinematic"], kin)
    np.testing.assert_array_equal(m.point_data["pinned"], pinned >= 0)
    assert len([k for k in m.point_data if k.startswith("w_")]) == 2


def test_bad_field_writes_nothing(mesh, tmp_path):
    with pytest.raises(ValueError, match="n_nodes"):
        write_vtu(tmp_path / "m.vtu", mesh, {"w": np.zeros(mesh.n_nodes - 1)})
    assert list(tmp_path.iterdir()) == []
