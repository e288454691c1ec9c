"""Mesh conventions: the tet boundary is outward and matches fem's box mesher face for face."""
import numpy as np
import pytest

from fem.problem import box_mesh
from tetmesh.mesh import TetMesh, boundary_faces


def _rotated_to_min(F):
    """Each triangle started at its smallest vertex (orientation kept), rows sorted."""
    r = np.argmin(F, axis=1)
    G = F[np.arange(len(F))[:, None], (r[:, None] + np.arange(3)) % 3]
    return G[np.lexsort(G.T[::-1])]


@pytest.mark.parametrize("cells", [(1, 1, 1), (3, 2, 1), (2, 3, 4)])
def test_boundary_faces_are_the_box_meshers_faces_outward(cells):
    m = box_mesh(cells, (1.0, 0.5, 2.0), (0.1, -0.2, 0.3))
    B = boundary_faces(m.T)
    nx, ny, nz = cells
    assert len(B) == 4 * (nx * ny + ny * nz + nx * nz)
    np.testing.assert_array_equal(_rotated_to_min(B), _rotated_to_min(m.F))
    n = np.cross(m.X[B[:, 1]] - m.X[B[:, 0]], m.X[B[:, 2]] - m.X[B[:, 0]])
    outward = ((m.X[B].mean(axis=1) - m.X.mean(axis=0)) * n).sum(axis=1)
    assert (outward > 0).all()
    assert set(np.unique(B)) == set(range(m.n_surface))       # the surface nodes come first


def test_shape_errors_name_the_array():
    with pytest.raises(ValueError, match="T must be"):
        TetMesh(np.zeros((4, 3)), np.zeros((1, 3), int), np.zeros((0, 3), int), 0)
