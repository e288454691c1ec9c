"""The main job's report: ``OUT/<scene>/report.html`` + ``report.json`` + PNGs.

Everything shown is read from files the pipeline wrote (``dynamics.h5``,
``quasistatic.h5``, ``qnn/``, ``springs.npz``) or measured live here (cost
per frame, the stability cases); nothing is typed in by hand.

- evaluation on the scene's TEST motion (the springs are fitted on the TRAIN
  motion; the QNN only ever sees quasistatic poses): per-frame mean vertex error (mm) against the
  backward-Euler ground truth of skinning, skinning + QNN, skinning + QNN +
  springs (closed-form update from rest, paper Eq. 7-13);
- cost per frame (ms, median of repeated runs in this process) of each, and the
  full simulation's s/frame from the dynamics stats;
- the stability table: four small problems where a standard method fails and
  what ours does instead (``stability_cases``);
- what the scene modelled and left out, with the whole-body estimate.

``report.json`` holds every number; ``report(...)`` is cached on the content
keys of its inputs (a second call with nothing changed reuses the files).
"""
from __future__ import annotations

import hashlib
import html
import json
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fem.problem import grid_bar

REPORT_VERSION = "fleshforge-report/1"
REPO = Path(__file__).resolve().parents[1]
#: test-motion frames drawn coloured by error
PICTURE_FRAMES = 3


# --- small helpers -----------------------------------------------------------

def springs_gain(springs_err: float, qnn_err: float) -> float:
    """1 − springs_err / qnn_err: the fraction of the QNN's dynamic error the springs remove."""
    if not (math.isfinite(springs_err) and math.isfinite(qnn_err)) or qnn_err <= 0:
        raise ValueError(f"springs_gain needs finite errors and qnn_err > 0, got {springs_err}, {qnn_err}")
    return 1.0 - springs_err / qnn_err


def median_ms(fn, repeats: int = 7, inner: int = 10) -> float:
    """Median over ``repeats`` of the mean wall time of ``inner`` calls of ``fn``, ms."""
    fn()  # warm up (numba compile, caches)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        ts.append((time.perf_counter() - t) / inner)
    return 1000.0 * float(np.median(ts))


