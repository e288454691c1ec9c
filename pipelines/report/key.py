"""The report's cache key, built by the one content-key builder (``pipelines.manifest``)."""
from __future__ import annotations

import hashlib
from pathlib import Path

from pipelines import manifest

from .charts import charts_found

REPORT_VERSION = "fleshforge-report/3"
PACKAGE = Path(__file__).resolve().parent


def inputs_key(scene, out: Path) -> str:
    """24 hex digits over the report's inputs: datasets, QNN and springs keys, the test motion,
    the stage charts and stability rows found, this package's code (as ASTs) and its template."""
    from pipelines.learn import qnn_dir
    d = Path(out) / scene.name
    q = manifest.read_json(qnn_dir(scene.name, out) / "manifest.json") or {}
    s = manifest.read_json(d / "springs.json") or {}
    code = [manifest.source_digest(p) for p in sorted(PACKAGE.glob("*.py"))]
    code.append(manifest.source_digest(Path(__file__).parents[1] / "player.py"))
    template = [hashlib.sha256(p.read_bytes()).hexdigest()[:16] for p in sorted(PACKAGE.glob("*.j2"))
                + sorted((PACKAGE.parent / "templates").glob("*.j2"))]
    return manifest.key(REPORT_VERSION, manifest.scene_hash(d / "quasistatic.h5"), manifest.scene_hash(d / "dynamics.h5"),
                        q.get("key", ""), s.get("key", ""), scene.dynamics.test_motion, charts_found(out, scene.name),
                        code, template)
