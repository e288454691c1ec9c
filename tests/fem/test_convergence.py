import json

import numpy as np

from fem import convergence


def test_quadratic_constant_separates_quadratic_from_linear():
    quad = [1.0, 1e-1, 1e-2, 2e-4, 8e-8, 1e-14]
    lin = list(0.3 ** np.arange(25))
    assert convergence.quadratic_constant(quad) < 10
    assert convergence.quadratic_constant(lin) > 1e5
    stagnating = list(1e-3 * 0.8 ** np.arange(10))
    assert not convergence.tail_stalls(quad) and not convergence.tail_stalls(lin)
    assert convergence.tail_stalls(stagnating)


def test_check_passes_the_shipped_budget_and_fails_a_tight_one(capsys):
    budget = json.loads(convergence.BUDGET.read_text())
    rows = convergence.check(budget)
    assert all(r.ok for r in rows), convergence.table(rows)
    tight = dict(budget, max_iterations={k: 3 for k in budget["max_iterations"]})
    rows = convergence.check(tight)
    assert not any(r.ok for r in rows) and all("budget 3" in r.failures[-1] or
                                              any("budget 3" in f for f in r.failures) for r in rows)
