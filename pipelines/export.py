"""Results out of the toolchain, into the tools people use.

- ``write_deformer``: the trained deformer for an engine, one directory:
  ``qnn.onnx`` (``qnn.export.export_onnx``), ``deformer.npz`` (rest surface,
  weights, rig, per-vertex spring ks/kd), ``reference.npz`` (the test motion
  and its ground truth) and ``manifest.json`` (units, conventions, frame rate,
  joint list, file hashes, the in-process evaluation's errors). The runtime
  that plays it is ``pipelines.runtime``.
- ``write_results_usd``: the test motion's ground truth, skinning, skinning +
  QNN and skinning + QNN + springs as four time-sampled ``UsdGeom.Mesh`` prims
  of one ``.usdc``/``.usda`` file (``usd-core``), with a per-vertex ``error_mm``
  primvar; ``read_usd_points`` reads them back.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.runtime import MANIFEST_FORMAT

VARIANTS = ("ground_truth", "skinning", "qnn", "qnn_springs")


@dataclass(frozen=True, eq=False)
class Evaluation:
    """A scene's trained pieces and their test-motion evaluation (the report's numbers).

    errors : ``pipelines.report.MotionErrors`` of the test motion;
    root_translation : (N, 3) of that motion.
    """
    scene: object
    model: object
    qnn: object
    params: object
    motion: object
    errors: object
    root_translation: np.ndarray


def evaluation(scene, out: Path, model=None) -> Evaluation:
    """Load the scene's model, QNN, springs and test motion, and evaluate them as the report does."""
    import h5py
    from pipelines.learn import evaluation_scene, load_springs, motion_data, qnn_dir
    from pipelines.report import motion_errors
    from qnn.infer import QNN
    from tetmesh.scene import Scene, load
    scene = scene if isinstance(scene, Scene) else load(scene)
    out = Path(out)
    scene = evaluation_scene(scene, out)
    d = out / scene.name
    for f in (d / "dynamics.h5", qnn_dir(scene.name, out) / "qnn.pt", d / "springs.npz"):
        if not f.exists():
            raise FileNotFoundError(f"{f} is missing: run `python -m pipelines demo --scene {scene.name} "
                                    f"--out {out}` first")
    if model is None:
        from tetmesh.build import scene_model
        model = scene_model(scene, out, verbose=False)
    qnn = QNN.load(qnn_dir(scene.name, out) / "qnn.pt")
    params = load_springs(d / "springs.npz")
    test = motion_data(d / "dynamics.h5", scene.dynamics.test_motion)
    with h5py.File(d / "dynamics.h5", "r") as f:
        rt = f[f"{test.name}/root_translation"][:].astype(np.float64)
    return Evaluation(scene, model, qnn, params, test, motion_errors(model, qnn, params, test), rt)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _joint_map(skel):
    from pipelines.retarget import CMU_IGNORED, CMU_TO_GAME_ENGINE
    if all(b in skel.names for b in CMU_TO_GAME_ENGINE.values()):
        return {"source": "CMU BVH", "map": CMU_TO_GAME_ENGINE, "ignore": list(CMU_IGNORED)}
    return None


