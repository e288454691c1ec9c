import numpy as np
import pytest
import torch

from qnn.export import export_torchscript, load_torchscript, verification_input
from qnn.infer import QNN


@pytest.mark.parametrize("kind", ["pca", "cnn"])
def test_torchscript_export_matches_eager_model(kind, trained_pca, trained_cnn, bar_data, tmp_path):
    r = {"pca": trained_pca, "cnn": trained_cnn}[kind]
    q = QNN.from_training(r, bar_data)
    m = load_torchscript(export_torchscript(q, tmp_path / f"{kind}.ts"))
    for B in (1, 9):                                        # batch size is not baked in
        x = verification_input(len(q.joints), batch=B, seed=B)
        with torch.no_grad():
            ref, got = q.model(x), m(x)
        assert ref.shape == (B, bar_data.n_vertices, 3)
        assert ref.abs().max() > 1e-4
        assert torch.equal(ref, got) or float((ref - got).abs().max()) < 1e-7
    x = torch.as_tensor(q.features(bar_data.theta[:3]))
    with torch.no_grad():
        got = m(x).double().numpy()
    assert np.allclose(got, q.d_local(bar_data.theta[:3]), atol=1e-7)


@pytest.mark.parametrize("kind", ["pca", "cnn"])
def test_onnx_export_matches_pytorch_in_onnxruntime(kind, trained_pca, trained_cnn, bar_data, tmp_path):
    import onnx
    from qnn.export import export_onnx, onnx_d_local, onnx_session
    r = {"pca": trained_pca, "cnn": trained_cnn}[kind]
    q = QNN.from_training(r, bar_data)
    path = export_onnx(q, tmp_path / f"{kind}.onnx")
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["fleshforge.joints"].split(",") == list(q.joints) and meta["fleshforge.kind"] == kind
    feats = q.features(bar_data.theta[:7])
    ref = q.d_local(bar_data.theta[:7])
    got = onnx_d_local(onnx_session(path), feats)
    assert got.shape == ref.shape and np.abs(ref).max() > 1e-4
    assert np.abs(got - ref).max() <= 1e-5


def test_onnx_export_refuses_a_model_that_does_not_reproduce(trained_pca, bar_data, tmp_path, monkeypatch):
    from qnn import export
    q = QNN.from_training(trained_pca, bar_data)
    monkeypatch.setattr(export, "onnx_max_diff", lambda qnn, path: 1.0)
    with pytest.raises(export.ExportError, match="differs from the eager model"):
        export.export_onnx(q, tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists() and not (tmp_path / "m.onnx.tmp").exists()
