"""The report's own figures: functions of data that return a matplotlib figure."""
from __future__ import annotations

import numpy as np


def up_front(model):
    """The up and facing directions of the scene's character (anny: z up, facing −y)."""
    return np.array([0.0, 0.0, 1.0]), np.array([0.0, -1.0, 0.0])


def error_pictures(F: np.ndarray, up: np.ndarray, ev, frames):
    """Fig. 1-2 style: rows = test-motion frames, columns = ground truth + each method coloured by error.

    F : (k, 3) surface faces; up : (3,) the character's up; ev : ``evaluate.MotionErrors``;
    frames : frame indices -> matplotlib Figure.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    from tetmesh.render import draw_surface, view_basis
    F = np.asarray(F)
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
    return fig


def pareto(points: dict):
    """Error (mm) against cost per frame (ms, log) for each method: points name -> (ms, mm)
    -> matplotlib Figure."""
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
    return fig


def save(fig, path, dpi: int):
    """Write the figure as PNG and close it; returns the path."""
    import matplotlib.pyplot as plt
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
