"""Benchmark of the exports: ONNX against PyTorch, the reference runtime, USD and glTF round trips.

    python3 bench/export.py [--scene blob] [--out out] [--json]

Needs a scene run through ``make demo`` (default blob) for its trained QNN,
springs and test motion:

- ``onnx_max_diff`` (m): ONNX in onnxruntime against the eager model on the
  test motion's poses (and on random rotations, the export's own check);
  ``onnx_infer_ms`` / ``torch_infer_ms``: median time of that same pose batch,
  one thread each.
- the deformer bundle of the scene, played by the torch-free runtime: its
  errors against the report's in-process evaluation
  (``runtime_vs_report_max_mm``), and ``scene_runtime_ms_per_frame``.
- ``runtime_ms_per_frame`` on the 13,380-vertex MakeHuman body (game_engine
  rig): a bundle with a QNN of the scene's trained architecture over the body
  surface (untrained weights: the cost does not depend on them) and uniform
  springs, playing the CMU boxing clip retargeted from BVH.
- ``usd_roundtrip_max_diff`` (m): the four variants written to USD and read back.
- ``gltf_import_skin_diff`` (m): the MakeHuman body written to glTF and
  imported, skinned at random poses by both.

A readable table, and with ``--json`` one JSON object as the last line.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def median_ms(fn, repeats: int = 15) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(ts))


def onnx_vs_torch(qnn, theta, path: Path) -> dict:
    from qnn.export import export_onnx, onnx_max_diff
    from qnn.onnxrt import onnx_d_local, onnx_session
    export_onnx(qnn, path)
    x = qnn.features(theta)
    sess = onnx_session(path)
    xt = torch.as_tensor(x)
    model = qnn.model.eval()

    def torch_run():
        with torch.no_grad():
            return model(xt).numpy()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        diff = float(np.abs(onnx_d_local(sess, x) - torch_run()).max())
        t_torch = median_ms(torch_run)
        t_onnx = median_ms(lambda: onnx_d_local(sess, x))
    finally:
        torch.set_num_threads(threads)
    return {"onnx_max_diff": max(diff, onnx_max_diff(qnn, path)), "onnx_infer_ms": t_onnx,
            "torch_infer_ms": t_torch, "pose_batch": int(len(x))}


def body_runtime(qnn, tmp: Path) -> dict:
    """ms per frame of the reference runtime on the MakeHuman body, from the CMU boxing BVH."""
    from pipelines.export import write_bundle
    from pipelines.poses import MOTION_DIR
    from pipelines.runtime import Deformer
    from qnn.config import TrainConfig
    from qnn.infer import QNN
    from qnn.models import build_model
    from tetmesh.character import load_anny
    body = load_anny("game_engine")
    sk, n = body.skeleton, body.n_vertices
    joint_index = np.flatnonzero(sk.parents >= 0)
    cfg = qnn.model_config
    if qnn.kind == "pca":
        k = int(qnn.model.decoder.basis.shape[0])
        basis, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3 * n, k)))
        pca = {"basis": torch.as_tensor(basis.T, dtype=torch.float32), "scale": torch.full((k,), 1e-3),
               "mean": torch.zeros(3 * n)}
        model = build_model("pca", 9 * len(joint_index), cfg, pca=pca)
    else:
        from qnn.uvmap import uv_samples
        model = build_model("cnn", 9 * len(joint_index), cfg, points=uv_samples(body.F, body.face_uv, body.uv, n), n=n)
    q = QNN(model.eval(), qnn.kind, cfg, TrainConfig(), "body", "game_engine", sk.names,
            tuple(sk.names[j] for j in joint_index), joint_index, n)
    write_bundle(tmp / "body", q, body.V, body.F, body.W, sk, np.full(n, 400.0), np.full(n, 20.0), 30.0)
    d = Deformer(tmp / "body")
    clip = MOTION_DIR / "cmu_13_18_boxing.bvh"
    m = d.bvh_motion(clip, seconds=2.0)
    d.play(m.theta[:3], m.root_translation[:3])                 # warm (numba, onnxruntime) ...
    d.play(m.theta[:3], m.root_translation[:3], stepper=True)   # ... both spring paths
    p = d.play(m.theta, m.root_translation)
    fast = d.play(m.theta, m.root_translation, stepper=True)
    return {"runtime_ms_per_frame": 1000.0 * p.seconds / len(m.theta),
            "runtime_stepper_ms_per_frame": 1000.0 * fast.seconds / len(m.theta),
            "runtime_surface": f"MakeHuman body, {n} vertices, game_engine rig ({sk.n_bones} bones), "
                               f"{qnn.kind} QNN of the scene's architecture, {len(m.theta)} frames of "
                               f"{clip.name} at 30 fps"}


def scene_runtime(ev, tmp: Path) -> dict:
    from pipelines.export import write_deformer
    from pipelines.runtime import Deformer, errors_mm
    d = Deformer(write_deformer(ev, tmp / "scene").parent)
    ref = d.reference()
    d.play(ref["theta"][:3], ref["root_translation"][:3], ref["x_D"][0])
    p = d.play(ref["theta"], ref["root_translation"], ref["x_D"][0])
    got = errors_mm(p, ref["x_D"])
    exp = {k.removesuffix("_err_mm"): v for k, v in d.manifest["expected"].items()}
    fast = d.play(ref["theta"], ref["root_translation"], ref["x_D"][0], stepper=True)
    return {"runtime_err_mm": got, "report_err_mm": exp,
            "runtime_vs_report_max_mm": max(abs(got[k] - exp[k]) for k in exp),
            "stepper_vs_closed_form_max_m": float(np.abs(fast.springs - p.springs).max()),
            "scene_runtime_ms_per_frame": 1000.0 * p.seconds / len(ref["theta"]),
            "scene_vertices": int(d.n_vertices)}


def usd_roundtrip(ev, tmp: Path) -> float:
    from pipelines.export import read_usd_points, results_positions, write_results_usd
    pos, err = results_positions(ev)
    back = read_usd_points(write_results_usd(tmp / "r.usdc", ev.model.mesh.F, ev.motion.fps, pos, err))
    return float(max(np.abs(back[k] - pos[k]).max() for k in pos))


def gltf_skin_diff(tmp: Path) -> float:
    from tetmesh.character import load_anny
    from tetmesh.gltf import read_gltf, write_gltf
    from tetmesh.rig import forward_kinematics, random_poses
    from tetmesh.skinning import lbs
    ch = load_anny("game_engine")
    got = read_gltf(write_gltf(ch, tmp / "body.glb"))
    th = random_poses(ch.skeleton, 8, seed=11)
    return float(np.abs(lbs(ch.V, ch.W, forward_kinematics(ch.skeleton, th))
                        - lbs(got.V, got.W, forward_kinematics(got.skeleton, th))).max())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="blob")
    ap.add_argument("--out", type=Path, default=ROOT / "out")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    a = ap.parse_args(argv)
    from pipelines.export import evaluation
    ev = evaluation(a.scene, a.out)
    R = {"scene": ev.scene.name, "qnn_kind": ev.qnn.kind}
    with tempfile.TemporaryDirectory(prefix="ff-bench-export-") as td:
        tmp = Path(td)
        R.update(onnx_vs_torch(ev.qnn, ev.motion.theta, tmp / "qnn.onnx"))
        R.update(scene_runtime(ev, tmp))
        R.update(body_runtime(ev.qnn, tmp))
        R["usd_roundtrip_max_diff"] = usd_roundtrip(ev, tmp)
        R["gltf_import_skin_diff"] = gltf_skin_diff(tmp)
    R["checks"] = {"onnx_max_diff<=1e-5": R["onnx_max_diff"] <= 1e-5,
                   "usd_roundtrip_max_diff<=1e-6": R["usd_roundtrip_max_diff"] <= 1e-6,
                   "gltf_import_skin_diff<=1e-6": R["gltf_import_skin_diff"] <= 1e-6,
                   "runtime_vs_report_max_mm<=1e-3": R["runtime_vs_report_max_mm"] <= 1e-3}
    print(f"\nexport benchmark — scene {R['scene']} ({R['qnn_kind']} QNN, {R['scene_vertices']} surface vertices)")
    rows = [("ONNX vs PyTorch max |diff|", f"{R['onnx_max_diff']:.3g} m"),
            (f"ONNX inference ({R['pose_batch']} poses)", f"{R['onnx_infer_ms']:.3f} ms"),
            (f"PyTorch inference ({R['pose_batch']} poses)", f"{R['torch_infer_ms']:.3f} ms"),
            ("runtime vs report errors", f"{R['runtime_vs_report_max_mm']:.3g} mm"),
            ("  skinning / QNN / springs", " / ".join(f"{R['runtime_err_mm'][k]:.4f}" for k in
                                                      ("skinning", "qnn", "springs")) + " mm"),
            ("  per-frame stepper vs closed form", f"{R['stepper_vs_closed_form_max_m']:.3g} m"),
            ("runtime, scene surface", f"{R['scene_runtime_ms_per_frame']:.3f} ms/frame"),
            ("runtime, 13,380-vertex body", f"{R['runtime_ms_per_frame']:.3f} ms/frame "
                                            f"(per-frame stepper {R['runtime_stepper_ms_per_frame']:.3f})"),
            ("USD round trip max |diff|", f"{R['usd_roundtrip_max_diff']:.3g} m"),
            ("glTF import skin max |diff|", f"{R['gltf_import_skin_diff']:.3g} m")]
    for k, v in rows:
        print(f"{k:<40}{v:>32}")
    print(f"body runtime: {R['runtime_surface']}")
    print("checks: " + ", ".join(f"{k} {'ok' if v else 'FAILED'}" for k, v in R["checks"].items()))
    if a.json:
        print(json.dumps(R))
    return 0 if all(R["checks"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
