"""Sobolev training: exact derivatives give a zero term, jvp agrees with finite differences,
derivative data lowers the held-out derivative error, a file without it names the fix."""
import dataclasses

import numpy as np
import pytest
import torch

from qnn.config import ConfigError, TrainConfig
from qnn.data import DatasetError, load_quasistatic
from qnn.models import build_model, pca_basis
from qnn.skin import rotation_feature_derivatives
from qnn.sobolev import (coefficient_targets, directions, normalised_jvp, sensitivity_error, sobolev_loss,
                         sobolev_loss_coefficients, sobolev_targets)
from qnn.synthetic import bar_dataset
from qnn.train import Split, evaluate, train
from qnn.uvmap import uv_samples
from qnn_helpers import SMALL_CNN, SMALL_PCA


def _euler(t):
    """Rz Ry Rx in torch (independent of qnn.skin), t : (..., 3) -> (..., 3, 3)."""
    c, s = torch.cos(t), torch.sin(t)
    o, z = torch.ones_like(t[..., 0]), torch.zeros_like(t[..., 0])
    Rx = torch.stack([o, z, z, z, c[..., 0], -s[..., 0], z, s[..., 0], c[..., 0]], -1).reshape(t.shape[:-1] + (3, 3))
    Ry = torch.stack([c[..., 1], z, s[..., 1], z, o, z, -s[..., 1], z, c[..., 1]], -1).reshape(t.shape[:-1] + (3, 3))
    Rz = torch.stack([c[..., 2], -s[..., 2], z, s[..., 2], c[..., 2], z, z, z, o], -1).reshape(t.shape[:-1] + (3, 3))
    return Rz @ Ry @ Rx


def _features(theta, jidx):
    return _euler(theta[:, jidx]).reshape(len(theta), -1)


def _model(kind, data, seed=0, modes=12):
    torch.manual_seed(seed)
    y = data.d_local.astype(np.float64)
    mean, std = y.mean((0, 1)), y.std((0, 1))
    if kind == "pca":
        m = build_model("pca", 18, SMALL_PCA, mean=mean, std=std, pca=pca_basis((y - mean) / std, modes))
    else:
        pts = uv_samples(data.F, data.face_uv, data.uv, data.n_vertices)
        m = build_model("cnn", 18, SMALL_CNN, points=pts, n=data.n_vertices, mean=mean, std=std)
    return m.double().eval()


@pytest.fixture(scope="module")
def sens_data(tmp_path_factory):
    return load_quasistatic(bar_dataset(tmp_path_factory.mktemp("sob") / "bar.h5", poses=120, resolution=12,
                                        sensitivity=True))


def _own_targets(model, data, jidx):
    """The data with dd_local replaced by the model's own autograd Jacobian (m/rad)."""
    theta = torch.as_tensor(data.theta)
    dd = np.stack([torch.autograd.functional.jacobian(lambda t: model(_features(t[None], jidx))[0], th)
                   .reshape(data.n_vertices, 3, -1).permute(2, 0, 1).numpy() for th in theta])
    assert np.abs(dd).max() > 1e-6                # not a trivially flat map
    return dataclasses.replace(data, dd_local=dd, sens_columns=np.arange(6), has_sens=np.ones(len(dd), bool))


@pytest.mark.parametrize("kind", ["pca", "cnn"])
@pytest.mark.parametrize("r", [2, 0])
def test_the_term_vanishes_for_the_map_that_made_the_targets_and_not_for_another(sens_data, kind, r):
    data = sens_data.subset(np.arange(8))
    jidx = np.array([0, 1])
    model = _model(kind, data)
    own = _own_targets(model, data, jidx)
    sob = sobolev_targets(own, jidx, model.std.reshape(3).numpy())
    X = _features(torch.as_tensor(data.theta), jidx)
    V = directions(len(X), 6, r, torch.Generator().manual_seed(0), torch.float64)
    scale = float(torch.mean(sob.dY.double() ** 2))
    exact = float(sobolev_loss(model, X, sob.dX.double(), sob.dY.double(), V))
    other = _model(kind, data, seed=1)
    wrong = float(sobolev_loss(other, X, sob.dX.double(), sob.dY.double(), V))
    assert scale > 1e-9 and exact < 1e-10 * scale and wrong > 1e-3 * scale


