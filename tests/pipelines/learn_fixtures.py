"""A tiny scene run through the real data stages on the fake physics (milliseconds per
solve), for the learn / report / demo tests: real quasistatic.h5 and dynamics.h5 files."""
from __future__ import annotations

import pipeline_fakes as fakes
from pipelines import stages
from pipelines.learn import QNNSettings
from tetmesh.scene import parse

TINY_QNN = QNNSettings(pca={"components": 4, "hidden": [16]},
                       cnn={"base_resolution": 4, "base_channels": 8, "hidden": 16, "blocks": 2},
                       train={"max_epochs": 8, "patience": 4, "threads": 1, "progress": False,
                              "batch_size": 8})


def tiny_scene(name="tinybar"):
    return parse({"name": name, "poses": {"random": 24, "joints": ["lower"], "seed": 3},
                  "dynamics": {"fps": 30.0, "seconds": 1.0, "train_motion": "sweep", "test_motion": "sweep"}})


def tiny_pipeline(out):
    """Run dataset + dynamics of the tiny scene into ``out``; returns (scene, model)."""
    sc = tiny_scene()
    stages.dataset(sc, out, workers=0, physics=fakes.PHYSICS, progress=False)
    stages.dynamics(sc, out, workers=0, physics=fakes.PHYSICS, progress=False)
    import h5py
    with h5py.File(out / sc.name / "dynamics.h5", "r+") as f:   # the fake solver takes no time
        f["sweep/stats/seconds"][...] = 0.25
    return sc, fakes.model(sc, out)
