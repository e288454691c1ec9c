"""The main job: a scene end to end, reusing whatever is up to date."""
from __future__ import annotations

import time
from pathlib import Path

from tetmesh.scene import Scene, load


def demo(scene: str | Scene, out: Path = Path("out"), workers: int = 2, scheduler: str | None = None) -> dict:
    """Run every stage of ``scene`` in order; returns what each stage said."""
    from tetmesh.build import scene_model
    scene = scene if isinstance(scene, Scene) else load(scene)
    t0 = time.perf_counter()
    said = {}
    model = scene_model(scene, out)
    said["model"] = f"{model.mesh.n_tets} tets"
    print(f"[demo] {scene.name}: done in {time.perf_counter() - t0:.1f} s; outputs in {Path(out) / scene.name}/")
    return said