def surface_volume(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Enclosed volume of closed outward triangle meshes, V (..., n, 3), F (k, 3) → (...)."""
    a, b, c = V[..., F[:, 0], :], V[..., F[:, 1], :], V[..., F[:, 2], :]
    return np.einsum("...ki,...ki->...", a, np.cross(b, c)) / 6.0


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


# --- stability cases (small problems, seconds) -------------------------------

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


def skinning_case(model, qnn, qs_path: Path, test_idx: np.ndarray) -> StabilityCase:
    """Skinning vs skinning + QNN on a held-out quasistatic pose.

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
    return StabilityCase(f"skinning: {where}, pose {i}", "linear blend skinning", std,
                         bool(failed), "skinning + QNN", ours, bool(ok), nums)


def stability_cases(model=None, qnn=None, qs_path: Path | None = None, test_idx=()) -> list[StabilityCase]:
    """Every stability row; the skinning row needs the scene's model, QNN and dataset."""
    rows = [inverted_element_case(), explicit_step_case(), newton_line_search_case()]
    if model is not None and qnn is not None and qs_path is not None:
        rows.append(skinning_case(model, qnn, qs_path, np.asarray(test_idx, np.int64)))
    return rows


# --- evaluation on the test motion -------------------------------------------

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


def _polar_kernel():
    import numba

    @numba.njit(cache=True)
    def polar(M, out, tol, max_iters):   # per matrix: R <- (R + R^-T) / 2
        ok = True
        for k in range(M.shape[0]):
            R = M[k].copy()
            C = np.empty((3, 3))
            for _ in range(max_iters):
                for i in range(3):
                    p, q = (i + 1) % 3, (i + 2) % 3
                    for j in range(3):
                        u, v = (j + 1) % 3, (j + 2) % 3
                        C[i, j] = R[p, u] * R[q, v] - R[p, v] * R[q, u]
                det = R[0, 0] * C[0, 0] + R[0, 1] * C[0, 1] + R[0, 2] * C[0, 2]
                if det <= 0.0:
                    ok = False
                    break
                change = 0.0
                for i in range(3):
                    for j in range(3):
                        r = 0.5 * (R[i, j] + C[i, j] / det)
                        change = max(change, abs(r - R[i, j]))
                        R[i, j] = r
                if change < tol:
                    break
            out[k] = R
        return ok
    return polar


_POLAR = []


def polar_rotations_newton(M: np.ndarray, tol: float = 1e-13, max_iters: int = 30) -> np.ndarray:
    """(..., 3, 3) rotation factor of the polar decomposition by Newton's iteration
    R <- (R + R^-T) / 2 (Higham), per matrix in a compiled loop.

    The runtime path: blended skinning transforms are near-rotations, so a few
    iterations replace a batched SVD. Raises ``ValueError`` for det <= 0.
    """
    if not _POLAR:
        _POLAR.append(_polar_kernel())
    M = np.asarray(M, np.float64)
    flat = np.ascontiguousarray(M.reshape(-1, 3, 3))
    out = np.empty_like(flat)
    if not _POLAR[0](flat, out, tol, max_iters):
        raise ValueError("polar_rotations_newton: a transform with det <= 0 has no rotation factor; "
                         "check the skinning weights")
    return out.reshape(M.shape)


def frame_costs(model, qnn, params, theta: np.ndarray) -> dict:
    """Measured ms per frame: skinning, skinning + QNN, + springs update, on one pose."""
    from qnn.skin import local_frames, world_displacements
    from springs.runtime import FrameStepper
    from tetmesh.rig import forward_kinematics
    from tetmesh.skinning import lbs, lbs_transforms
    n = model.mesh.n_surface
    th = theta[len(theta) // 2][None]
    X, W = model.mesh.X[:n], model.W[:n]

    def skin():   # the runtime skins only the region surface
        return lbs(X, W, forward_kinematics(model.skeleton, th))
    def with_qnn(frames=polar_rotations_newton):   # transforms once: positions and frames from A
        A = lbs_transforms(W, forward_kinematics(model.skeleton, th))
        xs = np.einsum("pnij,nj->pni", A[..., :3], X) + A[..., 3]
        return xs + world_displacements(frames(A[..., :3]), qnn.d_local(th))

    # the timed runtime path gives the evaluated positions (SVD polar frames) to round-off
    dev = float(np.abs(with_qnn() - with_qnn(local_frames)).max())
    if dev > 1e-9:
        raise RuntimeError(f"runtime QNN path deviates {dev:.3g} m from the evaluated one")

    st = FrameStepper(params.ks, params.kd, 1.0 / 30.0)
    x, v = np.zeros((n, 3)), np.zeros((n, 3))
    w = [np.ascontiguousarray(np.random.default_rng(i).normal(size=(n, 3)) * 1e-3) for i in range(4)]
    def step():
        st.advance(x, v, *w)

    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)          # one core per character at runtime
    try:
        t_skin = median_ms(skin)
        t_qnn = median_ms(with_qnn)
        t_spr = median_ms(step, inner=200)
    finally:
        torch.set_num_threads(threads)
    return {"skinning_ms": t_skin, "qnn_ms": t_qnn, "springs_step_ms": t_spr, "qnn_springs_ms": t_qnn + t_spr}


# --- pictures ----------------------------------------------------------------

def _up_front(model):
    """The up and facing directions of the scene's character (anny: z up, facing −y)."""
    return np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0])


