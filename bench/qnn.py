"""Benchmark of the quasistatic network: held-out error and inference time.

    python3 bench/qnn.py [--data out/<scene>/quasistatic.h5] [--json] [--quick]

Trains PCA+MLP and the pixel CNN on the dataset (split 80/10/10 by pose),
reports the mean vertex error of skinning alone and of skinning + each model
on the held-out test poses, the per-pose inference time (batch 1, CPU,
median), and draws out/qnn/error_vs_time.png. Without a dataset file it
generates a synthetic one (procedural two-bone bar, a known nonlinear pose ->
displacement map) and says so. With --json the last stdout line is one JSON
object.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from qnn.config import CNNConfig, PCAMLPConfig, TrainConfig  # noqa: E402
from qnn.data import load_quasistatic  # noqa: E402
from qnn.export import export_torchscript, load_torchscript  # noqa: E402
from qnn.infer import QNN  # noqa: E402
from qnn.plots import Method, error_vs_time_png  # noqa: E402
from qnn.skin import SkinRig, local_frames, skinned_positions  # noqa: E402
from qnn.synthetic import bar_dataset, bar_rig, bar_surface  # noqa: E402
from qnn.train import evaluate, loss_curve_png, train  # noqa: E402

SYNTH_RES = 24


def timings_ms(fn, repeats: int) -> np.ndarray:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000.0 * np.array(ts)


def median_ms(fn, repeats: int) -> float:
    return float(np.median(timings_ms(fn, repeats)))


def proxy_skin(n: int, b: int) -> SkinRig:
    """A dense-weight LBS of the dataset's size, for timing only (the dataset
    carries no rest surface or weights): n vertices, b bones, chain parents."""
    rng = np.random.default_rng(0)
    W = rng.random((n, b))
    return SkinRig(rng.normal(size=(n, 3)), W / W.sum(1, keepdims=True), np.arange(b) - 1, rng.normal(size=(b, 3)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "out" / "arm" / "quasistatic.h5"))
    ap.add_argument("--out", default=str(ROOT / "out" / "qnn"))
    ap.add_argument("--poses", type=int, default=1500, help="synthetic poses when --data is absent")
    ap.add_argument("--budget", type=float, default=150.0, help="training seconds per model")
    ap.add_argument("--quick", action="store_true", help="small synthetic problem, short training")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)   # extra threads cost more per step than they gain on a shared machine
    out = Path(args.out)
    data_path = Path(args.data)
    synthetic = not data_path.exists()
    if synthetic:
        poses = 300 if args.quick else args.poses
        data_path = bar_dataset(out / "synthetic_bar.h5", poses=poses, resolution=SYNTH_RES, seed=0)
        print(f"NOTE: {args.data} not found: using a SYNTHETIC dataset ({poses} poses, procedural bar, "
              f"known nonlinear pose->displacement map) at {data_path}")
    data = load_quasistatic(data_path)
    budget = 20.0 if args.quick else args.budget
    small = synthetic or data.n_vertices < 3000
    # small scenes: 64 px and half the channels (32->16->8->4), a cheaper step for a small surface
    cnn_cfg = CNNConfig(base_resolution=8, base_channels=32) if small else CNNConfig()
    pca_cfg = PCAMLPConfig(components=min(64, data.n_poses // 4), hidden=(256, 256))
    tcfg = dict(max_epochs=1000, patience=25, max_seconds=budget, progress=not args.json)
    skin = bar_rig(bar_surface(SYNTH_RES)) if synthetic else None
    res, methods, bundles = {}, [], {}
    for kind, cfg in (("pca", pca_cfg), ("cnn", cnn_cfg)):
        r = train(data, kind, cfg, TrainConfig(**tcfg))
        ev = evaluate(r.model, data, r.joint_index, r.split.test)
        q = QNN.from_training(r, data, skin=skin, metrics={"test_mean_mm": ev.qnn.mean_mm})
        q.save(out / f"qnn_{kind}.pt")
        loss_curve_png(r.history, out / f"loss_{kind}.png", title=f"{data.scene}: {kind} (best epoch {r.best_epoch})")
        th1 = data.theta[r.split.test[:1]]
        t = timings_ms(lambda: q.d_local(th1), 51)
        res[kind] = dict(ev=ev, result=r, infer_ms=float(np.median(t)), infer_min_ms=float(t.min()))
        bundles[kind] = q
    split = res["pca"]["result"].split
    # skinning time per pose (batch 1): the real rig for the synthetic bar, a same-size proxy otherwise
    rig = skin or proxy_skin(data.n_vertices, len(data.bones))
    th1 = data.theta[split.test[:1]]
    A1 = rig.transforms(th1)
    lbs_ms = median_ms(lambda: skinned_positions(rig.transforms(th1), rig.V), 51)
    frames_ms = median_ms(lambda: local_frames(A1), 51)       # R(θ) for d_world = R d_local
    best = min(("pca", "cnn"), key=lambda k: res[k]["ev"].qnn.mean_mm)
    ts_path = export_torchscript(bundles[best], out / f"qnn_{best}.ts")
    ts = load_torchscript(ts_path)
    x1 = torch.as_tensor(bundles[best].features(th1))
    with torch.no_grad():
        ts_ms = median_ms(lambda: ts(x1), 51)
    lbs = res["pca"]["ev"].lbs
    methods = [Method("skinning (LBS)", lbs_ms, lbs.mean_mm, lbs.p95_mm)]
    for kind, label in (("pca", "LBS + PCA+MLP"), ("cnn", "LBS + pixel CNN")):
        e = res[kind]["ev"].qnn
        methods.append(Method(label, lbs_ms + frames_ms + res[kind]["infer_ms"], e.mean_mm, e.p95_mm))
    if data.qs_solve_s is not None:
        methods.append(Method("quasistatic FEM solve", 1000.0 * data.qs_solve_s, 0.0, 0.0))
    chart = error_vs_time_png(methods, out / "error_vs_time.png",
                              title=f"{data.scene}{' (SYNTHETIC)' if synthetic else ''}: error vs time per pose")
    R = {
        "synthetic": synthetic, "data": str(data_path), "scene": data.scene,
        "train_poses": int(len(split.train)), "val_poses": int(len(split.val)), "test_poses": int(len(split.test)),
        "vertices": data.n_vertices, "joints": list(res["pca"]["result"].joints),
        "lbs_err_mm": lbs.mean_mm, "lbs_p95_mm": lbs.p95_mm, "lbs_max_mm": lbs.max_mm,
        "qnn_err_mm": res[best]["ev"].qnn.mean_mm, "best_model": best,
        "cnn_err_mm": res["cnn"]["ev"].qnn.mean_mm, "cnn_p95_mm": res["cnn"]["ev"].qnn.p95_mm,
        "cnn_max_mm": res["cnn"]["ev"].qnn.max_mm,
        "pca_err_mm": res["pca"]["ev"].qnn.mean_mm, "pca_p95_mm": res["pca"]["ev"].qnn.p95_mm,
        "pca_max_mm": res["pca"]["ev"].qnn.max_mm, "error_frame": res["pca"]["ev"].frame,
        "infer_ms": res[best]["infer_ms"], "cnn_infer_ms": res["cnn"]["infer_ms"],
        "pca_infer_ms": res["pca"]["infer_ms"],
        "cnn_infer_min_ms": res["cnn"]["infer_min_ms"], "pca_infer_min_ms": res["pca"]["infer_min_ms"],
        "load_average": list(os.getloadavg()), "torchscript_ms": ts_ms, "lbs_ms": lbs_ms,
        "frames_ms": frames_ms,
        "lbs_timing": "bar rig" if skin else "same-size proxy LBS",
        "qs_solve_s": data.qs_solve_s,
        "cnn_resolution": cnn_cfg.resolution, "pca_components": pca_cfg.components,
        "pca_explained": res["pca"]["result"].pca_explained,
        "cnn_epochs": len(res["cnn"]["result"].history["val"]), "pca_epochs": len(res["pca"]["result"].history["val"]),
        "cnn_train_s": res["cnn"]["result"].seconds, "pca_train_s": res["pca"]["result"].seconds,
        "qnn_over_lbs": res[best]["ev"].qnn.mean_mm / max(lbs.mean_mm, 1e-12),
        "goal_err_met": bool(res[best]["ev"].qnn.mean_mm <= 0.3 * lbs.mean_mm),
        "goal_infer_met": bool(res[best]["infer_ms"] <= 5.0),
        "chart": str(chart),
    }
    print(f"\nQNN benchmark — {data.scene}{'  [SYNTHETIC dataset: no solved data yet]' if synthetic else ''}")
    print(f"poses train/val/test {R['train_poses']}/{R['val_poses']}/{R['test_poses']}, {R['vertices']} vertices, "
          f"joints {R['joints']}, errors in the {R['error_frame']} frame on held-out poses")
    print(f"{'method':<24}{'mean mm':>10}{'p95 mm':>10}{'max mm':>10}{'ms/pose':>10}")
    print(f"{'skinning (LBS)':<24}{lbs.mean_mm:>10.3f}{lbs.p95_mm:>10.3f}{lbs.max_mm:>10.3f}{lbs_ms:>10.3f}")
    for kind, label in (("pca", "LBS + PCA+MLP"), ("cnn", f"LBS + CNN {cnn_cfg.resolution}px")):
        e = res[kind]["ev"].qnn
        print(f"{label:<24}{e.mean_mm:>10.3f}{e.p95_mm:>10.3f}{e.max_mm:>10.3f}{res[kind]['infer_ms']:>10.3f}")
    qs = "unknown (dataset has no qs_solve_s)" if data.qs_solve_s is None else f"{1000 * data.qs_solve_s:.1f} ms"
    print(f"{'quasistatic solve':<24}{'(truth)':>10}{'':>10}{'':>10}  {qs}")
    print(f"best {best}: {R['qnn_over_lbs']:.3f} x LBS error (goal <= 0.3: {'met' if R['goal_err_met'] else 'NOT met'}), "
          f"infer {R['infer_ms']:.2f} ms (goal <= 5: {'met' if R['goal_infer_met'] else 'NOT met'}), "
          f"TorchScript {ts_ms:.2f} ms; chart {chart}")
    if args.json:
        print(json.dumps(R))
    return R


if __name__ == "__main__":
    main()