def test_the_coefficient_space_term_is_the_surface_term_with_its_gradient(sens_data):
    # the dataset's own sensitivities: partly outside a 2-mode basis, so the missed part counts
    data = sens_data.subset(np.arange(16))
    jidx = np.array([0, 1])
    model = _model("pca", data, modes=2)
    sob = sobolev_targets(data, jidx, model.std.reshape(3).numpy())
    coef = coefficient_targets(sob, model.decoder.basis)
    X = _features(torch.as_tensor(data.theta), jidx)
    V = directions(len(X), 6, 2, torch.Generator().manual_seed(0), torch.float64)
    params = [p for p in model.parameters() if p.requires_grad]
    full = sobolev_loss(model, X, sob.dX.double(), sob.dY.double(), V)
    fast = sobolev_loss_coefficients(model, X, coef.dX.double(), coef.dC.double(), coef.perp, coef.size, V)
    g_full, g_fast = torch.autograd.grad(full, params), torch.autograd.grad(fast, params)
    missed = float(torch.einsum("bmk,bkl,bml->", V, coef.perp, V)) / (V.shape[0] * V.shape[1] * coef.size)
    assert 0.01 * float(full) < missed < float(full)
    assert float(fast) == pytest.approx(float(full), rel=1e-6)      # dC is stored in float32
    for a, b in zip(g_full, g_fast):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-7 * float(torch.abs(a).max()))
    assert max(float(torch.abs(a).max()) for a in g_full) > 0


@pytest.mark.parametrize("kind", ["pca", "cnn"])
def test_the_directional_derivative_matches_central_differences(sens_data, kind):
    data = sens_data.subset(np.arange(6))
    jidx = np.array([1, 0])
    model = _model(kind, data)
    v = np.random.default_rng(0).normal(size=6)
    v /= np.linalg.norm(v)
    T = np.einsum("k,pki->pi", v, rotation_feature_derivatives(data.theta, jidx, np.arange(6)))
    X = _features(torch.as_tensor(data.theta), jidx)
    _, d = normalised_jvp(model, X, torch.as_tensor(T))
    h = 1e-6
    step = torch.as_tensor(h * v.reshape(2, 3))
    with torch.no_grad():
        fd = (model.normalised(_features(torch.as_tensor(data.theta) + step, jidx))
              - model.normalised(_features(torch.as_tensor(data.theta) - step, jidx))) / (2 * h)
    assert float(d.norm()) > 1e-6
    assert float((d - fd).norm() / fd.norm()) < 1e-4


def test_angles_of_bones_the_network_does_not_take_are_left_out(sens_data):
    sob = sobolev_targets(sens_data, np.array([1]), np.ones(3))
    assert sob.columns.tolist() == [3, 4, 5] and sob.dX.shape == (sens_data.n_poses, 3, 9)
    assert np.allclose(sob.dY.numpy(), sens_data.dd_local[:, 3:])
    with pytest.raises(DatasetError, match="none of the sensitivity's angles"):
        sobolev_targets(dataclasses.replace(sens_data, sens_columns=np.arange(3)), np.array([1]), np.ones(3))


def test_derivative_data_lowers_the_held_out_derivative_error(sens_data):
    split = Split(np.arange(16), np.arange(16, 32), np.arange(32, 120))
    base = dict(max_epochs=120, patience=120, progress=False, batch_size=16, lr=3e-3, threads=1, seed=0)
    out = {}
    for w in (0.0, 1.0):
        r = train(sens_data, "pca", SMALL_PCA, TrainConfig(sobolev_weight=w, **base), split)
        out[w] = (sensitivity_error(r.model, sens_data, r.joint_index, split.test),
                  evaluate(r.model, sens_data, r.joint_index, split.test).qnn.mean_mm, r.history)
    assert "sobolev" in out[1.0][2] and "sobolev" not in out[0.0][2]
    assert out[1.0][0] < 0.7 * out[0.0][0]        # derivative error on poses never seen
    assert out[1.0][1] < out[0.0][1]              # and the values there are no worse


def test_a_file_without_the_sensitivity_names_the_fix(bar_data):
    with pytest.raises(DatasetError, match=r"no sensitivity dd_local.*rerun `fleshforge dataset"):
        train(bar_data, "pca", SMALL_PCA, TrainConfig(sobolev_weight=1.0, max_epochs=1, progress=False))
    train(bar_data, "pca", SMALL_PCA, TrainConfig(max_epochs=1, progress=False))   # w = 0 needs none


def test_sensitivity_reads_back_and_subsets_with_the_poses(sens_data):
    assert sens_data.dd_local.shape == (120, 6, sens_data.n_vertices, 3) and sens_data.has_sens.all()
    sub = sens_data.subset(np.array([5, 2]))
    assert np.array_equal(sub.dd_local, sens_data.dd_local[[5, 2]]) and sub.has_sens.shape == (2,)
    assert np.abs(sens_data.dd_local[:, 3:]).max() > 1e-3 and np.abs(sens_data.dd_local[:, :3]).max() == 0


@pytest.mark.parametrize("bad", [{"sobolev_weight": -1.0}, {"sobolev_directions": -1}, {"sobolev_weigth": 1.0}])
def test_bad_sobolev_settings_are_errors(bad):
    with pytest.raises(ConfigError):
        TrainConfig.from_dict(bad)
