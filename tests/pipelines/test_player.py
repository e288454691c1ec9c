import json
import re

import numpy as np
import pytest

from pipelines.player import player_data, player_html, write_player


def _motion(N=5, n=4):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(N, n, 3))
    F = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    return F, {"ground_truth": X, "skinning": X + 0.01, "qnn": X + 0.002}


def test_player_data_quantises_positions_to_the_bounding_box_and_errors_to_the_ramp():
    import base64
    F, pos = _motion()
    err = {"skinning": np.full((5, 4), 10.0), "qnn": np.full((5, 4), 2.0)}
    d = player_data(F, 30.0, pos, err, max_mm=10.0)
    assert [v["name"] for v in d["views"]] == ["ground_truth", "skinning", "qnn"]
    c, h = np.array(d["center"]), np.array(d["half"])
    for v in d["views"]:
        q = np.frombuffer(base64.b64decode(v["points"]), np.int16).reshape(5, 4, 3)
        assert np.abs(c + q / 32767.0 * h - pos[v["name"]]).max() <= h.max() / 32767.0
    e = np.frombuffer(base64.b64decode(d["views"][2]["errors"]), np.uint8)
    assert np.all(e == 51) and d["views"][0]["errors"] is None          # 2/10 of 255; gt drawn grey
    assert d["views"][1]["mean_mm"] == pytest.approx(10.0)


def test_player_page_is_offline_and_carries_its_data(tmp_path):
    F, pos = _motion()
    html = write_player(tmp_path / "p.html", F, 30.0, pos, {"qnn": np.ones((5, 4))}, title="t <x>").read_text()
    assert html.startswith("<!DOCTYPE html>") and "t &lt;x&gt;" in html
    assert not re.search(r"(src|href)=\"?https?:", html) and "cdn" not in html.lower()
    assert "getContext(\"webgl2\"" in html
    blob = re.search(r"const D = (\{.*?\});\n", html).group(1)
    assert json.loads(blob)["n_frames"] == 5
    frag = player_html(F, 30.0, pos)
    assert frag.lstrip().startswith("<div") and "<html" not in frag


@pytest.mark.parametrize("bad, match", [
    (dict(F=np.zeros((2, 4), int)), "F must be"),
    (dict(positions={"a": np.zeros((5, 4, 3)), "b": np.zeros((4, 4, 3))}), "all one shape"),
    (dict(errors_mm={"qnn": np.zeros((5, 3))}), "errors_mm"),
    (dict(positions={"a": np.full((5, 4, 3), np.nan)}), "finite"),
])
def test_player_refuses_bad_arrays(bad, match):
    F, pos = _motion()
    kw = dict(F=F, fps=30.0, positions=pos, errors_mm=None) | bad
    with pytest.raises(ValueError, match=match):
        player_data(**kw)


def test_player_runs_in_headless_chromium(tmp_path):
    import shutil
    import subprocess
    assert shutil.which("chromium"), "headless chromium is not installed: run `make install` (apt-get install chromium)"
    F, pos = _motion()
    page = write_player(tmp_path / "p.html", F, 30.0, pos, {"qnn": np.ones((5, 4))})
    r = subprocess.run(["chromium", "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
                        "--enable-unsafe-swiftshader", "--virtual-time-budget=2000", "--dump-dom",
                        page.as_uri() + "#frame=3"], capture_output=True, text=True, timeout=120)
    assert 'data-ready="1"' in r.stdout, r.stderr[-2000:]               # the script ran to the end
    assert "frame 4/5" in r.stdout                                        # and drew the frame asked for
