"""Backward-Euler (and BDF2) dynamics with self-contact on a scene's motion: cost and accuracy of
the solver's settings, plus the stability chart.

    python3 bench/dynamics.py [--scene arm] [--motion NAME] [--start K] [--frames N]
                              [--model-out DIR] [--out DIR] [--settings] [--quick]
                              [--whole-surface] [--json]

Motion: the scene's dynamics motion (default its train motion: the CMU jumping jacks on
``arm``) as the dynamics stage builds it (``pipelines.poses.motion`` +
``pipelines.motion_check.checked_motion``), simulated by the stage's own segment simulator
(``pipelines.samples.simulate_segment``). Frames 0..K-1 are a lead-in simulated once with the
'fast' preset; from that state both presets run frames K..K+N-1, interleaved frame by frame
in this one process (so machine load hits both alike), with 'fast' by BDF2 beside them (the
``_bdf2`` keys), and a reference runs the same frames at 4x the sub-steps and the presets'
Newton tolerance 1e-5, once by backward Euler (every error is against it) and once by BDF2 (how
far the two references are apart, ``reference_gap_mm``, says how far 4x is from converged).
Tighter tolerances: where the arm meets
the torso the solve can end beside a near-saddle of the contact step (the exact Hessian there
is indefinite, projected Newton slides slowly along the soft direction and stops as a
round-off stall), while the tolerance moves the trajectory
far less than the sub-steps do (``--settings`` charts both). Without the scene model (``--quick``, or no
built model in ``--model-out``) a procedural bar swung at its free end stands in, labelled
``"fallback": "procedural bar"`` in the JSON.

``--settings`` also sweeps the exposed settings (Newton tolerance; the sub-step rule; the
integrator) over the same frames and draws cost against error (``OUT/fem/dynamics_settings.png``).
``--stability`` draws ``OUT/fem/stability_dynamics.png``: energy of symplectic Euler below / above
its step limit (w h = 1.9 / 2.1) and of backward Euler at w h = 2.1 and 20 on a small bar.

Everything runs on one thread, as a Dask worker runs a segment.
JSON keys: frame_s (median s per frame, 'fast'), frame_s_before (the same for 'main', the
solver before issue 17), speedup, max_penetration (deepest vertex inside the other part over
the window / mean edge), ref_err_mm (mean surface-vertex distance to the reference over the
window's frames), newton_iters_median, ee_pairs (most edge-edge pairs in contact at a frame),
contact ("named pairs", or "whole surface" with ``--whole-surface``), frame_s_bdf2 / ref_err_mm_bdf2 /
newton_iters_median_bdf2 / max_penetration_bdf2 ('fast' by BDF2), plus details (``_before`` twins, per-frame lists,
fast_vs_main_mm, the reference's cost, load averages).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipelines.cluster import pin_threads  # noqa: E402

# one thread for BLAS, MKL and numba as on a Dask worker, set before numba is first imported:
# numba reads NUMBA_NUM_THREADS again at each compile and refuses a change once its pool runs
pin_threads()

import numpy as np  # noqa: E402

from fem.contact import ContactSettings, ContactSurface, SelfContact, barrier_stiffness
from fem.dynamics import DynamicsSettings, backward_euler, highest_frequency, lumped_mass, simulate, symplectic_euler
from fem.dynamics.simulate import PRESETS
from fem.materials import InvertibleNeoHookean
from fem.newton import NewtonSettings
from fem.potentials import Elastic
from fem.problem import box_mesh, grid_bar
from pipelines.model_physics import REST_GAP_DHATS

ROOT = Path(__file__).resolve().parent.parent
REF_SUBSTEPS, REF_TOL = 4, 1e-5
DHAT_EDGES = (0.03, 0.1)          # the barrier activation distances swept, in mean edges


class ArmCase:
    """The scene model driven by its dynamics motion, one frame at a time by the stage's code."""

    def __init__(self, scene: str, model_out: Path, motion: str | None, whole_surface: bool = False):
        from pipelines import poses
        from pipelines.model_physics import model_physics
        from pipelines.motion_check import checked_motion
        from pipelines.stages.dynamics import dynamics_motions
        from tetmesh.build import scene_model
        from tetmesh.scene import load
        sc = load(scene)
        self.model = scene_model(sc, Path(model_out), verbose=False)
        if whole_surface:       # the same mesh; its physics with every surface pair in contact
            sc = replace(sc, contact=replace(sc.contact, whole_surface=True))
            self.model = replace(self.model, scene=sc)
        self.contact_mode = "whole surface" if whole_surface else "named pairs"
        dyn = sc.dynamics
        self.name = motion or dynamics_motions(sc)[0]
        m = poses.motion(self.name, self.model.skeleton, fps=dyn.fps, seconds=dyn.seconds, joints=sc.poses.joints)
        m, corr = checked_motion(self.model, sc, m)
        self.theta, self.root = m.theta, np.asarray(m.root_translation, np.float64)
        self.fps, self.substeps = float(dyn.fps), int(dyn.substeps)
        self.mean_edge = model_physics(self.model).mean_edge
        self.n_surface = self.model.mesh.n_surface
        self.tets, self.nodes = int(len(self.model.mesh.T)), int(self.model.mesh.n_nodes)
        self.motion = (f"{self.name} (retargeted, motion-checked"
                       + (f"; skin contact separated on frames {corr.frames[0]}-{corr.frames[-1]}" if corr else "") + ")")
        self.fallback = None
        self.frames = len(self.theta)
        self._dhat_models = {}

    def lead_in(self, start: int) -> dict:
        """State after frames 0..start-1 (frame 0 quasistatic at rest), by the 'fast' preset."""
        from pipelines.samples import simulate_segment
        _, st, state = simulate_segment(self.model, self.theta[:start], self.fps, None, self.root[:start], "fast")
        if not all(st["converged"]):
            raise RuntimeError(f"lead-in did not converge: {st.get('message')}")
        return state

    def _with_dhat(self, dhat_edges: float | None):
        """The model, or the same mesh with ``[contact] dhat`` = dhat_edges mean edges."""
        if dhat_edges is None:
            return self.model
        if dhat_edges not in self._dhat_models:
            sc = self.model.scene
            sc = replace(sc, contact=replace(sc.contact, dhat=dhat_edges * self.mean_edge))
            self._dhat_models[dhat_edges] = replace(self.model, scene=sc)
        return self._dhat_models[dhat_edges]

    def step(self, state: dict, f: int, preset: str, substeps: int | None = None, dhat_edges=None, **overrides):
        """Frame f from ``state`` (the frame before): (state after, FrameRecord dict);
        ``dhat_edges``: the barrier's activation distance in mean edges (default the scene's)."""
        from pipelines.samples import simulate_segment
        lead = dict(state, lead_theta=self.theta[max(f - 2, 0):f], lead_root=self.root[max(f - 2, 0):f])
        X, st, new = simulate_segment(self._with_dhat(dhat_edges), self.theta[f:f + 1], self.fps, lead,
                                      self.root[f:f + 1], preset, substeps or None, **overrides)
        if not st["converged"][0]:
            raise RuntimeError(f"{preset} frame {f} did not converge: {st.get('message')}")
        return new, dict(seconds=st["seconds"][0], iterations=st["iterations"][0], substeps=st["substeps"][0],
                         penetration=st["max_penetration"][0], ee_pairs=st["contact_ee_pairs"][0],
                         x=X[0, :self.n_surface])