def write_bundle(dest: Path, qnn, rest, F, W, skeleton, ks, kd, fps: float, reference: dict | None = None,
                 expected: dict | None = None, reference_motion: str = "") -> Path:
    """Write a deformer bundle to the directory ``dest``; returns its manifest path.

    qnn : ``qnn.infer.QNN`` over the n surface vertices; rest (n, 3), F (k, 3),
    W (n, b) dense weights over ``skeleton``'s bones; ks, kd (n,) springs;
    fps the frame rate they were fitted at; reference : optional
    {theta (N, b, 3), root_translation (N, 3), x_D (N, n, 3), ...} and the
    ``expected`` errors (mm) the runtime should reproduce on it.
    """
    from qnn.export import export_onnx
    from tetmesh.io import atomic_savez
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    sk = skeleton
    if tuple(qnn.bones) != tuple(sk.names):
        raise ValueError(f"the QNN was trained on bones {qnn.bones[:4]}..., the rig has {sk.names[:4]}...: "
                         "retrain the QNN (python -m pipelines demo)")
    n = len(rest)
    if qnn.n_vertices != n or np.shape(W) != (n, sk.n_bones) or np.shape(ks) != (n,) or np.shape(kd) != (n,):
        raise ValueError(f"bundle shapes disagree: QNN n={qnn.n_vertices}, rest {np.shape(rest)}, W {np.shape(W)}, "
                         f"ks {np.shape(ks)}, kd {np.shape(kd)} for {sk.n_bones} bones")
    export_onnx(qnn, dest / "qnn.onnx")
    atomic_savez(dest / "deformer.npz", rest=np.asarray(rest, np.float64), F=np.asarray(F), W=np.asarray(W, np.float64),
                 ks=np.asarray(ks, np.float64), kd=np.asarray(kd, np.float64), joint_index=np.asarray(qnn.joint_index),
                 parents=sk.parents, heads=sk.heads, tails=sk.tails, frames=sk.frames, limits=sk.limits)
    files = {"qnn": "qnn.onnx", "arrays": "deformer.npz"}
    if reference is not None:
        atomic_savez(dest / "reference.npz", **reference)
        files["reference"] = "reference.npz"
    manifest = {
        "format": MANIFEST_FORMAT, "scene": qnn.scene, "rig": qnn.rig, "fps": float(fps),
        "n_vertices": int(n), "bones": list(sk.names), "qnn_joints": list(qnn.joints), "qnn_kind": qnn.kind,
        "units": "metres, seconds, radians",
        "conventions": {
            "theta": "(b, 3) Euler XYZ radians per bone in its rest frame, R = Rz Ry Rx (tetmesh.rig)",
            "skinning": "LBS: x = sum_j W_ij G_j [rest_i; 1], G_j = G_parent T(h_j) B_j R(theta_j) B_j^T T(-h_j)",
            "qnn": "rotations (B, 9J) float32 = row-major euler_xyz(theta[:, joint_index]) -> d_local (B, n, 3) m",
            "x_net": "x_skin + polar_rotation(A_3x3) d_local, A the blended transform of each vertex",
            "springs": "per-vertex zero-restlength spring x'' = ks (target - x) - kd x' towards the C1 cubic "
                       "through x_net samples (2 frames look-ahead), closed form per frame (springs.closed_form)"},
        "arrays": {"rest": "(n, 3)", "F": "(k, 3) outward", "W": "(n, b)", "ks": "(n,) 1/s^2",
                   "kd": "(n,) 1/s", "joint_index": "(J,)", "parents": "(b,)", "heads": "(b, 3)",
                   "tails": "(b, 3)", "frames": "(b, 3, 3) columns x, y, z", "limits": "(b, 3, 2) radians"},
        "reference_motion": reference_motion, "joint_map": _joint_map(sk), "expected": dict(expected or {}),
        "files": files, "sha256": {k: _sha(dest / f) for k, f in files.items()},
    }
    path = dest / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1))
    return path


def write_deformer(ev: Evaluation, dest: Path) -> Path:
    """The bundle of an ``evaluation``: its region surface, the test motion as reference and
    the report's errors on it as ``expected``; returns the manifest path."""
    import scipy.sparse as sp
    model = ev.model
    n = model.mesh.n_surface
    W = model.W[:n]
    W = np.asarray(W.todense() if sp.issparse(W) else W, np.float64)
    m = ev.motion
    ref = {"theta": m.theta, "root_translation": ev.root_translation, "x_D": m.x_D, "x_skin": m.x_skin, "t": m.t}
    expected = {f"{k}_err_mm": float(v.mean()) for k, v in ev.errors.per_frame_mm.items()}
    return write_bundle(dest, ev.qnn, model.mesh.X[:n], model.mesh.F, W, model.skeleton, ev.params.ks,
                        ev.params.kd, m.fps, ref, expected, m.name)


