"""Charts for the spring layer (matplotlib, Agg backend, PNG files).

- ``error_vs_cost_png``: error against cost per frame (closed form vs integrators).
- ``stability_png``: trajectories and errors where explicit methods diverge.
- ``error_curves_png``: per-frame error curves (paper Fig. 3).
- ``param_heatmap_png``: a per-vertex value on the surface, front and back (paper Fig. 7).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.colors import Normalize, TwoSlopeNorm  # noqa: E402

_FLOOR = 1e-17  # errors at or below rounding are drawn here on log axes


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def error_vs_cost_png(path, series: dict, title: str = "Spring update: error vs cost per frame"
                      ) -> Path:
    """Log-log error against cost per frame, one line per method.

    Parameters
    ----------
    path : output PNG path (parents created).
    series : dict name -> (cost_ms (k,), error (k,), labels (k,) or None)
        cost in milliseconds per frame, error e.g. max position error [m];
        labels annotate points (e.g. the step h).
    """
    fig, ax = plt.subplots(figsize=(7.5, 5))
    for name, entry in series.items():
        cost, err = np.asarray(entry[0], float), np.asarray(entry[1], float)
        labels = entry[2] if len(entry) > 2 else None
        shown = np.where(np.isfinite(err), np.maximum(err, _FLOOR), np.nan)
        style = dict(marker="*", markersize=14, linestyle="none") if cost.size == 1 \
            else dict(marker="o", markersize=4)
        ax.loglog(cost, shown, label=name, **style)
        if labels is not None:
            for c, e, lab in zip(cost, shown, labels):
                if np.isfinite(e):
                    ax.annotate(str(lab), (c, e), fontsize=6, alpha=0.7,
                                textcoords="offset points", xytext=(3, 3))
    ax.set_xlabel("cost per frame [ms]")
    ax.set_ylabel("max position error vs exact [m]")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def stability_png(path, times, reference, curves: dict, title: str = "Large step: stability"
                  ) -> Path:
    """Two panels: one coordinate over time (clipped to the reference range) and
    the error against the exact solution on a log axis.

    Parameters
    ----------
    times : (N,) float; reference : (N,) float exact trajectory (one coordinate).
    curves : dict name -> (N,) float trajectories of the same coordinate.
    """
    times = np.asarray(times, float)
    ref = np.asarray(reference, float)
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5))
    ax0.plot(times, ref, "k-", lw=2.5, label="closed form (exact)")
    for name, y in curves.items():
        y = np.asarray(y, float)
        ax0.plot(times, y, marker=".", label=name)
        err = np.abs(y - ref)
        ax1.semilogy(times, np.where(np.isfinite(err), np.maximum(err, _FLOOR), np.nan),
                     marker=".", label=name)
    span = ref.max() - ref.min()
    ax0.set_ylim(ref.min() - 1.5 * span - 1e-9, ref.max() + 1.5 * span + 1e-9)
    ax0.set_xlabel("time [s]")
    ax0.set_ylabel("position [m] (clipped)")
    ax0.legend(fontsize=8)
    ax0.set_title(title)
    ax1.set_xlabel("time [s]")
    ax1.set_ylabel("|error| vs closed form [m]")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=8)
    return _save(fig, path)


def error_curves_png(path, times, curves: dict, title: str = "Per-frame error vs dynamics",
                     ylabel: str = "mean vertex error [m]") -> Path:
    """Per-frame error curves, e.g. skinning / QNN / QNN+springs vs ground truth.

    Parameters
    ----------
    times : (N,) float; curves : dict name -> (N,) float.
    """
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, y in curves.items():
        ax.plot(np.asarray(times, float), np.asarray(y, float), label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _view_polygons(V, F, right, up, depth):
    """Visible faces projected orthographically, painter-sorted far to near."""
    P = np.stack([V @ right, V @ up], axis=1)
    tri = P[F]                                   # (k, 3, 2)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    facing = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] > 0.0   # outward faces toward viewer
    z = (V @ depth)[F].mean(1)
    keep = np.flatnonzero(facing)
    keep = keep[np.argsort(z[keep])]
    return tri[keep], keep


def param_heatmap_png(path, V, F, values, title: str, up=(0.0, 1.0, 0.0),
                      front=(0.0, 0.0, 1.0), diverging: bool | None = None,
                      cmap: str | None = None) -> Path:
    """A per-vertex quantity on a surface mesh, front and back orthographic views.

    Parameters
    ----------
    V : (n, 3) float vertex positions; F : (k, 3) int outward-oriented triangles.
    values : (n,) float per-vertex value (e.g. ks, kd or kd² − 4ks); NaN marks vertices the
        quantity does not exist on (drawn light grey), at least one must be finite.
    title : str
    up : (3,) float, the model's up direction (the anny body: (0, 0, 1)).
    front : (3,) float, the direction the model faces, toward the viewer of the
        front view (the anny body: (0, −1, 0)); the back view looks from −front.
    diverging : centre the colour map at 0 (default: when values change sign).
    """
    V = np.asarray(V, float)
    F = np.asarray(F, np.int64)
    values = np.asarray(values, float)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"V must be (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or F.size == 0 or F.min() < 0 or F.max() >= len(V):
        raise ValueError(f"F must be (k, 3) indices into V's {len(V)} vertices")
    if values.shape != (len(V),) or np.isinf(values).any() or not np.isfinite(values).any():
        raise ValueError(f"values must be (n,) = ({len(V)},), finite or NaN (not shown), got {values.shape}")
    shown = np.isfinite(values)
    values_all, values = values, values[shown]
    up = np.asarray(up, float) / np.linalg.norm(up)
    depth = np.asarray(front, float)
    depth = depth - (depth @ up) * up            # toward the viewer in the front view
    if np.linalg.norm(depth) < 1e-12:
        raise ValueError("front must not be parallel to up; pass the direction the model faces")
    depth /= np.linalg.norm(depth)
    right = np.cross(up, depth)
    if diverging is None:
        diverging = values.min() < 0.0 < values.max()
    if diverging:
        lim = max(abs(values.min()), abs(values.max()), 1e-300)
        norm = TwoSlopeNorm(vcenter=0.0, vmin=-lim, vmax=lim)
        cmap = cmap or "RdBu_r"
    else:
        norm = Normalize(values.min(), values.max() if values.max() > values.min()
                         else values.min() + 1.0)
        cmap = cmap or "viridis"
    cm = plt.get_cmap(cmap)
    face_val = values_all[F].mean(1)
    fig, axs = plt.subplots(1, 2, figsize=(9, 7))
    for ax, sign, name in ((axs[0], 1.0, "front"), (axs[1], -1.0, "back")):
        polys, keep = _view_polygons(V, F, sign * right, up, sign * depth)
        colours = cm(norm(np.nan_to_num(face_val[keep])))
        colours[~np.isfinite(face_val[keep])] = (0.85, 0.85, 0.85, 1.0)   # where the quantity does not exist
        # edges in the face colour hide anti-aliasing seams between triangles
        ax.add_collection(PolyCollection(polys, facecolors=colours, edgecolors=colours,
                                         linewidths=0.3))
        P = np.stack([V @ (sign * right), V @ up], axis=1)
        ax.set_xlim(P[:, 0].min(), P[:, 0].max())
        ax.set_ylim(P[:, 1].min(), P[:, 1].max())
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.axis("off")
    fig.suptitle(title)
    fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cm), ax=axs, shrink=0.7)
    return _save(fig, path)
