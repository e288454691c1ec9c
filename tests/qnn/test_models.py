import numpy as np
import pytest
import torch
from torch import nn

from qnn import uvmap
from qnn.config import CNNConfig, PCAMLPConfig
from qnn.models import UVReadback, build_model, leading_modes, pca_basis
from qnn.synthetic import bar_surface


def _bar_model(cfg, n_in=18):
    s = bar_surface(12)
    pts = uvmap.uv_samples(s.F, s.face_uv, s.uv)
    return s, build_model("cnn", n_in, cfg, points=pts, n=len(s.V))


def test_default_decoder_is_jin_2020():
    s, m = _bar_model(CNNConfig(), n_in=90)
    dec = m.decoder
    convt = [l for l in dec.up if isinstance(l, nn.ConvTranspose2d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size, c.stride, c.padding) for c in convt] == \
        [(64, 32, (4, 4), (2, 2), (1, 1)), (32, 16, (4, 4), (2, 2), (1, 1)), (16, 8, (4, 4), (2, 2), (1, 1))]
    assert dec.fc[0].out_features == 128 and dec.fc[3].out_features == 64 * 16 * 16
    m.eval()
    with torch.no_grad():
        img = dec.image(torch.zeros(2, 90))
        out = m(torch.zeros(2, 90))
    assert img.shape == (2, 3, 128, 128)
    assert out.shape == (2, len(s.V), 3)


def test_cnn_output_is_the_readback_of_its_image():
    cfg = CNNConfig(hidden=16, base_channels=8, base_resolution=8, blocks=3)
    s, m = _bar_model(cfg)
    m.eval()
    x = torch.randn(3, 18)
    with torch.no_grad():
        img = m.decoder.image(x)[1].permute(1, 2, 0).double().numpy()
        out = m.normalised(x)[1].double().numpy()
    ref = uvmap.readback(img, uvmap.uv_samples(s.F, s.face_uv, s.uv), len(s.V))
    assert np.abs(ref).max() > 1e-3
    assert np.allclose(out, ref, atol=1e-5)


def test_normalisation_is_applied():
    cfg = CNNConfig(hidden=16, base_channels=8, base_resolution=4, blocks=2)
    s = bar_surface(8)
    pts = uvmap.uv_samples(s.F, s.face_uv, s.uv)
    m = build_model("cnn", 9, cfg, points=pts, n=len(s.V), mean=[1, 2, 3], std=[10, 20, 30]).eval()
    x = torch.randn(2, 9)
    with torch.no_grad():
        assert torch.allclose(m(x), m.normalised(x) * torch.tensor([10., 20, 30]) + torch.tensor([1., 2, 3]))


def test_pca_basis_captures_low_rank_data_exactly():
    rng = np.random.default_rng(0)
    y = (rng.normal(size=(50, 3)) @ rng.normal(size=(3, 20 * 3))).reshape(50, 20, 3) + 0.5
    p = pca_basis(y, 5)
    B = p["basis"].double().numpy()
    assert B.shape == (5, 60) and np.allclose(B @ B.T, np.eye(5), atol=1e-5)
    assert p["explained"] > 1 - 1e-9
    Y = y.reshape(50, -1) - p["mean"].double().numpy()
    assert np.allclose((Y @ B[:3].T) @ B[:3], Y, atol=1e-4)


def test_leading_modes_by_lanczos_are_the_full_svds_to_round_off():
    """Past the full-SVD size the k leading triplets come from svds: the same singular values and
    vectors as numpy's full SVD (signed the same way), the same on every call."""
    rng = np.random.default_rng(2)
    M, D, k = 700, 3000, 32                            # 2.1e6 entries, 4k < M: the Lanczos path
    U, _ = np.linalg.qr(rng.normal(size=(M, 80)))
    V, _ = np.linalg.qr(rng.normal(size=(D, 80)))
    A = (U * np.geomspace(10.0, 1e-3, 80)) @ V.T + 1e-6 * rng.normal(size=(M, D))
    s, Vt = leading_modes(A, k)
    _, s_full, Vt_full = np.linalg.svd(A, full_matrices=False)
    assert s.shape == (k,) and np.all(np.diff(s) <= 0)
    assert np.allclose(s, s_full[:k], rtol=1e-10)
    flip = np.sign(Vt_full[np.arange(k), np.argmax(np.abs(Vt_full[:k]), axis=1)])
    assert np.allclose(Vt, Vt_full[:k] * flip[:, None], atol=1e-8)
    assert np.all(Vt[np.arange(k), np.argmax(np.abs(Vt), axis=1)] > 0)
    again = leading_modes(A, k)
    assert np.array_equal(again[0], s) and np.array_equal(again[1], Vt)
    small_s, small_Vt = leading_modes(A[:50, :200], 80)          # the full SVD, at most min(M, D) modes
    assert small_s.shape == (50,) and np.allclose(small_Vt @ small_Vt.T, np.eye(50), atol=1e-10)


def test_pca_basis_with_tangents_spans_from_three_poses_what_values_alone_cannot():
    """A field quadratic in two angles lives in 5 modes (2 linear, 3 quadratic). Three poses'
    centred values span at most 2 of them; with each pose's two derivatives the basis holds
    all 5 and reproduces poses it never saw."""
    rng = np.random.default_rng(1)
    modes = rng.normal(size=(5, 40 * 3))

    def field(t):
        a, b = t[..., 0], t[..., 1]
        return np.stack([a, b, a * a, a * b, b * b], -1) @ modes

    def jac(t):                                    # (P, 2 angles, 120)
        a, b = t[:, 0], t[:, 1]
        z, o = np.zeros_like(a), np.ones_like(a)
        return np.stack([np.stack([o, z, 2 * a, b, z], -1), np.stack([z, o, z, a, 2 * b], -1)], 1) @ modes
    train, unseen = rng.uniform(-1, 1, (3, 2)), rng.uniform(-1, 1, (20, 2))
    y, tangents = field(train).reshape(3, 40, 3), 0.5 * jac(train).reshape(6, 40, 3)

    def residual(p):
        B, mu = p["basis"].double().numpy(), p["mean"].double().numpy()
        Y = field(unseen) - mu
        return np.linalg.norm(Y - (Y @ B.T) @ B) / np.linalg.norm(Y)
    values, both = pca_basis(y, 5), pca_basis(y, 5, tangents)
    assert values["basis"].shape[0] == 3 and residual(values) > 0.05
    assert both["basis"].shape[0] == 5 and residual(both) < 1e-5
    assert both["explained"] > 1 - 1e-6 and np.isclose(values["explained"], 1.0)
    assert pca_basis(y, 5, tangents[:0])["basis"].shape == values["basis"].shape


def test_pca_decoder_maps_zero_coefficients_to_the_mean():
    rng = np.random.default_rng(0)
    p = pca_basis(rng.normal(size=(30, 10, 3)), 4)
    m = build_model("pca", 9, PCAMLPConfig(components=4, hidden=(8,)), pca=p).eval()
    with torch.no_grad():
        for l in m.decoder.mlp:
            if isinstance(l, nn.Linear):
                l.weight.zero_()
                l.bias.zero_()
        out = m(torch.randn(2, 9))
    assert out.shape == (2, 10, 3)
    assert torch.allclose(out[0], p["mean"].reshape(10, 3))


def test_readback_refuses_vertices_without_uv():
    with pytest.raises(ValueError, match="no UV entry"):
        UVReadback(np.zeros((2, 2)), np.array([0, 0]), 2)
    with pytest.raises(ValueError, match="'cnn' or 'pca'"):
        build_model("gnn", 9, CNNConfig())
