"""QNN held-out error against the CPU-seconds of ground truth it was trained on.

    python3 bench/qnn_data.py [--scene arm] [--out out] [--seeds 2] [--json]

Reads ``OUT/<scene>/quasistatic.h5`` (real FEM samples with their sensitivity ``dd_local``;
run ``make demo SCENE=<scene>`` or ``fleshforge dataset`` first) and its per-sample store (the
solve and sensitivity seconds of every sample). A fixed test set (``--test`` poses, never
trained on) and validation set are carved out by a seeded permutation; the rest, in that
random order, is the pool. For each strategy the PCA+MLP decoder of the QNN stage is trained
on the first m pool poses for a ladder of m:

- ``random``: values only; its ground truth costs the poses' solves;
- ``random_sobolev``: values and derivatives (``qnn.sobolev``, the stage's weight and
  directions); its ground truth costs the solves plus the sensitivities;
- ``active`` / ``active_sobolev``: the same two fits, but past the first ladder step the pool
  poses are taken where the current QNN is least trustworthy: an ensemble of ``ENSEMBLE``
  networks (seeds) trained on the poses chosen so far predicts every remaining pool pose, and
  the poses with the largest disagreement (mean over vertices of the ensemble's spread, mm)
  come next (``most_disputed``). The ground truth of a chosen pose is read from the dataset,
  as a solve would give it; deterministic for a given dataset.

Error is the mean vertex distance (mm) of x_skin + R d_net to the FEM equilibrium on the test
poses (R the dataset's frames), the median over ``--seeds`` training seeds. The target is the
error random sampling reaches with the whole pool; ``poses_to_target_*`` is the first m of the
ladder (log-interpolated) where a strategy gets there, ``cpu_s_to_target_*`` its cost, and
``cost_ratio = cpu_s_to_target_best / cpu_s_to_target_random``. The active strategies select
offline from the solved pool (the dataset stage still orders its waves by distance from rest:
the JSON says so). Draws ``OUT/<scene>/qnn_data_efficiency.png``.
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
from pipelines.store import SampleStore  # noqa: E402
from qnn.config import PCAMLPConfig, TrainConfig  # noqa: E402
from qnn.models import default_components  # noqa: E402
from qnn.data import load_quasistatic  # noqa: E402
from qnn.skin import rotation_features  # noqa: E402
from qnn.train import Split, evaluate, predict, train  # noqa: E402

LADDER = (20, 30, 45, 70, 100)
ENSEMBLE = 3


def sample_costs(d: Path, sample_id: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(solve seconds, sensitivity seconds) per published sample, from the per-sample store."""
    by_id = {}
    store = SampleStore(d / "quasistatic")
    for key in store.stored_keys():
        s = store.load(key)
        if s is not None:
            st = s["stats"]
            by_id[int(st["sample_id"])] = (float(st["seconds"]), float(st.get("sensitivity_seconds", np.nan)))
    missing = [int(i) for i in sample_id if int(i) not in by_id]
    if missing:
        raise SystemExit(f"{d}/quasistatic: no stored sample for ids {missing[:5]}...: rerun the dataset stage")
    c = np.array([by_id[int(i)] for i in sample_id])
    return c[:, 0], c[:, 1]


