import os

import h5py
import numpy as np
import pytest

from pipelines.store import SampleStore, StoreError, atomic_savez, open_h5, write_h5


class Exploding:
    """An array-like that fails while being written (a crash mid-save)."""
    def __array__(self, dtype=None, copy=None):
        raise RuntimeError("disk on fire")


def test_atomic_savez_leaves_no_partial_file(tmp_path):
    p = tmp_path / "s.npz"
    atomic_savez(p, a=np.arange(3))
    with pytest.raises(RuntimeError):
        atomic_savez(p, a=np.arange(1000), b=Exploding())
    with np.load(p) as z:                      # the old complete file is still there
        assert z["a"].tolist() == [0, 1, 2]
    assert [q.name for q in tmp_path.iterdir()] == ["s.npz"]   # no temp file left


def test_sample_round_trip_and_failed_kept_apart(tmp_path):
    st = SampleStore(tmp_path)
    st.save("k1", {"x": np.ones((4, 3))}, {"iterations": 5, "converged": True})
    st.save("k2", {"theta": np.zeros((2, 3))}, {"converged": False}, failed=True)
    s = st.load("k1")
    assert s["x"].shape == (4, 3) and s["stats"]["iterations"] == 5
    assert st.has("k1") == "done" and st.has("k2") == "failed" and st.has("k3") is None
    assert st.load("k2") is None and st.load("k2", failed=True)["stats"]["converged"] is False


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other_key"])
def test_damaged_sample_is_detected_and_quarantined(tmp_path, damage):
    st = SampleStore(tmp_path)
    p = st.save("k1", {"x": np.random.default_rng(0).normal(size=(500, 3))}, {"iterations": 1})
    if damage == "truncate":
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        p.write_bytes(b"\0" * 100)
    else:
        st.save("k2", {"x": np.zeros((1, 3))}, {})
        os.replace(st.path("k2"), p)
    assert st.load("k1") is None
    assert st.corrupted == ["k1"]
    assert not p.exists() and (tmp_path / "corrupt" / "k1.npz").exists()
    assert st.has("k1") is None                 # so the stage recomputes it


def test_write_h5_chunks_one_sample_and_is_atomic(tmp_path):
    p = tmp_path / "d.h5"
    x = np.random.default_rng(1).normal(size=(6, 10, 3))
    write_h5(p, {"scene": "s"}, {"": {"x": (x, np.float32)}, "stats": {"it": (np.arange(6), np.int64)}})
    with h5py.File(p, "r") as f:
        assert f["x"].chunks == (1, 10, 3) and f["x"].dtype == np.float32
        np.testing.assert_allclose(f["x"][()], x.astype(np.float32))
        assert f.attrs["scene"] == "s"
    with pytest.raises(RuntimeError):
        write_h5(p, {"scene": "t"}, {"": {"x": (Exploding(), np.float32)}})
    with h5py.File(p, "r") as f:                # the old file survived the failed rewrite
        assert f.attrs["scene"] == "s"
    assert not (tmp_path / "d.h5.tmp").exists()


def test_corrupted_h5_is_a_clear_error(tmp_path):
    p = tmp_path / "d.h5"
    write_h5(p, {"scene": "s"}, {"": {"x": (np.zeros((3, 4, 3)), np.float32)}})
    data = p.read_bytes()
    p.write_bytes(b"garbage!" + data[8:200])
    with pytest.raises(StoreError, match="corrupted or truncated.*rerun the stage"):
        open_h5(p)
    with pytest.raises(StoreError, match="no file"):
        open_h5(tmp_path / "missing.h5")
