import json

import pipeline_fakes as fakes
from learn_fixtures import TINY_QNN, tiny_scene
from pipelines.demo import demo


def test_demo_end_to_end_then_reuses_everything(tmp_path, capsys):
    """The second run only checks keys (its speed: bench/fast_paths.py)."""
    sc = tiny_scene("tinydemo")
    first = demo(sc, tmp_path, workers=0, progress=False, physics=fakes.PHYSICS, qnn_settings=TINY_QNN)
    stages = ("dataset", "dynamics", "qnn", "springs", "report")
    assert not any(first[s]["reused"] for s in stages)
    r = json.loads((tmp_path / "tinydemo" / "report.json").read_text())
    assert r["scene"] == "tinydemo" and r["qnn_err_mm"] > 0
    capsys.readouterr()
    second = demo(sc, tmp_path, workers=0, progress=False, physics=fakes.PHYSICS, qnn_settings=TINY_QNN)
    assert all(second[s]["reused"] for s in stages)
    said = capsys.readouterr().out
    assert "reused everything" in said
    for s in stages:
        assert f"[demo] {s}: reused" in said
    assert json.loads((tmp_path / "tinydemo" / "report.json").read_text())["key"] == r["key"]