def write_results_usd(path, F, fps: float, positions: dict, errors_mm: dict | None = None,
                      spacing: float = 0.0) -> Path:
    """One USD stage with a time-sampled mesh per variant.

    Parameters
    ----------
    path : ``.usdc`` / ``.usda`` / ``.usd`` file.
    F : (k, 3) int outward triangles shared by every variant.
    fps : frames per second (``timeCodesPerSecond``; frame i at time code i).
    positions : name -> (N, n, 3) float positions (metres); one prim ``/Results/<name>``.
    errors_mm : optional name -> (N, n) per-vertex error, a vertex primvar ``error_mm``.
    spacing : x offset between prims (an xform op: the points stay in world coordinates).
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    shapes = {k: np.asarray(v).shape for k, v in positions.items()}
    if len(set(shapes.values())) != 1 or len(next(iter(shapes.values()))) != 3:
        raise ValueError(f"positions must all be (N, n, 3) of one shape, got {shapes}")
    N = next(iter(shapes.values()))[0]
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(N - 1)
    root = UsdGeom.Xform.Define(stage, "/Results")
    stage.SetDefaultPrim(root.GetPrim())
    F = np.asarray(F, np.int64)
    for k, (name, X) in enumerate(positions.items()):
        mesh = UsdGeom.Mesh.Define(stage, f"/Results/{name}")
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(F)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(F.ravel().astype(np.int32)))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        if spacing:
            mesh.AddTranslateOp().Set(Gf.Vec3d(k * spacing, 0.0, 0.0))
        pts = mesh.CreatePointsAttr()
        X = np.asarray(X, np.float32)
        for i in range(N):
            pts.Set(Vt.Vec3fArray.FromNumpy(X[i]), Usd.TimeCode(i))
        if errors_mm and name in errors_mm:
            pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("error_mm", Sdf.ValueTypeNames.FloatArray,
                                                         UsdGeom.Tokens.vertex)
            E = np.asarray(errors_mm[name], np.float32)
            for i in range(N):
                pv.Set(Vt.FloatArray.FromNumpy(E[i]), Usd.TimeCode(i))
    stage.GetRootLayer().Save()
    return path


def read_usd_points(path) -> dict:
    """name -> (N, n, 3) float64 time-sampled points of every mesh under ``/Results``."""
    from pxr import Usd, UsdGeom
    stage = Usd.Stage.Open(str(path))
    out = {}
    for prim in stage.GetPrimAtPath("/Results").GetChildren():
        if prim.IsA(UsdGeom.Mesh):
            attr = UsdGeom.Mesh(prim).GetPointsAttr()
            out[prim.GetName()] = np.stack([np.asarray(attr.Get(t), np.float64) for t in attr.GetTimeSamples()])
    return out


def results_positions(ev: Evaluation) -> tuple[dict, dict]:
    """(name -> (N, n, 3) positions, name -> (N, n) error mm) of the four variants."""
    e = ev.errors
    pos = {"ground_truth": e.x_D, "skinning": e.x["skinning"], "qnn": e.x["qnn"], "qnn_springs": e.x["springs"]}
    err = {"ground_truth": np.zeros(e.x_D.shape[:2]), "skinning": e.per_vertex_mm["skinning"],
           "qnn": e.per_vertex_mm["qnn"], "qnn_springs": e.per_vertex_mm["springs"]}
    return pos, err


def export_scene(scene, out: Path, dest: Path | None = None, model=None) -> dict:
    """Everything for one scene under ``dest`` (default ``OUT/<scene>/export``):
    ``deformer/`` (bundle), ``<scene>_results.usdc`` and ``<scene>_player.html``.

    Returns a dict of the written paths.
    """
    from pipelines.player import write_player
    ev = evaluation(scene, out, model)
    dest = Path(dest) if dest is not None else Path(out) / ev.scene.name / "export"
    pos, err = results_positions(ev)
    n = ev.model.mesh.n_surface
    F = np.asarray(ev.model.mesh.F)
    size = float(np.ptp(ev.model.mesh.X[:n], axis=0).max())
    return {"deformer": write_deformer(ev, dest / "deformer"),
            "usd": write_results_usd(dest / f"{ev.scene.name}_results.usdc", F, ev.motion.fps, pos, err,
                                     spacing=1.2 * size),
            "player": write_player(dest / f"{ev.scene.name}_player.html", F, ev.motion.fps, pos, err,
                                   title=f"{ev.scene.name}: test motion '{ev.motion.name}'")}


def main(argv=None) -> int:
    """``python -m pipelines.export --scene S --out OUT [--dest DIR]``: ``export_scene`` of a demo'd scene."""
    import argparse
    ap = argparse.ArgumentParser(prog="python -m pipelines.export",
                                 description="deformer bundle, USD results and the player of a scene run by `demo`")
    ap.add_argument("--scene", default="blob")
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument("--dest", type=Path, default=None, help="default OUT/<scene>/export")
    a = ap.parse_args(argv)
    for k, p in export_scene(a.scene, a.out, a.dest).items():
        print(f"[export] {k}: {p}")
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
