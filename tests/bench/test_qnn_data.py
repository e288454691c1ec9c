"""bench/qnn_data.py's bookkeeping: where a strategy reaches the target and what its data cost."""
import math

from test_stability import _load_bench

qd = _load_bench("qnn_data")


def test_first_reaching_interpolates_in_log_poses_and_says_never():
    assert math.isclose(qd.first_reaching([20, 40], [1.0, 0.5], 0.75), math.sqrt(20 * 40))
    assert qd.first_reaching([20, 40], [0.4, 0.3], 0.5) == 20.0
    assert qd.first_reaching([20, 40], [1.0, 0.9], 0.5) == math.inf


def test_cost_at_a_fractional_pose_count_follows_the_ladder_in_log_poses():
    ladder, cost = [20, 80], [100.0, 300.0]
    assert math.isclose(qd.cost_on_ladder(40, ladder, cost), 200.0)      # log 40 is halfway
    assert qd.cost_on_ladder(20, ladder, cost) == 100.0
    assert qd.cost_on_ladder(math.inf, ladder, cost) == math.inf


def test_a_dataset_says_how_its_poses_were_chosen(tmp_path):
    import h5py
    for name, attrs, how in (("old", {}, "spread"), ("spread", {"poses.select": "spread"}, "spread"),
                             ("active", {"poses.select": "active"}, "active")):
        with h5py.File(tmp_path / f"{name}.h5", "w") as f:
            f.attrs.update(attrs)
        assert qd.selection_of(tmp_path / f"{name}.h5") == how
    assert qd.selection_of(tmp_path / "missing.h5") is None


def test_a_strategy_validates_on_its_own_poses_as_the_qnn_stage_splits():
    import numpy as np
    fractions = (0.8, 0.1, 0.1)
    assert math.isclose(qd.val_share(fractions), 1 / 9)
    idx, test = np.arange(100, 190), np.arange(10)
    s = qd.own_split(idx, 3, test, fractions)
    assert len(s.val) == 10 and len(s.train) == 80
    assert sorted(np.concatenate([s.train, s.val]).tolist()) == idx.tolist()     # every pose, once
    assert s.test is test
    again, other = qd.own_split(idx, 3, test, fractions), qd.own_split(idx, 4, test, fractions)
    assert np.array_equal(again.val, s.val) and not np.array_equal(other.val, s.val)
    assert np.array_equal(qd.own_split(idx[::-1], 3, test, fractions).val, s.val)      # a set, not a sequence
    assert len(qd.own_split(idx[:5], 0, test, fractions).val) == 2               # early stopping needs two


def test_bad_counts_are_named_before_any_dataset_is_solved(capsys):
    import pytest
    for args in (["--seeds", "0"], ["--pool", "2"], ["--spare", "-1"]):
        with pytest.raises(SystemExit):
            qd.main(args)
        assert f"{args[0]} must be >=" in capsys.readouterr().err
