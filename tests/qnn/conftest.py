"""Shared fixtures: a small synthetic bar dataset and models trained on it once."""
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from qnn.config import TrainConfig  # noqa: E402
from qnn.data import load_quasistatic  # noqa: E402
from qnn.synthetic import bar_dataset, bar_rig, bar_surface  # noqa: E402
from qnn.train import train  # noqa: E402

torch.set_num_threads(1)

from qnn_helpers import FAST, SMALL_CNN, SMALL_PCA  # noqa: E402


@pytest.fixture(scope="session")
def bar_path(tmp_path_factory):
    return bar_dataset(tmp_path_factory.mktemp("qnn") / "bar.h5", poses=160, resolution=12, qs_solve_s=2.5)


@pytest.fixture(scope="session")
def bar_data(bar_path):
    return load_quasistatic(bar_path)


@pytest.fixture(scope="session")
def bar_skin():
    return bar_rig(bar_surface(12))


@pytest.fixture(scope="session")
def trained_pca(bar_data):
    return train(bar_data, "pca", SMALL_PCA, TrainConfig(max_epochs=80, **FAST))


@pytest.fixture(scope="session")
def trained_cnn(bar_data):
    return train(bar_data, "cnn", SMALL_CNN, TrainConfig(max_epochs=40, **FAST))


@pytest.fixture(scope="session", params=["pca", "cnn"])
def trained(request, trained_pca, trained_cnn):
    return {"pca": trained_pca, "cnn": trained_cnn}[request.param]
