"""bench/qnn_data.py's bookkeeping: where a strategy reaches the target and what its data cost."""
import math

import numpy as np
from test_stability import _load_bench

qd = _load_bench("qnn_data")


def test_first_reaching_interpolates_in_log_poses_and_says_never():
    assert math.isclose(qd.first_reaching([20, 40], [1.0, 0.5], 0.75), math.sqrt(20 * 40))
    assert qd.first_reaching([20, 40], [0.4, 0.3], 0.5) == 20.0
    assert qd.first_reaching([20, 40], [1.0, 0.9], 0.5) == math.inf


def test_cost_of_a_fractional_pose_count_interpolates_the_cumulative_cost():
    cum = np.array([10.0, 11.0, 13.0, 16.0])           # a fixed 10 s, then poses of 1, 2, 3 s
    assert qd.cost_at(2.5, cum) == 14.5 and qd.cost_at(0, cum) == 10.0
    assert qd.cost_at(math.inf, cum) == math.inf
