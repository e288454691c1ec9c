"""Newton convergence check on reference problems (``make convergence``).

Solves a few small quasistatic problems with known behaviour and fails (exit
status 1) when Newton loses its quadratic tail, needs more iterations than the
budget kept in ``bench/convergence_budget.json``, or stalls. Prints a table.

    python3 -m fem.convergence [--budget PATH] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import problem
from .newton import NewtonSettings, newton

BUDGET = Path(__file__).resolve().parent.parent / "bench" / "convergence_budget.json"


def quadratic_constant(residuals, tail_start: float = 1e-2, floor: float = 1e-12) -> float:
    """max r_{k+1} / r_k^2 over the tail steps (r_k < tail_start, r_{k+1} above round-off).

    Quadratic convergence means this stays bounded (here O(1-100)); a linear tail with
    contraction c gives c / r_k, which blows up as r_k -> 0. 0 when no tail step is measurable."""
    r = np.asarray(residuals, dtype=float)
    ks = [k for k in range(len(r) - 1) if 0 < r[k] < tail_start and r[k + 1] > floor]
    return max((r[k + 1] / r[k] ** 2 for k in ks), default=0.0)


def tail_stalls(residuals, tail_start: float = 1e-2, window: int = 3, factor: float = 0.1) -> bool:
    """True when, once below ``tail_start``, ``window`` consecutive steps together fail to
    reduce the residual by ``factor`` (a quadratic tail never does; a stagnating one does)."""
    r = np.asarray(residuals, dtype=float)
    return any(r[k] < tail_start and r[k + window] > factor * r[k] for k in range(len(r) - window))


def reference_problems() -> dict:
    """name -> (ReferenceProblem, NewtonSettings overrides)."""
    return {
        "compressed_block": (problem.compressed_block((8, 4, 4), strain=0.3), {}),
        "twisted_bar": (problem.twisted_bar((12, 3, 3), angle=np.pi / 2), {}),
        "inverted_reflect": (problem.inverted_start((4, 4, 4), "reflect"), {}),
        "inverted_collapse": (problem.inverted_start((4, 4, 4), "collapse"), {}),
        "bending_bar": (problem.bending_bar((16, 4, 4), load=0.02), {}),
        "twisted_bar_amg": (problem.twisted_bar((12, 3, 3), angle=np.pi / 2), {"linear": "amg"}),
    }


@dataclass(frozen=True)
class Row:
    name: str
    tets: int
    iterations: int
    budget: int
    quad_const: float
    final_residual: float
    seconds: float
    failures: tuple

    @property
    def ok(self) -> bool:
        return not self.failures


def check(budget: dict) -> list[Row]:
    """Solve every reference problem and compare with ``budget`` (parsed JSON)."""
    tol, max_const = float(budget["tol"]), float(budget["max_quadratic_constant"])
    rows = []
    for name, (p, overrides) in reference_problems().items():
        if name not in budget["max_iterations"]:
            raise ValueError(f"no iteration budget for '{name}' in {BUDGET}: add it")
        limit = int(budget["max_iterations"][name])
        settings = NewtonSettings(tol=tol, max_iters=max(limit, 1) * 2, raise_on_failure=False, **overrides)
        res = newton(p.potential, p.x0, p.fixed, settings)
        s = res.stats
        const = quadratic_constant(s.residuals)
        fails = []
        if not s.converged:
            fails.append(f"did not converge: {s.message}")
        if s.iterations > limit:
            fails.append(f"{s.iterations} iterations > budget {limit}")
        if const > max_const:
            fails.append(f"r_k+1 / r_k^2 = {const:.3g} > {max_const:g} (quadratic tail lost)")
        if tail_stalls(s.residuals):
            fails.append("residual stalled in the tail")
        if name.startswith("inverted") and np.abs(res.x - p.rest).max() > 1e-6:
            fails.append("did not return to the rest state")
        rows.append(Row(name, p.mesh.n_tets, s.iterations, limit, const, s.residuals[-1], s.seconds, tuple(fails)))
    return rows


def table(rows: list[Row]) -> str:
    head = f"{'problem':<20}{'tets':>6}{'iters':>7}{'budget':>8}{'r1/r0^2':>9}{'residual':>11}{'sec':>7}  status"
    lines = [head, "-" * len(head)]
    for r in rows:
        status = "ok" if r.ok else "FAIL: " + "; ".join(r.failures)
        lines.append(f"{r.name:<20}{r.tets:>6}{r.iterations:>7}{r.budget:>8}{r.quad_const:>9.2g}"
                     f"{r.final_residual:>11.1e}{r.seconds:>7.2f}  {status}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=Path, default=BUDGET)
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    a = ap.parse_args(argv)
    budget = json.loads(a.budget.read_text())
    rows = check(budget)
    print(table(rows))
    ok = all(r.ok for r in rows)
    if a.json:
        print(json.dumps({"ok": ok, "problems": {r.name: dict(iterations=r.iterations, budget=r.budget,
                          quadratic_constant=r.quad_const, residual=r.final_residual, seconds=r.seconds,
                          failures=list(r.failures)) for r in rows}}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
