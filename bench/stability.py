"""The stability table's physics: three small problems where a standard method fails and what
ours does instead.

    python3 bench/stability.py [--json]

- an inverted tet (J < 0): plain neo-Hookean has no energy there, the invertible one returns
  the apex to rest under Newton;
- a large time step (w_max h > 2): symplectic Euler blows up, backward Euler and the
  closed-form spring update stay bounded;
- a large pose change in one step: Newton with full steps does not converge, with the
  backtracking line search it does.

Prints a table; with --json the last stdout line is one JSON object ({"rows": [...]}). Writes
``out/fem/stability.json`` (the rows), which the report reads like the stage charts.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from fem.problem import grid_bar  # noqa: E402

OUT = ROOT / "out" / "fem" / "stability.json"


@dataclass(frozen=True)
class StabilityCase:
    """One row of the stability table.

    standard / ours : method names; standard_outcome / ours_outcome : what
    happened, in words with the measured numbers; standard_failed /
    ours_succeeded : the verdicts; numbers : every measured value.
    """
    case: str
    standard: str
    standard_outcome: str
    standard_failed: bool
    ours: str
    ours_outcome: str
    ours_succeeded: bool
    numbers: dict


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def inverted_element_case() -> StabilityCase:
    """A tet whose free apex was pushed through its base (J < 0), three nodes held.

    Plain neo-Hookean (ln J) has no energy there; the invertible neo-Hookean
    Newton solve from the inverted state returns the apex to rest.
    """
    from fem.materials import InvertibleNeoHookean, NeoHookean
    from fem.newton import NewtonSettings, newton
    from fem.potentials import Elastic
    X = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.03, 0.03, 0.1]], float)
    T = np.array([[0, 1, 2, 3]])
    x = X.copy()
    x[3, 2] = -0.05                                   # apex through the base: inverted
    J = float(np.linalg.det((x[1:] - x[0]).T) / np.linalg.det((X[1:] - X[0]).T))
    plain = Elastic(X, T, NeoHookean.from_youngs(1e4, 0.45))
    try:
        with np.errstate(all="ignore"):
            e = plain.energy(x.ravel())
            g = plain.gradient(x.ravel())
        bad = not (np.isfinite(e) and np.all(np.isfinite(g)))
        std = f"energy {e:.3g}, gradient finite: {bool(np.all(np.isfinite(g)))}"
    except Exception as err:  # noqa: BLE001 - the failure is the point of the row
        bad, std = True, f"{type(err).__name__}: {str(err)[:90]}"
    fixed = np.zeros(12, bool)
    fixed[:9] = True
    r = newton(Elastic(X, T, InvertibleNeoHookean.from_youngs(1e4, 0.45)), x.ravel(), fixed,
               NewtonSettings(tol=1e-8, max_iters=100, raise_on_failure=False))
    dist = float(np.linalg.norm(r.x.reshape(4, 3)[3] - X[3]))
    ok = bool(r.stats.converged and dist < 1e-4)
    return StabilityCase(
        "inverted element (J < 0)", "plain neo-Hookean", f"J = {J:.2f}: {std}", bad,
        "invertible neo-Hookean + Newton", f"{'converged' if r.stats.converged else 'not converged'} in "
        f"{r.stats.iterations} iterations, apex {1000 * dist:.2g} mm from rest", ok,
        {"J_start": J, "iterations": int(r.stats.iterations), "distance_to_rest_m": dist,
         "plain_failed": bool(bad)})


def explicit_step_case(omega_h: float = 2.5, steps: int = 150) -> StabilityCase:
    """18-tet bar released from a bent state at a step ω_max h = ``omega_h`` > 2.

    Symplectic Euler is stable only for ω h < 2 and blows up; backward Euler
    (the ground truth) at the same step and the closed-form spring update
    (exact for any Δt, paper Eq. 7-13) stay bounded.
    """
    from fem.dynamics import backward_euler, highest_frequency, lumped_mass, symplectic_euler
    from fem.materials import InvertibleNeoHookean
    from fem.newton import NewtonSettings
    from fem.potentials import Elastic
    from springs.closed_form import simulate
    from springs.cubic import cubic_target
    X, T = grid_bar()
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(1e4, 0.3))
    m = lumped_mass(X, T, 1000.0)
    fixed = np.flatnonzero(X[:, 0] == 0)
    w = highest_frequency(psi, m, X, fixed)
    h = omega_h / w
    v0 = np.zeros_like(X)
    v0[X[:, 0] > 0.25, 2] = 0.01
    with np.errstate(all="ignore"):
        xs = symplectic_euler(psi, m, X, v0, h, steps, fixed_nodes=fixed)
        d_explicit = np.abs(xs - X).max(axis=(1, 2))
    xb, _ = backward_euler(psi, m, X, v0, h, steps, fixed_nodes=fixed, settings=NewtonSettings(tol=1e-7))
    d_backward = np.abs(xb - X).max(axis=(1, 2))
    exp_max = float(np.nanmax(np.where(np.isfinite(d_explicit), d_explicit, np.inf)))
    # a stiff spring (ks dt^2 = 100) tracking a step target: closed form stays on it
    ks, kd, dt = np.array([100.0 / 0.033 ** 2]), np.array([2.0 / 0.033]), 0.033
    tgt = np.zeros((40, 1, 3))
    tgt[5:, 0, 0] = 0.01
    cf = simulate(ks, kd, cubic_target(tgt, dt), tgt[0], np.zeros((1, 3))).x
    cf_max = float(np.abs(cf).max())
    ok = bool(np.isfinite(d_backward).all() and d_backward.max() < 0.05 and cf_max < 0.05)
    fmt = (lambda v: "non-finite (overflow)" if not math.isfinite(v) else f"{1000 * v:.3g} mm")
    return StabilityCase(
        f"large time step (ω_max h = {omega_h})", "symplectic (explicit) Euler",
        f"max displacement {fmt(exp_max)} after {steps} steps",
        bool(not math.isfinite(exp_max) or exp_max > 1.0),
        "backward Euler (ground truth) / closed-form springs",
        f"backward Euler max {1000 * d_backward.max():.3g} mm; closed-form spring at ks·dt² = 100: "
        f"max {1000 * cf_max:.3g} mm on a 10 mm step", ok,
        {"omega_max": w, "h": h, "explicit_max_displacement_m": _finite(exp_max),
         "backward_max_displacement_m": float(d_backward.max()), "closed_form_max_m": cf_max})


def newton_line_search_case(twist_deg: float = 150.0) -> StabilityCase:
    """A 18-tet bar whose free end is twisted by ``twist_deg`` and pulled in one pose change.

    Newton with full steps from the rest shape (no line search) overshoots into
    inverted states and does not converge; with the backtracking line search
    it converges to the equilibrium.
    """
    from fem.materials import InvertibleNeoHookean
    from fem.newton import NewtonSettings, newton
    from fem.potentials import Elastic
    X, T = grid_bar()
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(1e4, 0.45))
    end = np.flatnonzero(np.isclose(X[:, 0], X[:, 0].max()))
    base = np.flatnonzero(X[:, 0] == 0)
    a = np.radians(twist_deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    c = np.array([0.0, 0.05, 0.05])
    x0 = X.copy()
    x0[end] = (X[end] - c) @ R.T + c + [0.15, 0.0, 0.0]
    fixed = np.zeros(X.size, bool)
    for nodes in (end, base):
        fixed[(3 * nodes[:, None] + np.arange(3)).ravel()] = True
    out = {}
    for ls in (False, True):
        s = NewtonSettings(tol=1e-6, max_iters=50, line_search=ls, raise_on_failure=False, exact_below=0.0)
        with np.errstate(all="ignore"):
            try:
                r = newton(psi, x0.ravel(), fixed, s)
                out[ls] = (bool(r.stats.converged) and bool(np.all(np.isfinite(r.x))), int(r.stats.iterations),
                           float(r.stats.residuals[-1]) if r.stats.residuals else float("nan"), r.stats.message)
            except Exception as err:  # noqa: BLE001 - a crash is one of the outcomes we report
                out[ls] = (False, -1, float("nan"), f"{type(err).__name__}: {str(err)[:80]}")

    def words(o):
        conv, it, res, msg = o
        return (f"converged in {it} iterations (residual {res:.2g})" if conv else
                f"not converged after {it} iterations (residual {res:.3g}) {msg[:60]}")
    return StabilityCase(
        f"large pose change ({twist_deg:.0f}° twist + 15 cm pull in one step)", "Newton, full steps",
        words(out[False]), not out[False][0], "Newton + backtracking line search", words(out[True]),
        out[True][0], {"no_ls_converged": out[False][0], "no_ls_iterations": out[False][1],
                       "no_ls_residual": _finite(out[False][2]), "ls_converged": out[True][0],
                       "ls_iterations": out[True][1], "ls_residual": _finite(out[True][2])})


def stability_cases() -> list[StabilityCase]:
    """The three scene-independent rows, in the report's order."""
    return [inverted_element_case(), explicit_step_case(), newton_line_search_case()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    ap.add_argument("--out", type=Path, default=OUT, help=f"rows JSON the report reads (default {OUT})")
    args = ap.parse_args(argv)
    rows = [asdict(r) for r in stability_cases()]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rows, indent=1))
    tmp.replace(args.out)                       # atomic: the report never reads half a file
    print(f"{'case':52s} {'standard':>8s} {'ours':>8s}")
    for r in rows:
        print(f"{r['case'][:52]:52s} {'fails' if r['standard_failed'] else 'ok':>8s} "
              f"{'ok' if r['ours_succeeded'] else 'FAILS':>8s}")
    print(f"-> {args.out}")
    if args.json:
        print(json.dumps({"rows": rows}))
    return 0 if all(r["ours_succeeded"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