class BarCase:
    """Procedural fallback: a 0.4 m bar of 8 x 2 x 2 boxes, left end fixed, right end swung
    +-0.4 rad about y, its far half able to touch its near half."""

    def __init__(self, frames: int = 13, fps: float = 30.0, whole_surface: bool = False):
        bar = box_mesh((8, 2, 2), (0.4, 0.05, 0.05), x_fastest=True)
        X, T, F = bar.X, bar.T, bar.F
        left, right = np.flatnonzero(X[:, 0] < 1e-9), np.flatnonzero(X[:, 0] > 0.4 - 1e-9)
        self.kin = np.r_[left, right]
        ang = 0.4 * np.sin(2 * np.pi * np.arange(frames) / (frames - 1))
        XS = np.repeat(X[None], frames, axis=0)
        for f, a in enumerate(ang):
            c, s = np.cos(a), np.sin(a)
            XS[f, right] = (X[right] - [0.4, 0.025, 0.025]) @ np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]).T + [0.4, 0.025, 0.025]
        self.XS = XS
        from tetmesh.mesh import TetMesh
        self.mean_edge = TetMesh(X, T, F, 0).mean_edge_length()
        E = 3e4
        self.psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(E, 0.45))
        self.mass = lumped_mass(X, T, 1000.0)
        cen = X[F].mean(1)[:, 0]
        dhat = 0.01 * self.mean_edge
        surf = (ContactSurface(F, None, rest=X, rest_gap=REST_GAP_DHATS * dhat) if whole_surface
                else ContactSurface(F, ((np.flatnonzero(cen < 0.15), np.flatnonzero(cen > 0.25)),)))
        self.contact_mode = "whole surface" if whole_surface else "named pairs"
        self._surface, self._E, self._contacts = surf, E, {}
        self.contact = self._contact(dhat)
        self.fps, self.substeps, self.frames = fps, 1, frames
        self.n_surface, self.tets, self.nodes = len(X), int(len(T)), int(len(X))
        self.name, self.motion, self.fallback = "bar swing", "procedural bar: right end swung +-0.4 rad", "procedural bar"

    def lead_in(self, start: int) -> dict:
        state = {"x": self.XS[0].copy(), "v": np.zeros_like(self.XS[0])}
        for f in range(1, start):
            state, _ = self.step(state, f, "fast")
        return state

    def _contact(self, dhat: float):
        """The bar's SelfContact at activation distance ``dhat`` (m), built once per distance."""
        if dhat not in self._contacts:
            E, h = self._E, self.mean_edge
            self._contacts[dhat] = SelfContact(self._surface, ContactSettings(
                dhat, barrier_stiffness(E * h ** 2, dhat), E * h, 3.0 * h))
        return self._contacts[dhat]

    def step(self, state: dict, f: int, preset: str, substeps: int | None = None, dhat_edges=None, **overrides):
        sub = int(substeps or self.substeps)
        contact = self.contact if dhat_edges is None else self._contact(dhat_edges * self.mean_edge)
        settings = DynamicsSettings.preset(preset, 1.0 / (self.fps * sub), **overrides)
        x, v = state["x"], state["v"]
        a = np.linspace(0.0, 1.0, sub + 1)[:, None, None]
        frames = (1 - a) * x[self.kin][None] + a * self.XS[f, self.kin][None]
        guided = settings.predictor == "guided"
        guide = (1 - a) * self.XS[f - 1][None] + a * self.XS[f][None] if guided else None
        v0 = (self.XS[f - 1] - self.XS[f - 2]) * self.fps if guided and f >= 2 else None
        t0 = time.perf_counter()
        tr = simulate(self.psi, self.mass, x, self.kin, frames, settings, contact, v0=v,
                      mean_edge=self.mean_edge, guess_frames=guide, guess_v0=v0, previous=state.get("previous"))
        st = tr.stats[1:]
        return ({"x": tr.positions[-1], "v": tr.velocities[-1], "previous": tr.previous},
                dict(seconds=time.perf_counter() - t0, iterations=sum(s.newton_iterations for s in st),
                     substeps=sum(s.substeps for s in st), penetration=st[-1].max_penetration,
                     ee_pairs=st[-1].contact_ee_pairs, x=tr.positions[-1]))