def error_pictures_png(path: Path, model, ev: MotionErrors, frames) -> Path:
    """Fig. 1-2 style: rows = test-motion frames, columns = ground truth + each method coloured by error."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from tetmesh.render import draw_surface, view_basis
    F = np.asarray(model.mesh.F)
    up, _ = _up_front(model)
    basis = view_basis(up, azimuth_deg=20.0)
    names = ("skinning", "qnn", "springs")
    # one scale for all methods, set by the QNN so QNN vs QNN + springs differences show (skinning saturates)
    vmax = max(float(np.percentile(ev.per_vertex_mm["qnn"][frames], 99)), 1e-6)
    norm, cm = Normalize(0.0, vmax), plt.get_cmap("inferno")
    P = ev.x_D[frames] @ basis[:2].T                       # screen extents of the shown frames
    aspect = float(np.ptp(P[..., 1]) / max(np.ptp(P[..., 0]), 1e-12))
    fig, axs = plt.subplots(len(frames), 4, figsize=(16, min(4.5, 0.5 + 4 * aspect) * len(frames) + 0.6),
                            squeeze=False, layout="constrained")
    for r, f in enumerate(frames):
        draw_surface(axs[r, 0], ev.x_D[f], F, np.full((len(F), 3), 0.75), basis)
        axs[r, 0].set_title(f"ground truth, t = {ev.t[f]:.2f} s", fontsize=9)
        for c, k in enumerate(names, 1):
            col = np.asarray(cm(norm(ev.per_vertex_mm[k][f][F].mean(axis=1))))[:, :3]
            draw_surface(axs[r, c], ev.x[k][f], F, col, basis)
            axs[r, c].set_title(f"{'skinning + QNN + springs' if k == 'springs' else 'skinning + QNN' if k == 'qnn' else k}"
                                f": mean {ev.per_frame_mm[k][f]:.2f} mm", fontsize=9)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cm), ax=axs, shrink=0.6, label="vertex error [mm] (clipped at the QNN's 99th percentile)", extend="max")
    fig.suptitle(f"test motion '{ev.motion}': per-vertex error vs backward Euler")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def pareto_png(path: Path, points: dict) -> Path:
    """Error (mm) against cost per frame (ms, log) for each method: points name -> (ms, mm)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    points = {k: v for k, v in points.items() if np.isfinite(v).all() and v[0] > 0}
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (name, (ms, mm)) in enumerate(points.items()):
        ax.scatter([ms], [mm], s=60, color=f"C{i}", zorder=3)
        # alternate label sides: QNN and QNN+springs sit at nearly the same cost
        ax.annotate(f"{name}\n{ms:.3g} ms, {mm:.3g} mm", (ms, mm), textcoords="offset points",
                    xytext=(8, 6) if i % 2 == 0 else (-8, 6), ha="left" if i % 2 == 0 else "right",
                    fontsize=8)
    ms = np.array([p[0] for p in points.values()])
    ax.set_xscale("log")
    mm = np.array([p[1] for p in points.values()])
    ax.set_xlim(ms.min() / 3, ms.max() * 8)
    ax.set_ylim(-0.05 * mm.max(), 1.2 * mm.max())
    ax.set_xlabel("cost per frame [ms] (measured, this machine)")
    ax.set_ylabel("mean vertex error vs backward Euler [mm]")
    ax.set_title("test motion (unseen): error against cost per frame")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- scope --------------------------------------------------------------------

def scope(model, out: Path, sim_s_per_frame: float) -> dict:
    """What the scene modelled and left out, and the cost saved against the whole body."""
    mesh, scene = model.mesh, model.scene
    X, T = mesh.X, mesh.T
    vol = np.abs(np.linalg.det(X[T[:, 1:]] - X[T[:, :1]])) / 6.0
    ch = model.character
    body_volume = float(abs(surface_volume(np.asarray(ch.V, float), np.asarray(ch.F))))
    body_mesh = Path(out) / "body" / "mesh.npz"
    if body_mesh.exists() and scene.name != "body":
        with np.load(body_mesh) as z:
            body_tets, how = int(len(z["T"])), f"measured ({body_mesh})"
    else:
        body_tets, how = int(round(body_volume / float(vol.mean()))), \
            "estimate: character surface volume / the region's mean tet volume"
    contacts = [[list(a), list(b)] for a, b in getattr(scene.contact, "pairs", ())]
    truncated = {}
    dyn = Path(out) / scene.name / "dynamics.h5"
    if dyn.exists():
        from pipelines.store import h5_attr
        truncated = json.loads(h5_attr(dyn, "truncated_motions") or "{}")
    left_out = ([f"{n}: frames {t['frames']}-{t['of'] - 1} (did not converge: {t['reason'][:200]})"
                 for n, t in truncated.items()]
                + ([f"random poses whose skinning puts a contact part more than "
                    f"{1000 * scene.poses.max_skin_penetration:g} mm inside the other (redrawn)"]
                   if scene.poses.max_skin_penetration else []))
    return {"sampled_joints": list(scene.poses.joints), "left_out": left_out, "region_bones": list(getattr(scene.region, "bones", ()) or ()), "character": scene.character.source,
            "tets": int(mesh.n_tets), "nodes": int(mesh.n_nodes), "surface_vertices": int(mesh.n_surface),
            "kinematic_nodes": int(np.sum(model.kinematic)), "region_volume_m3": float(vol.sum()),
            "mean_tet_volume_m3": float(vol.mean()), "body_volume_m3": body_volume,
            "whole_body_tets": body_tets, "whole_body_tets_how": how, "contact_pairs": contacts,
            "tet_ratio": body_tets / max(mesh.n_tets, 1),
            "whole_body_sim_s_per_frame_estimate": sim_s_per_frame * body_tets / max(mesh.n_tets, 1)}


