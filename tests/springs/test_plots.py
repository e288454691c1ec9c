import matplotlib.image as mpimg
import numpy as np
import pytest

from springs.plots import error_curves_png, error_vs_cost_png, param_heatmap_png, stability_png


def _octahedron():
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    return V, F


def _image(path):
    img = mpimg.imread(path)
    assert img.shape[0] > 200 and img.shape[1] > 200
    return img


def test_line_charts(tmp_path):
    p1 = error_vs_cost_png(tmp_path / "a" / "cost.png", {
        "closed form": ([0.1], [0.0]),
        "rk4": ([0.2, 0.4, 0.8], [1e-3, 1e-5, 1e-7], ["h=1", "h=1/2", "h=1/4"]),
        "explicit euler": ([0.1, 0.2], [np.inf, 1e-1])})
    t = np.linspace(0, 1, 20)
    p2 = stability_png(tmp_path / "stab.png", t, np.sin(t), {"euler": np.exp(10 * t)})
    p3 = error_curves_png(tmp_path / "curves.png", t, {"skinning": t, "qnn": t / 2})
    for p in (p1, p2, p3):
        img = _image(p)
        assert img[..., :3].std() > 0.01     # something drawn, not blank


def test_heatmap_colours_follow_values(tmp_path):
    V, F = _octahedron()
    vals = V[:, 0] * 10.0                        # signed: diverging map, centred at 0
    p = param_heatmap_png(tmp_path / "kd2.png", V, F, vals, "kd^2 - 4ks")
    img = _image(p)[..., :3]
    # red (positive, +x side) and blue (negative) both present in the front view
    red = (img[..., 0] > 0.6) & (img[..., 2] < 0.4)
    blue = (img[..., 2] > 0.6) & (img[..., 0] < 0.4)
    assert red.sum() > 100 and blue.sum() > 100


def test_heatmap_bad_input(tmp_path):
    V, F = _octahedron()
    with pytest.raises(ValueError, match="values"):
        param_heatmap_png(tmp_path / "x.png", V, F, np.ones(5), "t")
    with pytest.raises(ValueError, match="F must be"):
        param_heatmap_png(tmp_path / "x.png", V, F + 10, np.ones(6), "t")
    with pytest.raises(ValueError, match="front must not be parallel"):
        param_heatmap_png(tmp_path / "x.png", V, F, np.ones(6), "t", up=(0, 0, 1),
                          front=(0, 0, 2))


def test_heatmap_draws_nan_vertices_grey(tmp_path):
    V, F = _octahedron()
    vals = np.where(V[:, 0] > 0, np.nan, 1.0 + V[:, 1])      # the +x vertex has no value
    img = _image(param_heatmap_png(tmp_path / "n.png", V, F, vals, "t"))[..., :3]
    grey = (np.abs(img - 0.85) < 0.02).all(axis=-1)
    assert grey.sum() > 100
    with pytest.raises(ValueError, match="values"):
        param_heatmap_png(tmp_path / "x.png", V, F, np.full(6, np.nan), "t")
    with pytest.raises(ValueError, match="values"):
        param_heatmap_png(tmp_path / "x.png", V, F, np.r_[np.inf, np.ones(5)], "t")