def run_window(case, state0: dict, frames, runs: dict, strict: bool = True) -> dict:
    """Each named run (preset, substeps, overrides) over ``frames`` from ``state0``, interleaved
    frame by frame (the order alternating) so that machine load falls on all of them alike.
    Returns name -> per-frame lists (seconds, iterations, substeps, penetration, x) and
    "failed" (the message of the frame that did not converge, which ends that run; raised
    when ``strict``)."""
    states = {k: state0 for k in runs}
    out = {k: {"seconds": [], "iterations": [], "substeps": [], "penetration": [], "ee_pairs": [], "x": [],
               "failed": ""} for k in runs}
    names = list(runs)
    for i, f in enumerate(frames):
        for k in (names if i % 2 == 0 else names[::-1]):
            if out[k]["failed"]:
                continue
            preset, sub, ov = runs[k]
            try:
                states[k], rec = case.step(states[k], f, preset, sub, **ov)
            except RuntimeError as e:
                if strict:
                    raise
                out[k]["failed"] = str(e)[:300]
                continue
            for key, val in rec.items():
                out[k][key].append(val)
        print(f"  frame {f}: " + ", ".join(f"{k} {out[k]['seconds'][-1]:.2f} s / {out[k]['iterations'][-1]} it"
                                          if not out[k]["failed"] else f"{k} failed" for k in names),
              file=sys.stderr, flush=True)
    return out


