"""QNN held-out error against the CPU-seconds of ground truth it was trained on.

    python3 bench/qnn_data.py [--scene arm] [--out out] [--pool 200] [--seeds 5] [--workers 2] [--json]

Needs real FEM datasets of the scene with the solve and sensitivity seconds of every sample
(``stats/``): ``--pool`` + ``--test`` + ``--spare`` of the scene's random poses (``[poses]
select = "spread"``) with their sensitivities ``dd_local``; the same poses solved without
sensitivities (so without the warm starts they give), whose run gives what values alone cost;
and the stage's active selection (``select = "active"``, the scene's own pose count), whose run
gives what actively chosen poses really cost. ``OUT/<scene>`` is used where it holds the first
or the last; the bench runs the dataset stage for the others into ``--aux-out`` (reused when
there). A fixed test set (``--test`` poses, never trained on) is carved out by a seeded
permutation; the next ``--pool`` poses, in that random order, are the pool. For each strategy
the PCA+MLP decoder of the QNN stage is trained on m pool poses for a ladder of m, split by the
seed into training and validation as the QNN stage splits a dataset (``val_share``): every
pose a strategy validates on is ground truth it paid for.

- ``random``: values only; its ground truth costs the poses' solves and sensitivities, or the
  values-only run's solves where those are cheaper;
- ``random_sobolev``: values and derivatives (``qnn.sobolev``, the stage's weight and
  directions); its ground truth costs the solves plus the sensitivities;
- ``active`` / ``active_sobolev``: the same two fits, but past the first ladder step the pool
  poses are taken where the current QNN is least trustworthy, by the dataset stage's own
  criterion (``qnn.active``: an ensemble trained on the poses chosen so far, values only for
  ``active``, values and derivatives for ``active_sobolev`` as the stage does; the poses where
  it disagrees most come next). The ground truth of a chosen pose is read from the dataset,
  as a solve would give it; deterministic for a given dataset.

Error is the mean vertex distance (mm) of x_skin + R d_net to the FEM equilibrium on the test
poses (R the dataset's frames), the median over ``--seeds`` seeds (of the training and of the
validation split). The target is the
error random sampling reaches with the whole pool; ``poses_to_target_*`` is the first m of the
ladder (log-interpolated) where a strategy gets there, ``cpu_s_to_target_*`` its cost, and
``cost_ratio = cpu_s_to_target_best / cpu_s_to_target_random``. The active strategies select
from the solved pool (the stage selects from unsolved candidates drawn the same way), so their
rows are charged as the stage's run is: the pool's costs (solves and sensitivities, as the
stage computes both) of their picks times the active run's CPU-seconds per pose over the spread
run's (the active run solves its extremes early, from a short history), plus the active run's
selection seconds (``cost_note`` in the JSON). Draws
``OUT/<scene>/qnn_data_efficiency.png``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from pipelines.learn import QNNSettings  # noqa: E402
from pipelines.store import h5_attr  # noqa: E402
from qnn.active import MEMBERS, disagreement, most_disputed  # noqa: E402
from qnn.config import PCAMLPConfig, TrainConfig  # noqa: E402
from qnn.models import default_components  # noqa: E402
from qnn.data import load_quasistatic  # noqa: E402
from qnn.train import Split, evaluate, holdout_split, train  # noqa: E402
from tetmesh.scene import PoseSpec  # noqa: E402

LADDER = (20, 30, 45, 70, 100, 140)


def sample_costs(h5: Path) -> tuple[np.ndarray, np.ndarray]:
    """(solve seconds, sensitivity seconds) of every converged sample of the published ``h5``,
    in the order ``load_quasistatic`` reads them."""
    import h5py
    with h5py.File(h5, "r") as f:
        if "stats/sensitivity_seconds" not in f:
            raise SystemExit(f"{h5} has no stats/sensitivity_seconds: rerun the dataset stage (it republishes "
                             f"from the stored samples)")
        ok = f["converged"][()].astype(bool)
        return f["stats/seconds"][()][ok], f["stats/sensitivity_seconds"][()][ok]


def selection_of(h5: Path) -> str | None:
    """How the poses of the published dataset ``h5`` were chosen ('spread': the scene's random
    poses; 'active'), or None when there is none (a file from before ``[poses] select`` is 'spread')."""
    return (h5_attr(h5, "poses.select") or "spread") if Path(h5).exists() else None


def dataset_dir(scene_name: str, select: str, out: Path, aux: Path, workers: int, random: int | None = None,
                values_only: bool = False) -> Path:
    """The directory of the scene's dataset solved with ``[poses] select = select`` and
    ``random`` random poses (None: the scene's): ``out/<scene>`` when that is how it was
    solved, else ``aux/<select>/<scene>``; the dataset stage runs there first (it reuses what is
    stored, so the file is that of the current code). ``values_only``: solved without
    sensitivities (so without their warm starts), always in ``aux/values/<scene>``."""
    from dataclasses import replace

    from pipelines import stages
    from pipelines.tasks import Physics
    from tetmesh.scene import load
    sc = load(scene_name)
    poses = replace(sc.poses, select=select, random=sc.poses.random if random is None else int(random))
    h5 = out / scene_name / "quasistatic.h5"
    same = selection_of(h5) == select and (h5_attr(h5, "poses.random") or "") == str(poses.random)
    root = aux / "values" if values_only else out if same else aux / select
    rep = stages.dataset(replace(sc, poses=poses), root, workers=workers,
                         physics=Physics(sensitivity="") if values_only else None)
    print(f"{'values-only ' if values_only else ''}{select} dataset: {rep.message}", flush=True)
    if not rep.complete:
        raise SystemExit(f"{rep.message}: rerun the bench to resume")
    return root / scene_name


def run_cost(d: Path) -> dict:
    """What the dataset in ``d`` cost: its pose budget, the CPU-seconds of its solves (failed
    ones too), of its sensitivities, and of each active selection [(poses trained on, s)]."""
    import h5py
    with h5py.File(d / "quasistatic.h5", "r") as f:
        budget = int(f.attrs["poses_total"])
        solve = float(f["stats/seconds"][()].sum() + f["failed/stats/seconds"][()].sum())
        sel = list(zip(f["selection/trained_on"][()].tolist(), f["selection/seconds"][()].tolist())) \
            if "selection" in f else []
    sens = float(np.nansum(sample_costs(d / "quasistatic.h5")[1]))
    return {"poses": budget, "solve_s": solve, "sensitivity_s": sens, "selections": sel}


def val_share(fractions) -> float:
    """The share of a strategy's poses that validate (early stopping), as the QNN stage splits a
    dataset: its validation fraction over its training and validation fractions."""
    return fractions[1] / (fractions[0] + fractions[1])


def own_split(idx: np.ndarray, seed: int, test: np.ndarray, fractions) -> Split:
    """The poses ``idx`` of one strategy split by ``seed`` into training and validation
    (``val_share``, at least 2), with the bench's fixed ``test``; the same set of poses, in any
    order, splits the same."""
    idx = np.sort(np.asarray(idx, np.int64))
    s = holdout_split(len(idx), max(2, int(round(val_share(fractions) * len(idx)))), seed)
    return Split(idx[s.train], idx[s.val], test)


def first_reaching(ms, errs, target) -> float:
    """Smallest m (log-linear between ladder points) with error <= target; inf if none."""
    for i, (m, e) in enumerate(zip(ms, errs)):
        if e <= target:
            if i == 0:
                return float(m)
            m0, e0 = ms[i - 1], errs[i - 1]
            t = (e0 - target) / (e0 - e) if e0 != e else 1.0
            return float(np.exp(np.log(m0) + t * (np.log(m) - np.log(m0))))
    return float("inf")


def cost_on_ladder(m: float, ladder, cost) -> float:
    """CPU-seconds at a fractional pose count m, log-interpolated like ``first_reaching``
    between the ladder's costs (cost[i] at ladder[i]); inf if never reached."""
    if not np.isfinite(m):
        return float("inf")
    return float(np.interp(np.log(m), np.log(np.asarray(ladder, float)), np.asarray(cost, float)))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="arm")
    ap.add_argument("--out", type=Path, default=ROOT / "out")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--pool", type=int, default=200, help="random poses the strategies draw from")
    ap.add_argument("--test", type=int, default=40)
    ap.add_argument("--spare", type=int, default=20,
                    help="random poses solved beyond pool and test, so that the pool is full when some fail")
    ap.add_argument("--ladder", default=",".join(map(str, LADDER)),
                    help="training-pool sizes below the whole pool, comma-separated")
    ap.add_argument("--aux-out", type=Path, default=None,
                    help="where to solve the spread or active dataset that OUT does not hold "
                         "(default OUT/qnn_data)")
    ap.add_argument("--workers", type=int, default=2, help="workers of those dataset runs")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    for name, low in (("seeds", 1), ("pool", 3), ("test", 1), ("spare", 0), ("workers", 0)):
        if getattr(a, name) < low:
            ap.error(f"--{name} must be >= {low}, got {getattr(a, name)}")
    aux = a.aux_out or a.out / "qnn_data"
    n_spread = a.pool + a.test + a.spare
    dirs = {"spread": dataset_dir(a.scene, "spread", a.out, aux, a.workers, n_spread),
            "values": dataset_dir(a.scene, "spread", a.out, aux, a.workers, n_spread, values_only=True),
            "active": dataset_dir(a.scene, "active", a.out, aux, a.workers)}
    d = dirs["spread"]
    online = {k: run_cost(v) for k, v in dirs.items()}
    per = {k: (c["solve_s"] / c["poses"], (c["solve_s"] + c["sensitivity_s"]) / c["poses"]) for k, c in online.items()}
    # the active run's poses cost more than the pool's (extremes early, from a short history):
    # its CPU-s per pose over the spread run's scales the pool's costs of its picks
    factor = per["active"][1] / per["spread"][1]
    # values alone come from the spread run (its solves warm-started by the sensitivities it
    # also pays for) or from a run without sensitivities (solves from value-only starts):
    # random is charged the cheaper, as the values-only run's CPU-s per pose over the spread
    # run's solves where that is the one
    values_run = per["values"][0] < per["spread"][1]
    values_factor = per["values"][0] / per["spread"][0]

    def selection_s(m):
        return sum(s for n, s in online["active"]["selections"] if n < m)

    data = load_quasistatic(d / "quasistatic.h5")
    if not data.has_sensitivity:
        raise SystemExit(f"{d / 'quasistatic.h5'} has no dd_local: rerun `fleshforge dataset --scene {a.scene}`")
    solve_s, sens_s = sample_costs(d / "quasistatic.h5")
    both_s = solve_s + np.nan_to_num(sens_s)
    P = data.n_poses
    perm = np.random.default_rng(12345).permutation(P)
    test, pool = np.sort(perm[:a.test]), perm[a.test:a.test + a.pool]
    ladder = [m for m in sorted(int(x) for x in a.ladder.split(",") if x) if m < len(pool)] + [len(pool)]
    stage = QNNSettings()
    base = TrainConfig.from_dict(dict(stage.train, progress=False))
    w_sob = float(stage.train["sobolev_weight"])
    strategies = {"random": (0.0, False), "random_sobolev": (w_sob, False), "active": (0.0, True),
                  "active_sobolev": (w_sob, True)}

    def fit(idx, w, seed):
        split = own_split(idx, seed, test, base.fractions)
        modes = default_components(len(split.train), data.dd_local.shape[1] if w > 0 else 0)    # as the stage
        cfg = PCAMLPConfig.from_dict(dict(stage.pca, components=modes))
        return train(data, "pca", cfg, TrainConfig.from_dict(dict(base.to_dict(), seed=seed, sobolev_weight=w)),
                     split)

    rows, curves, cum = [], {}, {}
    for name, (w, active) in strategies.items():
        per_pose = values_factor * solve_s if (name == "random" and values_run) else both_s
        order = list(pool[:ladder[0]])                     # every strategy starts from the same random poses
        errs = []
        for m in ladder:
            if active and m > len(order):
                rest = pool[~np.isin(pool, order)]                  # in pool order
                s = disagreement(data.subset(np.array(order)), data.theta[rest], stage.pca,
                                 TrainConfig.from_dict(dict(stage.train, sobolev_weight=w)))
                order += list(rest[most_disputed(s, m - len(order))])
            elif not active:
                order = list(pool[:m])
            e, secs = [], []
            for seed in range(a.seeds):
                t0 = time.perf_counter()
                r = fit(np.array(order[:m]), w, seed)
                secs.append(time.perf_counter() - t0)
                e.append(evaluate(r.model, data, r.joint_index, test).qnn.mean_mm)
            errs.append(float(np.median(e)))
            offline = float(per_pose[order[:m]].sum())
            cpu = (factor * offline + selection_s(m)) if active else offline
            rows.append({"strategy": name, "poses": m, "cpu_s": cpu, "cpu_s_pool_costs": offline,
                         "test_mm": errs[-1], "test_mm_seeds": e, "train_s": float(np.median(secs))})
            print(f"{name:15s} {m:4d} poses  {rows[-1]['cpu_s']:8.0f} cpu-s  {errs[-1]:.3f} mm", flush=True)
        curves[name] = errs
        cum[name] = [r["cpu_s"] for r in rows if r["strategy"] == name]
    target = curves["random"][-1]
    reach = {k: first_reaching(ladder, v, target) for k, v in curves.items()}
    spent = {k: cost_on_ladder(reach[k], ladder, cum[k]) for k in reach}
    best = min(spent, key=spent.get)
    res = {"scene": a.scene, "dataset": str(d / "quasistatic.h5"), "fallback": None, "poses": int(P),
           "stage_select_default": PoseSpec().select, "online": online,
           "active_cost_factor": factor, "values_only_factor": values_factor,
           "random_charged": "values-only run" if values_run else "solves + sensitivities",
           "cost_note": "every row: the CPU-s of its poses' solves and sensitivities (the stage computes both), "
                        "its validation poses among them; random's values are charged the values-only run's "
                        "solves instead where those are cheaper (values_only_factor: its CPU-s per pose over "
                        "the spread run's solves); active rows: the pool's CPU-s of their picks times "
                        "active_cost_factor (the stage's active run's CPU-s per pose, failed solves included, "
                        "over the spread run's), plus the CPU-s of the active run's selections made before "
                        "that many poses were solved",
           "test_poses": int(a.test), "val_share": val_share(base.fractions), "pool": int(len(pool)),
           "seeds": a.seeds,
           "target_mm": target, "target_poses": int(len(pool)),
           "target_note": f"random sampling's error with the whole pool ({len(pool)} poses, "
                          f"{val_share(base.fractions):.3g} of them validating)",
           "strategies": {"random": "values", "random_sobolev": f"values + derivatives, weight {w_sob}",
                          "active": f"values; poses by the disagreement of {MEMBERS} networks "
                                    f"(qnn.active, the dataset stage's criterion), selected from the "
                                    f"solved pool",
                          "active_sobolev": "values + derivatives; poses as active"},
           "poses_to_target": reach, "cpu_s_to_target": spent,
           "solve_s_median": float(np.median(solve_s)), "sensitivity_s_median": float(np.nanmedian(sens_s)),
           "poses_to_target_random": reach["random"], "poses_to_target_best": reach[best], "best": best,
           "cpu_s_to_target_random": spent["random"], "cpu_s_to_target_best": spent[best], "rows": rows}
    res["cost_ratio"] = res["cpu_s_to_target_best"] / res["cpu_s_to_target_random"]
    png = chart(rows, target, a.out / a.scene / "qnn_data_efficiency.png", a.scene)
    res["chart"] = str(png)
    print(f"\ntarget {target:.3f} mm (random, {len(pool)} poses): random {reach['random']:.0f} poses / "
          f"{res['cpu_s_to_target_random']:.0f} cpu-s, best ({best}) {reach[best]:.1f} poses / "
          f"{res['cpu_s_to_target_best']:.0f} cpu-s, cost_ratio {res['cost_ratio']:.3f}  -> {png}")
    if a.json:
        print(json.dumps(res))
    return res


