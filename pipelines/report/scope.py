"""What the scene modelled and left out, and the whole-body cost estimate."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .evaluate import surface_volume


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
