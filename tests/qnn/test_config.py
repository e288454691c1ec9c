import pytest

from qnn.config import CNNConfig, ConfigError, PCAMLPConfig, TrainConfig


def test_defaults_are_the_published_decoder():
    c = CNNConfig()
    assert (c.hidden, c.base_channels, c.base_resolution, c.blocks, c.resolution) == (128, 64, 16, 3, 128)
    assert TrainConfig().lr == 1e-3 and TrainConfig().fractions == (0.8, 0.1, 0.1)


@pytest.mark.parametrize("cls,key", [(CNNConfig, "channels"), (PCAMLPConfig, "n_components"), (TrainConfig, "lr_")])
def test_unknown_key_is_named(cls, key):
    with pytest.raises(ConfigError, match=f"unknown key '{key}'"):
        cls.from_dict({key: 1})


def test_types_and_ranges_are_checked():
    with pytest.raises(ConfigError, match="blocks must be int"):
        CNNConfig.from_dict({"blocks": 2.5})
    with pytest.raises(ConfigError, match="fractions"):
        TrainConfig.from_dict({"fractions": [0.5, 0.5, 0.5]})
    with pytest.raises(ConfigError, match="base_channels"):
        CNNConfig.from_dict({"base_channels": 4, "blocks": 3})


def test_round_trip_through_dict():
    c = PCAMLPConfig.from_dict({"components": 7, "hidden": [32, 16]})
    assert c.hidden == (32, 16)
    assert PCAMLPConfig.from_dict(c.to_dict()) == c
    t = TrainConfig.from_dict({"joints": ["a", "b"], "lr": 1})
    assert t.joints == ("a", "b") and isinstance(t.lr, float)


def test_threads_default_to_the_process_cores_and_have_no_cap(monkeypatch):
    import os

    import qnn.config as C
    assert TrainConfig().threads == len(os.sched_getaffinity(0))
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))   # a 64-core node
    assert TrainConfig().threads == 64 == C.available_cores()
    assert TrainConfig.from_dict({"threads": 48}).threads == 48
    with pytest.raises(ConfigError, match="threads"):
        TrainConfig.from_dict({"threads": 0})