# --- stage charts -------------------------------------------------------------

STAGE_CHARTS = (
    ("quasistatic: resolution x tolerance", ("fem/qs_time_vs_accuracy.png",),
     "python3 bench/quasistatic_chart.py"),
    ("integrators: error vs cost", ("springs/error_vs_cost.png",), "python3 bench/springs.py"),
    ("integrators: large-step stability", ("springs/stability.png",), "python3 bench/springs.py"),
    ("dynamics: symplectic vs backward Euler", ("fem/stability_dynamics.png",), "python3 bench/dynamics.py"),
    ("QNN models: error vs time", ("qnn/error_vs_time.png",), "python3 bench/qnn.py"),
)


def _chart_path(out: Path, rels) -> Path | None:
    return next((r / rel for r in (Path(out), REPO / "out") for rel in rels if (r / rel).exists()), None)


def _charts_found(out: Path) -> list:
    """(path, mtime) of each stage chart found: a new or redrawn chart refreshes the report."""
    found = [_chart_path(out, rels) for _, rels, _ in STAGE_CHARTS]
    return [(str(p), p.stat().st_mtime_ns) if p else None for p in found]


def stage_charts(out: Path, dest: Path) -> list[dict]:
    """Copy the stage charts found in ``out/`` (or the repo's ``out/``) next to the report."""
    rows = []
    for title, rels, cmd in STAGE_CHARTS:
        found = _chart_path(out, rels)
        if found is None:
            rows.append({"title": title, "file": None, "note": f"not generated (run `{cmd}`)"})
            continue
        name = "stage_" + "_".join(found.parts[-2:])
        shutil.copyfile(found, dest / name)
        rows.append({"title": title, "file": name, "note": f"from {found}"})
    return rows


# --- the report ----------------------------------------------------------------

