"""Backward-Euler dynamics with self-contact on a scene, plus the stability chart.

    python3 bench/dynamics.py [--scene arm] [--seconds 1] [--json]

Motion: the scene model (``tetmesh.build.scene_model``) driven by a procedural
keyframed swing of ``upperarm_l`` (rotation about z down to -0.6 rad and back
within the run: at -0.6 rad the skinned armpit interpenetrates) — labelled ``motion`` in the output. When the scene model cannot
be built (no ``tetmesh.build``) the bench falls back to a procedural bar swung
at its free end, labelled ``"fallback": "procedural bar"``.

Also writes ``out/fem/stability_dynamics.png``: energy of symplectic Euler
below / above its step limit (w h = 1.9 / 2.1) and of backward Euler at
w h = 2.1 and 20 on a small elastic bar (w = highest linearised eigenfrequency).

JSON keys: tets, frames, frame_s (median s per frame), newton_iters_mean,
max_penetration (deepest vertex inside the other part over the run / mean edge
length), contact_s (share of the time spent in contact), plus details.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from fem.contact import ContactSettings, ContactSurface, SelfContact, barrier_stiffness
from fem.dynamics import DynamicsSettings, backward_euler, highest_frequency, lumped_mass, simulate, symplectic_euler
from fem.materials import InvertibleNeoHookean
from fem.newton import NewtonSettings
from fem.potentials import Elastic
from fem.problem import box_mesh, grid_bar

ROOT = Path(__file__).resolve().parent.parent


def contact_for(F, pairs, E, h):
    """The contact rule the pipelines use: d_hat = 1 % edge, element force E h^2 at d_hat / 2."""
    dhat = 0.01 * h
    return SelfContact(ContactSurface(F, pairs),
                       ContactSettings(dhat, barrier_stiffness(E * h * h, dhat), E * h, 3.0 * h))


def arm_problem(scene: str, frames: int, fps: float):
    from tetmesh.build import scene_model
    m = scene_model(scene, ROOT / "out", verbose=False)
    names = m.skeleton.names
    t = np.arange(frames) / fps
    period = (frames - 1) / fps
    theta = np.zeros((frames, len(names), 3))
    # the armpit swing on body scenes; any other scene swings its last (distal) bone
    bone = "upperarm_l" if "upperarm_l" in names else names[-1]
    theta[:, names.index(bone), 2] = -0.3 * (1 - np.cos(2 * np.pi * t / period))
    XS = m.skin(theta)
    mat = m.scene.material
    return dict(X=m.mesh.X, T=m.mesh.T, F=m.mesh.F, pairs=m.contact_faces, kinematic=np.flatnonzero(m.kinematic),
                XS=XS, youngs=mat.youngs, poisson=mat.poisson, density=mat.density,
                motion=f"{bone} z-rotation 0 -> -0.6 rad -> 0 (keyframed cosine)", fallback=None)


def bar_problem(frames: int, fps: float):
    """Procedural fallback: a 0.4 m square bar of 8 boxes, left end fixed, right end swung."""
    n = 8
    bar = box_mesh((n, 2, 2), (0.4, 0.05, 0.05), x_fastest=True)
    X, T, F = bar.X, bar.T, bar.F
    left, right = np.flatnonzero(X[:, 0] < 1e-9), np.flatnonzero(X[:, 0] > 0.4 - 1e-9)
    kin = np.r_[left, right]
    t = np.arange(frames) / fps
    ang = 0.4 * np.sin(2 * np.pi * t / ((frames - 1) / fps))
    XS = np.repeat(X[None], frames, axis=0)
    for f, a in enumerate(ang):
        c, s = np.cos(a), np.sin(a)
        p = X[right] - [0.4, 0.025, 0.025]
        XS[f, right] = p @ np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]]).T + [0.4, 0.025, 0.025]
    cen_f = X[F].mean(1)[:, 0]
    pairs = ((np.flatnonzero(cen_f < 0.15), np.flatnonzero(cen_f > 0.25)),)
    return dict(X=X, T=T, F=F, pairs=pairs, kinematic=kin, XS=XS, youngs=3e4, poisson=0.45, density=1000.0,
                motion="procedural bar: right end swung +-0.4 rad", fallback="procedural bar")


def run(problem, fps: float) -> dict:
    X, T = problem["X"], problem["T"]
    from tetmesh.mesh import TetMesh
    mesh = TetMesh(X, T, problem["F"], 0)
    h = mesh.mean_edge_length()
    E = problem["youngs"]
    psi = Elastic(X, T, InvertibleNeoHookean.from_youngs(E, problem["poisson"]))
    mass = lumped_mass(X, T, problem["density"])
    contact = contact_for(problem["F"], problem["pairs"], E, h) if len(problem["pairs"]) else None
    kin = problem["kinematic"]
    XS = problem["XS"]
    skin_pen = max(contact.stats(x.ravel()).max_penetration for x in XS) if contact else 0.0
    settings = DynamicsSettings(dt=1.0 / fps)          # Newton tol 1e-5 (force-scaled residual)
    t0 = time.perf_counter()
    tr = simulate(psi, mass, XS[0], kin, XS[:, kin], settings, contact, mean_edge=h,
                  on_frame=lambda s: print(f"  frame {s.frame}: {s.seconds:.2f} s, {s.newton_iterations} Newton, "
                                           f"{s.substeps} sub-steps, {s.contact_pairs} pairs, "
                                           f"penetration {s.max_penetration / h:.4f} edge", file=sys.stderr, flush=True),
                  guess_frames=XS)
    wall = time.perf_counter() - t0
    st = tr.stats[1:]
    secs = np.array([s.seconds for s in st])
    return dict(tets=int(len(T)), nodes=int(len(X)), frames=len(st), fps=fps,
                frame_s=float(np.median(secs)), frame_s_max=float(secs.max()),
                newton_iters_mean=float(np.mean([s.newton_iterations for s in st])),
                substeps_total=int(sum(s.substeps for s in st)),
                max_penetration=float(max(s.max_penetration for s in tr.stats) / h),
                skinning_max_penetration=float(skin_pen / h),
                contact_pairs_max=int(max(s.contact_pairs for s in st)),
                contact_s=float(sum(s.contact_seconds for s in st) / secs.sum()),
                wall_s=wall, mean_edge_m=h, motion=problem["motion"], fallback=problem["fallback"])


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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="arm")
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--no-chart", action="store_true")
    a = ap.parse_args(argv)
    frames = int(round(a.seconds * a.fps)) + 1
    try:
        problem = arm_problem(a.scene, frames, a.fps)
    except ImportError as e:
        print(f"scene model unavailable ({e}); falling back to the procedural bar")
        problem = bar_problem(frames, a.fps)
    res = run(problem, a.fps)
    if not a.no_chart:
        res["stability"] = stability_chart(ROOT / "out" / "fem" / "stability_dynamics.png")
    rows = [("scene", a.scene if not res["fallback"] else res["fallback"]), ("motion", res["motion"]),
            ("tets", res["tets"]), ("frames", res["frames"]),
            ("frame_s (median)", f"{res['frame_s']:.2f}  (goal <= 5)"),
            ("frame_s max", f"{res['frame_s_max']:.2f}"),
            ("newton_iters_mean", f"{res['newton_iters_mean']:.2f}"),
            ("substeps total", res["substeps_total"]),
            ("max_penetration / edge", f"{res['max_penetration']:.4f}  (goal <= 0.01)"),
            ("skinning max penetration / edge", f"{res['skinning_max_penetration']:.4f}"),
            ("contact pairs max", res["contact_pairs_max"]),
            ("contact_s (share)", f"{res['contact_s']:.3f}")]
    for k, v in rows:
        print(f"{k:34s} {v}")
    if "stability" in res:
        print(f"{'stability chart':34s} {res['stability']['chart']}")
    if a.json:
        print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