def mean_error_mm(run: dict, ref: dict) -> float:
    """Mean over frames and surface vertices of |x - x_ref|, millimetres."""
    return float(1e3 * np.mean([np.linalg.norm(a - b, axis=1).mean() for a, b in zip(run["x"], ref["x"])]))


def reference_run(fps_substeps: int, tol: float = REF_TOL, integrator: str = "backward_euler") -> tuple:
    newton = replace(PRESETS["fast"][0], tol=tol, max_iters=80)
    return ("fast", REF_SUBSTEPS * fps_substeps, {"newton": newton, "integrator": integrator})


def summary(case, res: dict, ref: dict, ref_seconds: float, start: int, frames: int) -> dict:
    fast, main, bdf2 = res["fast"], res["main"], res["bdf2"]

    def stats(r):
        return dict(frame_s=float(np.median(r["seconds"])), newton_iters_median=float(np.median(r["iterations"])),
                    max_penetration=float(max(r["penetration"]) / case.mean_edge),
                    ref_err_mm=mean_error_mm(r, ref))
    a, b, c = stats(fast), stats(main), stats(bdf2)
    return dict(frame_s=a["frame_s"], frame_s_before=b["frame_s"], speedup=b["frame_s"] / a["frame_s"],
                max_penetration=a["max_penetration"], ref_err_mm=a["ref_err_mm"],
                ee_pairs=int(max(fast["ee_pairs"], default=0)), ee_pairs_before=int(max(main["ee_pairs"], default=0)),
                contact=case.contact_mode,
                newton_iters_median=a["newton_iters_median"],
                newton_iters_median_before=b["newton_iters_median"], max_penetration_before=b["max_penetration"],
                ref_err_mm_before=b["ref_err_mm"], fast_vs_main_mm=mean_error_mm(fast, main),
                **{k + "_bdf2": c[k] for k in ("frame_s", "ref_err_mm", "newton_iters_median", "max_penetration")},
                window={"start": start, "frames": frames}, scene_motion=case.motion, tets=case.tets,
                nodes=case.nodes, mean_edge_m=case.mean_edge, fallback=case.fallback,
                reference={"substeps_per_frame": REF_SUBSTEPS * case.substeps, "newton_tol": REF_TOL,
                           "integrator": "backward_euler", "frame_s": ref_seconds},
                per_frame={k: {q: [float(v) for v in r[q]] for q in ("seconds", "iterations", "substeps")}
                           for k, r in res.items()})


# --- settings sweep (issue 17 item 4) ----------------------------------------

