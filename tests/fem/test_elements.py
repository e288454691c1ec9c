import numpy as np
import pytest

from fem.elements import DegenerateElementError, deformation_gradients, nodal_forces, rest_elements
from fem.problem import box_mesh


def test_gradients_reproduce_affine_maps_and_volumes():
    mesh = box_mesh((3, 2, 2), (1.5, 1.0, 0.5))
    e = rest_elements(mesh.X, mesh.T)
    assert np.isclose(e.volumes.sum(), 1.5 * 1.0 * 0.5, rtol=1e-13)
    rng = np.random.default_rng(1)
    A, b = np.eye(3) + 0.3 * rng.standard_normal((3, 3)), rng.standard_normal(3)
    F = deformation_gradients(e, mesh.X @ A.T + b)
    assert np.abs(F - A).max() < 1e-13
    assert np.abs(e.gradients.sum(axis=1)).max() < 1e-12   # partition of unity
    assert np.abs(np.einsum("mij,mjk->mik", e.Dm_inv, np.linalg.inv(e.Dm_inv)) - np.eye(3)).max() < 1e-12


def test_nodal_forces_balance():
    mesh = box_mesh((2, 2, 2))
    e = rest_elements(mesh.X, mesh.T)
    P = np.random.default_rng(0).standard_normal((e.n_tets, 3, 3))
    f = nodal_forces(e, P)
    assert np.abs(f).max() > 1e-3
    assert np.abs(f.sum(axis=1)).max() < 1e-13      # forces of one element sum to zero


@pytest.mark.parametrize("scale", [0.0, 1e-14, -1.0])
def test_degenerate_or_inverted_rest_element_is_an_error(scale):
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    X[3, 2] = scale
    with pytest.raises(DegenerateElementError, match="zero or negative volume"):
        rest_elements(X, np.array([[0, 1, 2, 3]]))


def test_bad_shapes_are_errors():
    with pytest.raises(ValueError, match=r"\(m, 4\)"):
        rest_elements(np.zeros((4, 3)), np.zeros((1, 3), dtype=int))
    with pytest.raises(ValueError, match="outside"):
        rest_elements(np.eye(4, 3), np.array([[0, 1, 2, 7]]))
