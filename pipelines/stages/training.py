"""The scene's training poses, with the skinned-interpenetration filter and its kept draws."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from pipelines import keyframes, manifest, motion, motion_check, poses, walkcycle
from pipelines.store import atomic_savez


def pose_filter(scene, model, depths=None):
    """The ``accept`` test of ``poses.training_poses`` for a scene: skinned interpenetration
    at most ``[poses] max_skin_penetration`` (None when the scene sets none or has no contact).
    ``depths``: optional ``(m, b, 3) -> (m,)`` computing ``model_physics.skin_penetration``
    elsewhere (the stage's workers); the same numbers, pose by pose."""
    limit = scene.poses.max_skin_penetration
    if not limit or not len(getattr(model, "contact_faces", ())):
        return None
    from pipelines.model_physics import skin_penetration

    def accept(th):
        return (skin_penetration(model, th) if depths is None else depths(th)) <= limit
    return accept


def training_thetas(scene, model, d: Path, random: int | None = None, depths=None) -> np.ndarray:
    """(P, b, 3) the scene's training poses (``poses.training_poses`` with ``pose_filter``;
    ``random`` overrides the count of random draws, ``[poses] random``; ``depths`` as ``pose_filter``'s;
    with it, the frames of ``[poses] motions`` get the skinned-contact separation of the
    dynamics' motions, ``motion_check.separated``, and a frame it cannot separate is left out).

    With a pose filter the accepted draws are kept in ``d/poses.npz`` under a key of what
    decides them (the poses and contact tables, the mesh, the filter's and the pose sources' code), so a re-run
    does not skin and test the draws again."""
    if random is not None:
        scene = replace(scene, poses=replace(scene.poses, random=int(random)))
    accept = pose_filter(scene, model, depths)
    if accept is None:
        return poses.training_poses(scene, model.skeleton)
    key = manifest.sample_key(manifest.inputs_digest({"poses": scene.digest("poses", "contact")}), model.key,
                              np.zeros(0), manifest.code_version("quasistatic"),
                              "training_thetas|" + "|".join(manifest.source_digest(Path(m.__file__))
                                                       for m in (poses, keyframes, walkcycle, motion,
                                                                 motion_check)))
    path = Path(d) / "poses.npz"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return z["theta"]
        except (OSError, ValueError, KeyError, EOFError):
            pass                                  # unreadable: recompute and overwrite
    thetas = poses.training_poses(scene, model.skeleton, accept=accept,
                                  adjust=lambda m: motion_check.separated(model, scene, m, refuse=False,
                                                                           depths=depths)[0])
    Path(d).mkdir(parents=True, exist_ok=True)
    atomic_savez(path, theta=thetas, key=np.array(key))
    return thetas
