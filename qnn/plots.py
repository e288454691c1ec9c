"""Charts of the quasistatic network: error against time per pose."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Method:
    """One point of the chart: ``ms`` per pose, mean and p95 vertex error (mm)."""
    name: str
    ms: float
    mean_mm: float
    p95_mm: float | None = None


def error_vs_time_png(methods: list, path, title: str = "quasistatic shape: error vs time per pose") -> Path:
    """Log-time scatter of the methods (mean error dot, p95 whisker), saved to ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, m in enumerate(methods):
        c = colours[i % len(colours)]
        if m.p95_mm is not None:
            ax.vlines(m.ms, m.mean_mm, m.p95_mm, colors=c, alpha=0.5, lw=2)
        ax.plot(m.ms, m.mean_mm, "o", ms=9, color=c, label=f"{m.name}: {m.mean_mm:.2f} mm, {m.ms:.3g} ms")
    ax.set_xscale("log")
    ax.set_xlabel("time per pose (ms, log)")
    ax.set_ylabel("vertex error vs quasistatic solve (mm)\ndot = mean, bar = up to p95")
    top = max([m.p95_mm or m.mean_mm for m in methods] + [1e-3])
    ax.set_ylim(-0.04 * top, 1.08 * top)
    ms = np.array([m.ms for m in methods])
    ax.set_xlim(ms.min() / 3, ms.max() * 3)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