def chart(rows, target, path: Path, scene: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, label in (("random", "random poses"), ("random_sobolev", "random + Sobolev"),
                        ("active", "active"), ("active_sobolev", "active + Sobolev")):
        r = [x for x in rows if x["strategy"] == name]
        ax.plot([x["cpu_s"] for x in r], [x["test_mm"] for x in r], "o-", label=label)
        for x in r:
            ax.annotate(str(x["poses"]), (x["cpu_s"], x["test_mm"]), textcoords="offset points", xytext=(4, 4),
                        fontsize=7)
    ax.axhline(target, color="0.5", ls="--", lw=0.8, label="target (random, whole pool)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):          # plain numbers: the log axes' powers of ten overlap
        axis.set_major_formatter(ScalarFormatter())
        axis.set_minor_formatter(NullFormatter())
    ax.set_xticks([t for t in (10, 20, 50, 100, 200, 500, 1000, 2000, 5000)
                   if min(x["cpu_s"] for x in rows) / 2 <= t <= 2 * max(x["cpu_s"] for x in rows)])
    ax.set_yticks([t for t in (0.1, 0.2, 0.3, 0.5, 1, 2, 3, 5, 10)
                   if min(x["test_mm"] for x in rows) / 2 <= t <= 2 * max(x["test_mm"] for x in rows)])
    ax.set_xlabel("CPU-seconds of ground truth (solves + sensitivities; random: the cheaper of those "
                  "and values-only solves)", fontsize=8)
    ax.set_ylabel("held-out mean vertex error [mm]")
    ax.set_title(f"{scene}: QNN error against the cost of its data (labels: poses)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
