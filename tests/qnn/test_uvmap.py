import numpy as np
import pytest
import torch

from qnn_helpers import flat_grid
from qnn import uvmap
from qnn.models import UVReadback
from qnn.synthetic import bar_surface


def smooth_field(X):
    return np.stack([np.sin(8 * X[:, 0]) * X[:, 1] * 20, np.cos(10 * X[:, 2]) + 10 * X[:, 0] ** 2,
                     500 * X[:, 1] * X[:, 2]], 1)


def roundtrip_error(V, F, uv, face_uv, values, R):
    r = uvmap.rasterise(uv, face_uv, R)
    img = uvmap.image(r, F, values)
    back = uvmap.readback(img, uvmap.uv_samples(F, face_uv, uv), len(V))
    return np.abs(back - values).max()


@pytest.mark.parametrize("R", [32, 64, 128])
def test_linear_field_is_reproduced_exactly_across_seam_and_border(R):
    V, F, uv, face_uv = flat_grid(10)
    f = np.stack([3 * V[:, 0] - 2 * V[:, 1] + 1, V[:, 1], -V[:, 0]], 1)
    assert np.abs(f).max() > 1
    assert roundtrip_error(V, F, uv, face_uv, f, R) < 1e-9


def test_smooth_field_converges_second_order_on_bar():
    """Mesh and image refined together (h_mesh ~ h_px): error ~ O(h²)."""
    errs = []
    for m, R in ((24, 64), (48, 128)):
        s = bar_surface(m)
        f = smooth_field(s.V)
        errs.append(roundtrip_error(s.V, s.F, s.uv, s.face_uv, f, R))
    rate = np.log2(errs[0] / errs[1])
    assert errs[1] < 0.01 * np.abs(smooth_field(bar_surface(48).V)).max()
    assert rate > 1.7, (errs, rate)


def test_fill_covers_every_pixel_with_a_valid_triangle():
    s = bar_surface(16)
    r = uvmap.rasterise(s.uv, s.face_uv, 64)
    assert 0.5 < r.covered.mean() < 0.95
    assert r.tri.min() >= 0 and r.tri.max() < len(s.F)
    assert np.allclose(r.bary.sum(-1), 1.0)
    assert (r.bary[r.covered] >= -1e-9).all()
    assert (r.bary[~r.covered] < -1e-9).any()       # outside: extrapolated weights


def test_numpy_sampling_matches_torch_grid_sample():
    rng = np.random.default_rng(0)
    img = rng.normal(size=(16, 16, 3))
    uv = rng.uniform(-0.05, 1.05, (50, 2))           # also outside: border clamp
    ref = uvmap.sample(img, uv)
    rb = UVReadback(uv, np.arange(50), 50)
    got = rb(torch.as_tensor(img, dtype=torch.float32).permute(2, 0, 1)[None])[0].numpy()
    assert np.abs(ref).max() > 0.1
    assert np.allclose(got, ref, atol=1e-5)


def test_seam_vertices_average_their_copies():
    uv_vertex = np.array([0, 1, 1, 2])
    samples = np.array([[1.0], [2.0], [4.0], [5.0]])
    assert np.allclose(uvmap.vertex_average(samples, uv_vertex, 3).ravel(), [1, 3, 5])
    rb = UVReadback(np.zeros((4, 2)), uv_vertex, 3)
    img = torch.zeros(1, 1, 4, 4)
    assert rb(img).shape == (1, 3, 1)


def test_read_back_points_are_distinct_vertex_uv_pairs():
    F = np.array([[0, 1, 2], [0, 2, 3]])
    face_uv = np.array([[0, 1, 2], [4, 2, 2]])          # vertex 0 on a seam; uv 2 shared by 2 and 3
    uv = np.arange(12.0).reshape(6, 2)                  # uv 3 and 5 unused
    p = uvmap.uv_samples(F, face_uv, uv)
    assert p.vertex.tolist() == [0, 0, 1, 2, 3]
    assert np.array_equal(p.uv, uv[[0, 4, 1, 2, 2]])
    with pytest.raises(ValueError, match=r"1 vertices \(e.g. \[4\]\) are in no face"):
        uvmap.uv_samples(F, face_uv, uv, n=5)
    with pytest.raises(ValueError, match="no UV entry"):
        uvmap.vertex_average(np.ones((2, 1)), np.array([0, 0]), 2)


def test_rasterising_a_large_layout():
    """A ~31k-triangle layout rasterises (its speed: bench/fast_paths.py)."""
    s = bar_surface(110)
    assert len(s.F) > 26000
    r = uvmap.rasterise(s.uv, s.face_uv, 128)
    assert r.covered.sum() > 0.5 * 128 * 128