def settings_runs(substeps: int) -> dict:
    """The exposed settings: Newton tolerance (with the default sub-step rule), the sub-step
    rule (fixed counts, or split when the kinematic motion passes 2 mean edges a step) and the
    contact barrier's activation distance d_hat (``[contact] dhat``, default 1 % of the mean
    edge: a wider barrier sees a contact coming sooner, so fewer CCD-truncated Newton steps,
    and holds the surfaces up to d_hat apart); the integrator (``[dynamics] integrator``: BDF2,
    second order, against backward Euler, every other row)."""
    base = PRESETS["fast"][0]
    runs = {f"tol {t:g}": ("fast", None, {"newton": replace(base, tol=t)}) for t in (1e-3, 1e-4, 1e-5, 1e-7)}
    runs["1 step, no split"] = ("fast", substeps, {"motion_fraction": 1e9})
    runs["2 steps"] = ("fast", 2 * substeps, {})
    runs["4 steps, tol 1e-3"] = ("fast", 4 * substeps, {"newton": replace(base, tol=1e-3)})
    runs["BDF2"] = ("fast", None, {"integrator": "bdf2"})
    runs["BDF2, 2 steps"] = ("fast", 2 * substeps, {"integrator": "bdf2"})
    for k in DHAT_EDGES:
        runs[f"d_hat {100 * k:g} % edge"] = ("fast", None, {"dhat_edges": k})
    return runs


def settings_sweep(case, state0, frames, ref, path: Path) -> list:
    res = run_window(case, state0, frames, settings_runs(case.substeps), strict=False)
    rows = [dict(setting=k, frame_s=float(np.median(r["seconds"])), ref_err_mm=mean_error_mm(r, ref),
                 newton_iters_median=float(np.median(r["iterations"])), frames=len(r["seconds"]),
                 max_penetration=float(max(r["penetration"]) / case.mean_edge), failed=r["failed"])
            for k, r in res.items() if r["seconds"]]
    settings_chart(rows, path, case)
    return rows


