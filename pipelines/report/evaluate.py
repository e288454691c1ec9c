"""Evaluation of the pipeline's outputs: errors per method and motion, the springs' gain, and
the skinning row of the stability table (read from the dataset; no physics solved here)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def springs_gain(springs_err: float, qnn_err: float) -> float:
    """1 − springs_err / qnn_err: the fraction of the QNN's dynamic error the springs remove."""
    if not (math.isfinite(springs_err) and math.isfinite(qnn_err)) or qnn_err <= 0:
        raise ValueError(f"springs_gain needs finite errors and qnn_err > 0, got {springs_err}, {qnn_err}")
    return 1.0 - springs_err / qnn_err


def surface_volume(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Enclosed volume of closed outward triangle meshes, V (..., n, 3), F (k, 3) → (...)."""
    a, b, c = V[..., F[:, 0], :], V[..., F[:, 1], :], V[..., F[:, 2], :]
    return np.einsum("...ki,...ki->...", a, np.cross(b, c)) / 6.0


@dataclass(frozen=True, eq=False)
class MotionErrors:
    """Positions and errors of the three methods on one motion.

    x : {'skinning', 'qnn', 'springs'} -> (N, n, 3) positions; x_D (N, n, 3);
    per_frame_mm : name -> (N,) mean vertex error; per_vertex_mm : name -> (N, n).
    """
    motion: str
    t: np.ndarray
    x: dict
    x_D: np.ndarray
    per_frame_mm: dict
    per_vertex_mm: dict
    sim_s_per_frame: float


def motion_errors(model, qnn, params, motion) -> MotionErrors:
    """Skinning / QNN / QNN + springs against ``motion.x_D`` (springs from rest: x_D[0], v = 0)."""
    from pipelines.learn import qnn_positions
    from springs.closed_form import simulate
    from springs.cubic import cubic_target
    x_net = qnn_positions(qnn, model, motion)
    dt = 1.0 / motion.fps
    x_spr = simulate(params.ks, params.kd, cubic_target(x_net, dt), motion.x_D[0],
                     np.zeros_like(motion.x_D[0])).x
    x = {"skinning": motion.x_skin, "qnn": x_net, "springs": x_spr}
    pv = {k: 1000.0 * np.linalg.norm(v - motion.x_D, axis=-1) for k, v in x.items()}
    sims = motion.seconds[motion.seconds > 0]
    return MotionErrors(motion.name, motion.t, x, motion.x_D, {k: v.mean(axis=1) for k, v in pv.items()}, pv,
                        float(np.median(sims)) if len(sims) else float("nan"))


def skinning_row(model, qnn, qs_path: Path, test_idx: np.ndarray) -> dict:
    """Skinning vs skinning + QNN on a held-out quasistatic pose: one stability-table row (the
    keys of ``bench/stability.py``'s rows).

    With contact regions (the armpit) the pose is the held-out one where
    skinning interpenetrates most, and the row counts the surface vertices of
    one region inside the other (``fem.contact.ContactSurface.penetration``,
    search depth 2 mean edge lengths) for skinning, skinning + QNN and the
    FEM solution; without, the most bent held-out pose. Both report the
    enclosed-volume change against the quasistatic FEM shape of the pose.
    """
    from qnn.data import load_quasistatic
    from qnn.skin import local_frames, world_displacements
    data = load_quasistatic(qs_path)
    idx = np.asarray(test_idx, np.int64) if len(test_idx) else np.arange(data.n_poses)
    n = model.mesh.n_surface
    F = np.asarray(model.mesh.F)
    contact = tuple(getattr(model, "contact_faces", ()) or ())
    pen = None
    if contact:
        from fem.contact import ContactSurface
        cs = ContactSurface(F, contact)
        X0 = model.mesh.X[:n]
        depth = 2.0 * float(np.linalg.norm(X0[F[:, 0]] - X0[F[:, 1]], axis=1).mean())

        def pen(x):
            v, d = cs.penetration(np.asarray(x, np.float64), depth)
            return len(np.unique(v)), float(d.max()) if len(d) else 0.0
        i = int(idx[np.argmax([pen(data.x_skin[k])[0] for k in idx])])
    else:
        i = int(idx[np.argmax(np.abs(data.theta[idx]).sum(axis=(1, 2)))])
    th = data.theta[i:i + 1]
    A = model.skin_transforms(th)[:, :n]
    x_lbs = data.x_skin[i].astype(np.float64)
    x_net = x_lbs + world_displacements(local_frames(A), qnn.d_local(th))[0]
    x_qs = data.x_qs[i].astype(np.float64)
    v_lbs, v_net, v_qs = (float(surface_volume(x, F)) for x in (x_lbs, x_net, x_qs))
    nums = {"pose": i, "volume_rest_m3": float(surface_volume(model.mesh.X[:n], F)), "volume_lbs_m3": v_lbs,
            "volume_qnn_m3": v_net, "volume_fem_m3": v_qs, "lbs_volume_error": v_lbs / v_qs - 1.0,
            "qnn_volume_error": v_net / v_qs - 1.0}
    better_volume = abs(nums["qnn_volume_error"]) < abs(nums["lbs_volume_error"])
    if pen is not None:
        for name, x in (("lbs", x_lbs), ("qnn", x_net), ("fem", x_qs)):
            nums[f"{name}_interpenetrating"], nums[f"{name}_max_depth_m"] = pen(x)
        std = (f"{nums['lbs_interpenetrating']} vertices inside the other region (max "
               f"{1000 * nums['lbs_max_depth_m']:.3g} mm); volume {100 * nums['lbs_volume_error']:+.2f} % vs FEM")
        ours = (f"{nums['qnn_interpenetrating']} vertices inside (max {1000 * nums['qnn_max_depth_m']:.3g} mm; "
                f"FEM {nums['fem_interpenetrating']}); volume {100 * nums['qnn_volume_error']:+.2f} % vs FEM")
        failed = nums["lbs_interpenetrating"] > 0
        ok = nums["qnn_interpenetrating"] < nums["lbs_interpenetrating"] or (not failed and better_volume)
        where = "armpit (contact regions)"
    else:
        std = f"volume {100 * nums['lbs_volume_error']:+.2f} % vs FEM"
        ours = f"volume {100 * nums['qnn_volume_error']:+.2f} % vs FEM"
        # skinning "fails" here: it loses more than 1 % of the FEM volume and more than the QNN
        failed = abs(nums["lbs_volume_error"]) > 0.01 and better_volume
        ok, where = better_volume, "most bent held-out pose (the scene has no contact regions)"
    return {"case": f"skinning: {where}, pose {i}", "standard": "linear blend skinning", "standard_outcome": std,
            "standard_failed": bool(failed), "ours": "skinning + QNN", "ours_outcome": ours,
            "ours_succeeded": bool(ok), "numbers": nums}
