"""A test motion you can watch: the variants side by side, coloured by error.

``player_html`` takes arrays and returns a self-contained HTML fragment (a
``<div>`` with a WebGL2 canvas and an inline script; no network, no library)
that plays every variant in its own viewport, the same camera for all, each
vertex coloured by its error against the ground truth; drag to turn, a slider
to scrub. ``write_player`` writes it as a whole page. The page is data +
the Jinja2 template ``templates/player.html.j2``.

Positions travel as int16 normalised to the motion's bounding box (the
picture's precision, 1/65534 of its size) and errors as uint8 of ``max_mm``.
"""
from __future__ import annotations

import base64
import uuid
from pathlib import Path

import numpy as np

LABELS = {"ground_truth": "ground truth (FEM)", "skinning": "skinning", "qnn": "skinning + QNN",
          "qnn_springs": "skinning + QNN + springs"}
RAMP_CSS = "rgb(59,77,191), rgb(115,204,140), rgb(250,217,64), rgb(204,26,26)"   # the shader's ramp


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def player_data(F, fps: float, positions: dict, errors_mm: dict | None = None, max_mm: float | None = None,
                up=(0.0, 0.0, 1.0), front=(0.0, -1.0, 0.0)) -> dict:
    """The JSON the player script reads (see ``player_html`` for the arguments)."""
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"F must be (k, 3) triangles, got {F.shape}")
    X = {k: np.asarray(v, np.float64) for k, v in positions.items()}
    shapes = {v.shape for v in X.values()}
    if not X or len(shapes) != 1 or len(next(iter(shapes))) != 3 or next(iter(shapes))[2] != 3:
        raise ValueError(f"positions must be name -> (N, n, 3), all one shape; got "
                         f"{ {k: v.shape for k, v in X.items()} }")
    N, n, _ = next(iter(shapes))
    if F.size and (F.min() < 0 or F.max() >= n):
        raise ValueError(f"F indexes vertices outside the {n} of positions")
    errors_mm = {k: np.asarray(v, np.float64) for k, v in (errors_mm or {}).items()}
    for k, e in errors_mm.items():
        if e.shape != (N, n):
            raise ValueError(f"errors_mm[{k!r}] must be (N, n) = ({N}, {n}), got {e.shape}")
    allx = np.concatenate([v.reshape(-1, 3) for v in X.values()])
    if not np.all(np.isfinite(allx)):
        raise ValueError("positions have NaN/inf; the player needs finite positions")
    lo, hi = allx.min(0), allx.max(0)
    center, half = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 1e-9)
    ref = X.get("ground_truth", next(iter(X.values())))
    if max_mm is None:
        nz = [np.percentile(e, 99) for k, e in errors_mm.items() if np.any(e > 0)]
        max_mm = float(max(nz)) if nz else 1.0
    views = []
    for k, v in X.items():
        q = np.round((v - center) / half * 32767.0).clip(-32767, 32767).astype(np.int16)
        view = {"name": k, "label": LABELS.get(k, k), "points": _b64(q), "errors": None}
        e = errors_mm.get(k)
        if e is not None and np.any(e > 0):
            view["errors"] = _b64(np.round(np.clip(e / max_mm, 0, 1) * 255).astype(np.uint8))
            view["frame_mm"] = [round(float(x), 4) for x in e.mean(axis=1)]
            view["mean_mm"] = float(e.mean())
        views.append(view)
    rest = ref.reshape(-1, 3)
    radius = 0.55 * float(np.linalg.norm(rest.max(0) - rest.min(0)))
    return {"n_vertices": int(n), "n_frames": int(N), "fps": float(fps), "faces": _b64(F.astype(np.uint32)),
            "views": views, "center": center.tolist(), "half": half.tolist(),
            "radius": radius,
            "up": list(map(float, up)), "front": list(map(float, front)), "max_mm": float(max_mm),
            "start_frame": 0}


def player_html(F, fps: float, positions: dict, errors_mm: dict | None = None, max_mm: float | None = None,
                title: str = "", page: bool = False, width: int = 1200, height: int = 420,
                up=(0.0, 0.0, 1.0), front=(0.0, -1.0, 0.0)) -> str:
    """A self-contained player of a motion, as an HTML fragment (or a whole page).

    Parameters
    ----------
    F : (k, 3) int triangles shared by every variant.
    fps : frames per second of the samples.
    positions : name -> (N, n, 3) float positions in metres, one viewport each,
        left to right in dict order (e.g. ground_truth, skinning, qnn, qnn_springs).
    errors_mm : name -> (N, n) per-vertex error; a variant without one is drawn grey.
    max_mm : error at the top of the colour ramp (default: 99th percentile).
    up, front : (3,) the character's up and facing directions (the camera looks at its front).
    page : a whole ``<!DOCTYPE html>`` page instead of a fragment.
    """
    import jinja2
    data = player_data(F, fps, positions, errors_mm, max_mm, up, front)
    data["id"] = "ffp-" + uuid.uuid4().hex[:8]
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(Path(__file__).with_name("templates")),
                             autoescape=jinja2.select_autoescape(["html", "j2"]))
    return env.get_template("player.html.j2").render(
        data=data, id=data["id"], views=data["views"], n_frames=data["n_frames"], max_mm=data["max_mm"],
        title=title, page=page, width=int(width), height=int(height), ramp_css=RAMP_CSS)


def write_player(path, F, fps: float, positions: dict, errors_mm: dict | None = None, **kw) -> Path:
    """Write ``player_html(..., page=True)`` to ``path`` (an offline page)."""
    from tetmesh.io import atomic_write_text
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, player_html(F, fps, positions, errors_mm, page=True, **kw))