def settings_chart(rows, path: Path, case):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    floor = 1e-4          # errors below this (the reference's own discretisation) are drawn on it
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    n_tol, dh_costs, top = 0, [], max(r["frame_s"] for r in rows)
    for r in rows:
        tol, dh, bdf = (r["setting"].startswith(p) for p in ("tol", "d_hat", "BDF2"))
        e = max(r["ref_err_mm"], floor)
        ax.plot(e, r["frame_s"], "o" if tol else "^" if dh else "D" if bdf else "s",
                color="C0" if tol else "C2" if dh else "C4" if bdf else "C3")
        label = (r["setting"] + (f" (< {floor:g} mm)" if r["ref_err_mm"] < floor else "")
                 + (f" (stopped after {r['frames']} frames)" if r["failed"] else ""))
        # the tolerances land on one error: their labels go left, stacked, with leader lines
        if tol:
            ax.annotate(label, (e, r["frame_s"]), fontsize=8, xytext=(0.62, 0.62 - 0.07 * n_tol),
                        textcoords="axes fraction", ha="right",
                        arrowprops=dict(arrowstyle="-", lw=0.5, color="0.5"))
            n_tol += 1
        elif dh:              # may share a point with another: stacked above it then
            near = sum(abs(q - r["frame_s"]) < 0.04 * top for q in dh_costs)
            ax.annotate(label, (e, r["frame_s"]), fontsize=8, xytext=(4, 4 + 10 * near), textcoords="offset points")
            dh_costs.append(r["frame_s"])
        else:
            ax.annotate(label, (e, r["frame_s"]), fontsize=8, xytext=(4, 3), textcoords="offset points")
    ax.set_xscale("log")          # errors span decades; the costs do not
    ax.plot([], [], "o", color="C0", label="Newton tolerance (default sub-step rule)")
    ax.plot([], [], "s", color="C3", label="sub-step rule (tolerance 1e-5 unless named)")
    ax.plot([], [], "^", color="C2", label="contact activation distance d_hat (default 1 % edge)")
    ax.plot([], [], "D", color="C4", label="BDF2 (every other point: backward Euler)")
    ax.set_xlabel(f"mean surface-vertex error vs reference ({REF_SUBSTEPS}x sub-steps, tol {REF_TOL:g}) [mm]")
    ax.set_ylim(0, 1.15 * max(r["frame_s"] for r in rows))
    ax.set_ylabel("cost [s / frame, median, one thread]")
    ax.set_title(f"{case.name}, {case.tets} tets: what each dynamics setting buys", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- stability chart ------------------------------------------------------------

def stability_chart(path: Path) -> dict:
    """Energy histories of symplectic vs backward Euler around the step limit w h = 2."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    X, T = grid_bar(3, 0.1)
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(1e4, 0.3))
    m = lumped_mass(X, T, 1000.0)
    fixed = np.flatnonzero(X[:, 0] == 0)
    w = highest_frequency(psi, m, X, fixed)
    v0 = np.zeros_like(X)
    v0[X[:, 0] > 0.25, 2] = 0.01
    steps = 150

    def energy(Xs, Vs):
        return np.array([0.5 * (np.repeat(m, 3) * vv.ravel() ** 2).sum() + psi.energy(xx.ravel())
                         for xx, vv in zip(Xs, Vs)])

    fig, ax = plt.subplots(figsize=(7, 4.2))
    out = {"omega_max": w}
    for wh, style in ((1.9, "C0-"), (2.1, "C3-")):
        hh = wh / w
        Xs = symplectic_euler(psi, m, X, v0, hh, steps, fixed_nodes=fixed)
        Vs = np.diff(Xs, axis=0, prepend=Xs[:1]) / hh
        Vs[0] = v0
        with np.errstate(all="ignore"):
            e = energy(Xs, Vs)
        ok = np.isfinite(e) & (e < 1e6 * e[0])
        ax.semilogy(np.arange(steps + 1)[ok], e[ok] / e[0], style, label=f"symplectic Euler, ωh = {wh}")
        out[f"symplectic_{wh}_energy_ratio_max"] = float(np.nanmax(np.where(np.isfinite(e), e, np.inf)) / e[0])
    for wh, style in ((2.1, "C2--"), (20.0, "C1--")):
        hh = wh / w
        Xs, Vs = backward_euler(psi, m, X, v0, hh, steps, fixed_nodes=fixed, settings=NewtonSettings(tol=1e-7))
        e = energy(Xs, Vs)
        ax.semilogy(np.arange(steps + 1), e / e[0], style, label=f"backward Euler, ωh = {wh}")
        out[f"backward_{wh}_energy_ratio_max"] = float(e.max() / e[0])
    ax.set_xlabel("step")
    ax.set_ylabel("energy / initial energy")
    ax.set_title("18-tet elastic bar: symplectic Euler blows up past ωh = 2,\nbackward Euler stays bounded (ω: highest eigenfrequency)", fontsize=10)
    ax.set_ylim(1e-8, 1e6)
    ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    out["chart"] = str(path)
    return out


def load_case(a):
    if a.quick:
        return BarCase(whole_surface=a.whole_surface)
    try:
        return ArmCase(a.scene, Path(a.model_out), a.motion, a.whole_surface)
    except (ImportError, FileNotFoundError) as e:
        print(f"scene model unavailable ({e}); falling back to the procedural bar", file=sys.stderr)
        return BarCase(whole_surface=a.whole_surface)


def main(argv=None):
    from pipelines.cluster import one_thread
    with one_thread():          # as a Dask worker runs a segment: one thread for BLAS, MKL, numba
        return _main(argv)


def _main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="arm")
    ap.add_argument("--motion", default=None, help="a dynamics motion of the scene (default: its train motion)")
    ap.add_argument("--start", type=int, default=12, help="first benchmarked frame (after a lead-in)")
    ap.add_argument("--frames", type=int, default=12, help="benchmarked frames")
    ap.add_argument("--model-out", default=str(ROOT / "out"), help="where the built scene model is (read only)")
    ap.add_argument("--out", default=str(ROOT / "out"), help="where the charts go (OUT/fem/...)")
    ap.add_argument("--settings", action="store_true", help="also sweep the settings and draw the chart")
    ap.add_argument("--stability", action="store_true", help="also draw the explicit/implicit stability chart")
    ap.add_argument("--quick", action="store_true", help="the procedural bar, a few frames (tests)")
    ap.add_argument("--whole-surface", action="store_true",
                    help="self-contact of the whole region surface (every vertex-triangle and edge-edge "
                         "pair) instead of the scene's named pairs, on the same mesh")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    case = load_case(a)
    start = min(max(a.start, 2), case.frames - 1) if not a.quick else 3
    n = min(a.frames, case.frames - start) if not a.quick else 3
    frames = range(start, start + n)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    state0 = case.lead_in(start)
    lead_s = time.perf_counter() - t0
    res = run_window(case, state0, frames, {"main": ("main", None, {}), "fast": ("fast", None, {}),
                                            "bdf2": ("fast", None, {"integrator": "bdf2"})})
    t1 = time.perf_counter()
    refs = run_window(case, state0, frames, {"ref": reference_run(case.substeps),
                                             "ref_bdf2": reference_run(case.substeps, integrator="bdf2")})
    ref = refs["ref"]
    out = summary(case, res, ref, float(np.median(ref["seconds"])), start, n)
    out["reference_gap_mm"] = mean_error_mm(refs["ref_bdf2"], ref)
    out.update(lead_in_s=lead_s, reference_wall_s=time.perf_counter() - t1)
    if a.settings:
        chart = Path(a.out) / "fem" / "dynamics_settings.png"
        out["settings"] = settings_sweep(case, state0, frames, ref, chart)
        out["settings_chart"] = str(chart)
    if a.stability:
        out["stability"] = stability_chart(Path(a.out) / "fem" / "stability_dynamics.png")
    out["loadavg_1min"] = [load0, os.getloadavg()[0]]
    rows = [("scene / motion", case.motion if not case.fallback else case.fallback),
            ("window", f"frames {start}-{start + n - 1} ({n}), lead-in {lead_s:.1f} s"),
            ("tets / contact", f"{case.tets} / {case.contact_mode}"),
            ("frame_s (fast, median)", f"{out['frame_s']:.3f}"),
            ("frame_s_before (main, median)", f"{out['frame_s_before']:.3f}"),
            ("speedup", f"{out['speedup']:.2f}  (goal >= 4)"),
            ("newton iters median fast / main", f"{out['newton_iters_median']:.1f} / {out['newton_iters_median_before']:.1f}"),
            ("max_penetration / edge fast / main", f"{out['max_penetration']:.4f} / {out['max_penetration_before']:.4f}"),
            ("edge-edge pairs (most at a frame) fast / main", f"{out['ee_pairs']} / {out['ee_pairs_before']}"),
            ("ref_err_mm fast / main", f"{out['ref_err_mm']:.3f} / {out['ref_err_mm_before']:.3f}"),
            ("fast by BDF2: s/frame, ref_err_mm", f"{out['frame_s_bdf2']:.3f}, {out['ref_err_mm_bdf2']:.3f}"),
            ("fast vs main (mm)", f"{out['fast_vs_main_mm']:.4f}"),
            ("reference s/frame", f"{out['reference']['frame_s']:.2f}"),
            ("reference by BDF2 vs by backward Euler (mm)", f"{out['reference_gap_mm']:.3f}"),
            ("load average (1 min) start / end", f"{load0:.2f} / {out['loadavg_1min'][1]:.2f}")]
    for k, v in rows:
        print(f"{k:36s} {v}")
    if a.settings:
        print(f"\n{'setting':22s} {'s/frame':>8s} {'err mm':>8s} {'iters':>6s} {'pen/edge':>9s}")
        for r in out["settings"]:
            print(f"{r['setting']:22s} {r['frame_s']:8.3f} {r['ref_err_mm']:8.4f} {r['newton_iters_median']:6.1f} "
                  f"{r['max_penetration']:9.4f}" + (f"  stopped after {r['frames']} frames: {r['failed'][:120]}"
                                                    if r["failed"] else ""))
        print(f"settings chart: {out['settings_chart']}")
    if a.json:
        print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
