"""bench/qnn_data.py's bookkeeping: where a strategy reaches the target and what its data cost."""
import math

import numpy as np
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


def test_most_disputed_takes_the_candidates_the_ensemble_disagrees_on():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(6, 5, 3))                     # 6 candidates, 5 vertices
    spread = np.array([0.0, 3.0, 0.5, 2.0, 0.0, 1.0])      # per-candidate disagreement
    preds = np.stack([base + s * spread[:, None, None] for s in (-1.0, 0.0, 1.0)])   # std ∝ spread
    assert list(qd.most_disputed(preds, 3)) == [1, 3, 5]
    same = np.ones((3, 6, 5, 3))                           # no disagreement anywhere: lowest indices
    assert list(qd.most_disputed(same, 2)) == [0, 1]