def most_disputed(predictions: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k candidates whose ensemble predictions (E, C, n, 3) disagree most: the
    mean over vertices of the norm of the per-vertex standard deviation; ties by index."""
    spread = np.linalg.norm(np.asarray(predictions, np.float64).std(axis=0), axis=-1).mean(axis=-1)
    return np.argsort(-spread, kind="stable")[:k]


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
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--test", type=int, default=40)
    ap.add_argument("--val", type=int, default=20)
    ap.add_argument("--ladder", default=",".join(map(str, LADDER)),
                    help="training-pool sizes below the whole pool, comma-separated")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    d = a.out / a.scene
    data = load_quasistatic(d / "quasistatic.h5")
    if not data.has_sensitivity:
        raise SystemExit(f"{d / 'quasistatic.h5'} has no dd_local: rerun `fleshforge dataset --scene {a.scene}`")
    solve_s, sens_s = sample_costs(d, data.sample_id)
    P = data.n_poses
    perm = np.random.default_rng(12345).permutation(P)
    test, val, pool = np.sort(perm[:a.test]), np.sort(perm[a.test:a.test + a.val]), perm[a.test + a.val:]
    ladder = [m for m in sorted(int(x) for x in a.ladder.split(",") if x) if m < len(pool)] + [len(pool)]
    stage = QNNSettings()
    base = TrainConfig.from_dict(dict(stage.train, progress=False))
    w_sob = float(stage.train["sobolev_weight"])
    strategies = {"random": (0.0, False), "random_sobolev": (w_sob, False), "active": (0.0, True),
                  "active_sobolev": (w_sob, True)}

    def fit(idx, w, seed):
        modes = default_components(len(idx), data.dd_local.shape[1] if w > 0 else 0)    # as the stage
        cfg = PCAMLPConfig.from_dict(dict(stage.pca, components=modes))
        return train(data, "pca", cfg, TrainConfig.from_dict(dict(base.to_dict(), seed=seed, sobolev_weight=w)),
                     Split(np.sort(idx), val, test))

    fixed = {False: float(solve_s[val].sum()), True: float(solve_s[val].sum() + sens_s[val].sum())}
    rows, curves, cum = [], {}, {}
    for name, (w, active) in strategies.items():
        per_pose = solve_s + (sens_s if w > 0 else 0.0)
        order = list(pool[:ladder[0]])                     # every strategy starts from the same random poses
        errs = []
        for m in ladder:
            if active and m > len(order):
                chosen = set(order)
                rest = np.array([i for i in pool if i not in chosen])
                nets = [fit(np.array(order), w, 100 + seed) for seed in range(ENSEMBLE)]
                feats = rotation_features(data.theta[rest], nets[0].joint_index)    # one joint set for all
                preds = np.stack([predict(r.model, feats) for r in nets])
                order += list(rest[most_disputed(preds, m - len(order))])
            elif not active:
                order = list(pool[:m])
            e, secs = [], []
            for seed in range(a.seeds):
                t0 = time.perf_counter()
                r = fit(np.array(order[:m]), w, seed)
                secs.append(time.perf_counter() - t0)
                e.append(evaluate(r.model, data, r.joint_index, test).qnn.mean_mm)
            errs.append(float(np.median(e)))
            rows.append({"strategy": name, "poses": m, "cpu_s": fixed[w > 0] + float(per_pose[order[:m]].sum()),
                         "test_mm": errs[-1], "test_mm_seeds": e, "train_s": float(np.median(secs))})
            print(f"{name:15s} {m:4d} poses  {rows[-1]['cpu_s']:8.0f} cpu-s  {errs[-1]:.3f} mm", flush=True)
        curves[name] = errs
        cum[name] = [r["cpu_s"] for r in rows if r["strategy"] == name]
    target = curves["random"][-1]
    reach = {k: first_reaching(ladder, v, target) for k, v in curves.items()}
    spent = {k: cost_on_ladder(reach[k], ladder, cum[k]) for k in reach}
    best = min(spent, key=spent.get)
    res = {"scene": a.scene, "dataset": str(d / "quasistatic.h5"), "fallback": None, "poses": int(P),
           "test_poses": int(a.test), "val_poses": int(a.val), "pool": int(len(pool)), "seeds": a.seeds,
           "target_mm": target, "target_poses": int(len(pool)),
           "target_note": f"random sampling's error with the whole pool ({len(pool)} poses; the dataset's "
                          f"{P} less the fixed test and validation poses)",
           "strategies": {"random": "values", "random_sobolev": f"values + derivatives, weight {w_sob}",
                          "active": f"values; poses by the disagreement of {ENSEMBLE} networks, selected "
                                    f"offline from the solved pool",
                          "active_sobolev": "values + derivatives; poses as active"},
           "poses_to_target": reach, "cpu_s_to_target": spent,
           "solve_s_median": float(np.median(solve_s)), "sensitivity_s_median": float(np.nanmedian(sens_s)),
           "poses_to_target_random": reach["random"], "poses_to_target_best": reach[best], "best": best,
           "cpu_s_to_target_random": spent["random"], "cpu_s_to_target_best": spent[best], "rows": rows}
    res["cost_ratio"] = res["cpu_s_to_target_best"] / res["cpu_s_to_target_random"]
    png = chart(rows, target, d / "qnn_data_efficiency.png", a.scene)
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
    ax.set_xlabel("CPU-seconds of ground truth (solves + sensitivities used)")
    ax.set_ylabel("held-out mean vertex error [mm]")
    ax.set_title(f"{scene}: QNN error against the cost of its data (labels: poses)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    main()
