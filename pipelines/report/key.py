"""The report's cache key: the one function to switch to the shared content-key builder."""
from __future__ import annotations

import hashlib
from pathlib import Path

from .charts import charts_found

REPORT_VERSION = "fleshforge-report/1"
PACKAGE = Path(__file__).resolve().parent


def inputs_key(scene, out: Path) -> str:
    """24 hex digits over the report's inputs: datasets, QNN and springs keys, the test motion,
    the stage charts and stability rows found, and this package's code."""
    from pipelines.learn import _read_json, _scene_hash, qnn_dir
    d = Path(out) / scene.name
    q = _read_json(qnn_dir(scene.name, out) / "manifest.json") or {}
    s = _read_json(d / "springs.json") or {}
    code = hashlib.sha256(b"".join(p.read_bytes() for p in sorted(PACKAGE.glob("*.py")) + sorted(PACKAGE.glob("*.j2"))))
    h = hashlib.sha256()
    for part in (REPORT_VERSION, _scene_hash(d / "quasistatic.h5"), _scene_hash(d / "dynamics.h5"),
                 q.get("key", ""), s.get("key", ""), scene.dynamics.test_motion, charts_found(out),
                 code.hexdigest()):
        h.update(str(part).encode())
        h.update(b"\0")
    return h.hexdigest()[:24]