def _inputs_key(scene, out: Path) -> str:
    from pipelines.learn import _read_json, _scene_hash, qnn_dir
    d = Path(out) / scene.name
    q = _read_json(qnn_dir(scene.name, out) / "manifest.json") or {}
    s = _read_json(d / "springs.json") or {}
    h = hashlib.sha256()
    for part in (REPORT_VERSION, _scene_hash(d / "quasistatic.h5"), _scene_hash(d / "dynamics.h5"),
                 q.get("key", ""), s.get("key", ""), scene.dynamics.test_motion, _charts_found(out),
                 hashlib.sha256(Path(__file__).read_bytes()).hexdigest()):
        h.update(str(part).encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def report(scene, out: Path = Path("out"), model=None, with_status: bool = False, force: bool = False):
    """Evaluate the scene's pipeline outputs on its TEST motion and write the report.

    Returns the path of ``OUT/<scene>/report.html`` (with ``with_status``: a
    tuple (path, reused)). Reuses the files when the inputs' keys are unchanged.
    """
    from pipelines.learn import evaluation_scene, load_springs, motion_data, qnn_dir, _read_json
    from qnn.infer import QNN
    from tetmesh.scene import Scene, load
    scene = scene if isinstance(scene, Scene) else load(scene)
    out = Path(out)
    scene = evaluation_scene(scene, out)
    d = out / scene.name
    html_path, json_path = d / "report.html", d / "report.json"
    key = _inputs_key(scene, out)
    old = _read_json(json_path)
    if not force and old and old.get("key") == key and html_path.exists():
        print(f"[report] {scene.name}: reused ({html_path})")
        return (html_path, True) if with_status else html_path

    t0 = time.perf_counter()
    if model is None:
        from tetmesh.build import scene_model
        model = scene_model(scene, out, verbose=False)
    pics = d / "report"
    pics.mkdir(parents=True, exist_ok=True)
    qman = _read_json(qnn_dir(scene.name, out) / "manifest.json")
    sman = _read_json(d / "springs.json")
    if not qman or not sman:
        raise FileNotFoundError(f"{d}: run the qnn and springs stages first (python3 -m pipelines demo)")
    qnn = QNN.load(qnn_dir(scene.name, out) / "qnn.pt")
    params = load_springs(d / "springs.npz")
    test = motion_data(d / "dynamics.h5", scene.dynamics.test_motion)
    train = motion_data(d / "dynamics.h5", scene.dynamics.train_motion)
    ev, ev_train = motion_errors(model, qnn, params, test), motion_errors(model, qnn, params, train)
    err = {k: float(v.mean()) for k, v in ev.per_frame_mm.items()}
    cost = frame_costs(model, qnn, params, test.theta)
    sim_s = ev.sim_s_per_frame
    from qnn.train import pose_split
    from qnn.config import TrainConfig
    tcfg = TrainConfig.from_dict(dict(qnn.train_config.to_dict()))
    P = int(_read_json(qnn_dir(scene.name, out) / "manifest.json")["poses"])
    test_idx = pose_split(P, tcfg.fractions, tcfg.seed).test
    rows = stability_cases(model, qnn, d / "quasistatic.h5", test_idx)
    sc = scope(model, out, sim_s)

    # pictures
    from springs.plots import error_curves_png, param_heatmap_png
    up, front = _up_front(model)
    N = len(ev.t)
    frames = sorted({int(i) for i in np.linspace(N // 5, N - 1, PICTURE_FRAMES)})
    files = {}
    files["pareto"] = pareto_png(pics / "pareto.png", {
        "skinning": (cost["skinning_ms"], err["skinning"]),
        "skinning + QNN": (cost["qnn_ms"], err["qnn"]),
        "skinning + QNN + springs": (cost["qnn_springs_ms"], err["springs"]),
        "full simulation (backward Euler)": (1000.0 * sim_s, 0.0)}).name
    labels = {"skinning": "skinning", "qnn": "skinning + QNN", "springs": "skinning + QNN + springs"}
    files["errors_test"] = error_curves_png(
        pics / "errors_test.png", ev.t, {labels[k]: v for k, v in ev.per_frame_mm.items()},
        title=f"test motion '{ev.motion}' (unseen): per-frame error", ylabel="mean vertex error [mm]").name
    files["errors_train"] = error_curves_png(
        pics / "errors_train.png", ev_train.t, {labels[k]: v for k, v in ev_train.per_frame_mm.items()},
        title=f"train motion '{ev_train.motion}' (springs fitted here)", ylabel="mean vertex error [mm]").name
    files["error_pictures"] = error_pictures_png(pics / "error_pictures.png", model, ev, frames).name
    n = model.mesh.n_surface
    V, F = model.mesh.X[:n], np.asarray(model.mesh.F)
    for name, vals, title, div in (
            ("ks", np.log10(params.ks), "log10 ks [1/s²]", False),
            ("kd", np.log10(np.maximum(params.kd, 1e-12)), "log10 kd [1/s]", False),
            ("disc", np.sign(params.discriminant) * np.log10(1 + np.abs(params.discriminant)),
             "kd² − 4ks (sign · log10(1+|·|)): < 0 underdamped", True)):
        files[f"heat_{name}"] = param_heatmap_png(pics / f"heat_{name}.png", V, F, vals, title, up=up,
                                                  front=front, diverging=div).name
    for k in qman["models"]:
        p = qnn_dir(scene.name, out) / f"loss_{k}.png"
        if p.exists():
            shutil.copyfile(p, pics / f"qnn_loss_{k}.png")
            files[f"qnn_loss_{k}"] = f"qnn_loss_{k}.png"
    charts = stage_charts(out, pics)

    gain = springs_gain(err["springs"], err["qnn"])
    result = {
        "key": key, "scene": scene.name, "tets": int(model.mesh.n_tets), "nodes": int(model.mesh.n_nodes),
        "surface_vertices": int(n), "train_motion": scene.dynamics.train_motion,
        "test_motion": scene.dynamics.test_motion, "test_frames": int(N), "fps": float(test.fps),
        "lbs_err_mm": err["skinning"], "qnn_err_mm": err["qnn"], "springs_err_mm": err["springs"],
        "springs_gain": gain, "springs_gain_goal": 0.3,
        "train_lbs_err_mm": float(ev_train.per_frame_mm["skinning"].mean()),
        "train_qnn_err_mm": float(ev_train.per_frame_mm["qnn"].mean()),
        "train_springs_err_mm": float(ev_train.per_frame_mm["springs"].mean()),
        "max_frame_err_mm": {k: float(v.max()) for k, v in ev.per_frame_mm.items()},
        "runtime_ms_per_frame": cost["qnn_springs_ms"], "cost_ms_per_frame": cost,
        "sim_s_per_frame": sim_s, "speedup_vs_sim": 1000.0 * sim_s / cost["qnn_springs_ms"],
        "qnn": {"kind": qman["kind"], "models": qman["models"], "split": qman["split"]},
        "springs": {k: sman[k] for k in sman if k != "key"},
        "springs_params": {f"{name}_p{q}": float(np.percentile(v, q)) for name, v in
                           (("ks", params.ks), ("kd", params.kd), ("disc", params.discriminant))
                           for q in (5, 50, 95)} | {"underdamped_fraction": float(np.mean(params.discriminant < 0))},
        "stability": [r.__dict__ for r in rows], "scope": sc, "stage_charts": charts, "files": files,
        "picture_frames": frames, "seconds": time.perf_counter() - t0,
    }
    json_path.write_text(json.dumps(result, indent=1, default=_json_default))
    html_path.write_text(_html(result))
    print(f"[report] {scene.name}: lbs {err['skinning']:.3f} mm, qnn {err['qnn']:.3f} mm, springs "
          f"{err['springs']:.3f} mm (gain {gain:.2f}); {cost['qnn_springs_ms']:.3g} ms/frame vs "
          f"{sim_s:.3g} s/frame simulated -> {html_path}")
    return (html_path, False) if with_status else html_path


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        v = o.item()
        return v if not isinstance(v, float) or math.isfinite(v) else None
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _html(r: dict) -> str:
    e = html.escape
    f = r["files"]
    img = (lambda name, w=900: f'<img src="report/{e(name)}" style="max-width:{w}px;width:100%">')
    c = r["cost_ms_per_frame"]
    rows = "".join(
        f"<tr><td>{e(m)}</td><td>{ms:.4g} ms</td><td>{mm:.4g} mm</td></tr>"
        for m, ms, mm in (("skinning", c["skinning_ms"], r["lbs_err_mm"]),
                          ("skinning + QNN", c["qnn_ms"], r["qnn_err_mm"]),
                          ("skinning + QNN + springs", c["qnn_springs_ms"], r["springs_err_mm"]),
                          ("full simulation (backward Euler)", 1000 * r["sim_s_per_frame"], 0.0)))
    stab = "".join(
        f"<tr><td>{e(s['case'])}</td><td>{e(s['standard'])}</td><td>{e(s['standard_outcome'])}</td>"
        f"<td>{'fails' if s['standard_failed'] else 'ok here'}</td><td>{e(s['ours'])}</td>"
        f"<td>{e(s['ours_outcome'])}</td><td>{'ok' if s['ours_succeeded'] else 'FAILS'}</td></tr>"
        for s in r["stability"])
    sc = r["scope"]
    charts = "".join(f"<h3>{e(ch['title'])}</h3>" + (img(ch["file"], 700) if ch["file"] else "")
                     + f"<p><small>{e(ch['note'])}</small></p>" for ch in r["stage_charts"])
    qm = r["qnn"]["models"]
    qrows = "".join(f"<tr><td>{e(k)}{' (used)' if k == r['qnn']['kind'] else ''}</td><td>{v['val_mm']:.4g}</td>"
                    f"<td>{v['test_mm']:.4g}</td><td>{v['lbs_test_mm']:.4g}</td><td>{v['seconds']:.0f}</td></tr>"
                    for k, v in qm.items())
    qimgs = "".join(img(f[k], 450) for k in f if k.startswith("qnn_loss_"))
    gain_ok = "meets" if r["springs_gain"] >= r["springs_gain_goal"] else "misses"
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>fleshforge report: {e(r['scene'])}</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto}} table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:3px 6px;font-size:13px}}</style></head><body>
<h1>fleshforge: scene '{e(r['scene'])}'</h1>
<p>{r['tets']} tets, {r['nodes']} nodes, {r['surface_vertices']} surface vertices. Springs fitted on
'{e(r['train_motion'])}'; everything below is measured on the test motion '{e(r['test_motion'])}'
({r['test_frames']} frames at {r['fps']:g} fps), unseen in training. All numbers: <a href="report.json">report.json</a>.</p>
<h2>Error against cost per frame</h2>{img(f['pareto'], 700)}
<table><tr><th>method</th><th>cost / frame</th><th>mean error</th></tr>{rows}</table>
<p>springs gain 1 − springs/QNN = <b>{r['springs_gain']:.3f}</b> ({gain_ok} the goal {r['springs_gain_goal']});
runtime (QNN + springs) {r['runtime_ms_per_frame']:.3g} ms/frame vs {r['sim_s_per_frame']:.3g} s/frame simulated
(×{r['speedup_vs_sim']:.3g}).</p>
<h2>Per-frame error</h2>{img(f['errors_test'])}{img(f['errors_train'])}
<h2>The character coloured by error (test motion)</h2>{img(f['error_pictures'], 1000)}
<h2>Fitted springs</h2>{img(f['heat_ks'], 700)}{img(f['heat_kd'], 700)}{img(f['heat_disc'], 700)}
<h2>Stability: where methods fail</h2>
<table><tr><th>case</th><th>standard</th><th>outcome</th><th></th><th>ours</th><th>outcome</th><th></th></tr>{stab}</table>
<h2>What the scene modelled</h2>
<table><tr><td>character</td><td>{e(sc['character'])}</td></tr>
<tr><td>region bones</td><td>{e(', '.join(sc['region_bones']) or 'whole character')}</td></tr>
<tr><td>tets / nodes / surface</td><td>{sc['tets']} / {sc['nodes']} / {sc['surface_vertices']}</td></tr>
<tr><td>kinematic nodes</td><td>{sc['kinematic_nodes']}</td></tr>
<tr><td>contact regions</td><td>{e(json.dumps(sc['contact_pairs'])) if sc['contact_pairs'] else 'none'}</td></tr>
<tr><td>sampled joints</td><td>{e(', '.join(sc.get('sampled_joints', ())) or 'every joint')}</td></tr>
<tr><td>left out</td><td>{'<br>'.join(e(x) for x in sc.get('left_out', ())) or 'nothing'}</td></tr>
<tr><td>whole body at the same resolution</td><td>{sc['whole_body_tets']} tets ({e(sc['whole_body_tets_how'])}),
× {sc['tet_ratio']:.3g} the region; simulated ≈ {sc['whole_body_sim_s_per_frame_estimate']:.3g} s/frame (linear in tets, estimate)</td></tr></table>
<h2>Stage charts</h2>
<h3>QNN models (this scene)</h3><table><tr><th>kind</th><th>val mm</th><th>test mm</th><th>skinning test mm</th><th>train s</th></tr>{qrows}</table>{qimgs}
{charts}
</body></html>
"""
