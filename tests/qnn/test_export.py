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
