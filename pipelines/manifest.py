"""The one content-key builder: the same key always means the same numbers.

Every stage, ``learn`` and ``report`` build their keys here:

- ``sample_key`` — one quasistatic sample or dynamics segment: the scene tables
  that enter its physics (``physics_inputs``), the mesh key (``tetmesh.build.scene_key``:
  character, region, mesh, pins, contact tables and the build code; tetmesh sits
  below pipelines and keeps that one hash of its own), the pose bytes, the stage's
  ``code_version`` and ``extra``: for a quasistatic pose the solver names and the keys
  of the solved poses its start is predicted from (``pipelines.warmstart``), for a
  dynamics segment every frame up to its end;
- ``content_hash`` — a published file: its schema, its samples' keys and the code
  that assembles it;
- ``key`` — anything else (learn, report): a hash of JSON-able parts.

Each stage also keeps the inputs of its last run (``write_inputs``), so a rerun can
say *what* changed ("material.youngs: 30000.0 -> 40000.0", ``changes``).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from tetmesh import code

ROOT = Path(__file__).resolve().parent.parent

# Bump when a stage's output changes meaning without its source changing.
STAGE_VERSION = {"quasistatic": "1", "dynamics": "1"}
# Bumped when what the learn stages (pipelines.learn) compute changes: invalidates every QNN/springs cache.
LEARN_VERSION = "fleshforge-learn/1"

# Source trees whose text decides what a sample is (the mesh key covers tetmesh/): the solver
# and the fem objects it composes,
# the worker task (starts, frames) and the wave plan and predictor (which start a pose gets)
_CODE = {
    "quasistatic": ("pipelines/samples.py", "pipelines/model_physics.py", "pipelines/tasks.py",
                    "pipelines/warmstart.py", "fem"),
    "dynamics": ("pipelines/samples.py", "pipelines/model_physics.py", "pipelines/tasks.py", "fem"),
}

PHYSICS_TABLES = {
    "quasistatic": ("material", "pins", "contact"),
    "dynamics": ("material", "pins", "contact", "dynamics"),
}


def code_version(stage: str, root: Path = ROOT) -> str:
    """Hash of the stage version and the code (AST, without docstrings and comments) of the
    source files that compute its samples.

    Parameters
    ----------
    stage : "quasistatic" or "dynamics".
    root : repository root holding the listed sources.
    """
    if stage not in _CODE:
        raise ValueError(f"unknown stage {stage!r}; use one of {sorted(_CODE)}")
    h = hashlib.sha256(f"{stage}:{STAGE_VERSION[stage]}".encode())
    for rel in _CODE[stage]:
        p = root / rel
        files = sorted(p.rglob("*.py")) if p.is_dir() else [p] if p.exists() else []
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(code.code_text(f.read_text()).encode())
    return h.hexdigest()[:16]


def source_digest(path: Path) -> str:
    """Hash of one module's code (its AST, as ``code_version`` reads it)."""
    return code.source_digest(path)


def physics_inputs(scene, stage: str) -> dict:
    """The scene tables (as plain dicts) that enter one stage's physics."""
    d = scene.to_dict()
    return {t: d[t] for t in PHYSICS_TABLES[stage]}


def inputs_digest(inputs: dict) -> str:
    """Stable hash of a JSON-able dict."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, default=str).encode()).hexdigest()[:16]


def sample_key(inputs_hash: str, mesh_key: str, theta: np.ndarray, code: str, extra: str = "") -> str:
    """Content key of one sample.

    Parameters
    ----------
    inputs_hash : ``inputs_digest(physics_inputs(scene, stage))``.
    mesh_key : the scene model's key.
    theta : (b, 3) or (F, b, 3) float64 pose(s) the sample depends on.
    code : ``code_version(stage)``.
    extra : anything else that decides the result (e.g. solver settings).
    """
    t = np.ascontiguousarray(theta, dtype=np.float64)
    h = hashlib.sha256()
    for part in (inputs_hash, mesh_key, code, extra, str(t.shape)):
        h.update(part.encode())
        h.update(b"\0")
    h.update(t.tobytes())
    return h.hexdigest()[:24]


def sample_keys(inputs_hash: str, mesh_key: str, thetas: np.ndarray, code: str, extra: str = "") -> list[str]:
    """``sample_key`` of every pose of ``thetas (P, b, 3)``."""
    return [sample_key(inputs_hash, mesh_key, t, code, extra) for t in np.asarray(thetas, np.float64)]


def key(*parts) -> str:
    """Hash of JSON-able ``parts`` (in order): the key of a learn or report output."""
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


def content_hash(schema: str, keys: list[str], *modules: Path) -> str:
    """Key of a published file: its ``schema``, its samples' ``keys`` (in file order) and the
    code of the ``modules`` that assemble it (a changed assembler rewrites the file from the
    stored samples without recomputing any)."""
    h = hashlib.sha256(schema.encode())
    for m in modules:
        h.update(source_digest(Path(m)).encode())
    for k in keys:
        h.update(k.encode())
    return h.hexdigest()[:24]


def inputs_path(d: Path, stage: str) -> Path:
    """``d/<stage>.inputs.json``: the inputs of the stage's last complete run."""
    return Path(d) / f"{stage}.inputs.json"


def read_json(p: Path) -> dict | None:
    """The JSON manifest at ``p`` (inputs, QNN, springs), or None when missing or unreadable."""
    try:
        return json.loads(Path(p).read_text())
    except (OSError, ValueError):
        return None



def write_json(p: Path, d: dict) -> None:
    """Write a learn manifest atomically (numpy scalars as floats)."""
    from tetmesh.io import atomic_write_text
    atomic_write_text(p, json.dumps(d, indent=1, sort_keys=True, default=float))


def write_inputs(p: Path, inputs: dict) -> None:
    """Write an inputs manifest atomically."""
    from tetmesh.io import atomic_write_text
    atomic_write_text(p, json.dumps(inputs, indent=1, sort_keys=True, default=str))


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def changes(old: dict | None, new: dict) -> list[str]:
    """Human-readable differences between two input manifests.

    >>> changes({"material": {"youngs": 1.0}}, {"material": {"youngs": 2.0}})
    ['material.youngs: 1.0 -> 2.0']
    """
    if old is None:
        return []
    norm = lambda d: json.loads(json.dumps(d, sort_keys=True, default=str))  # tuples == lists
    a, b = _flat(norm(old)), _flat(norm(new))
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k, "<unset>") != b.get(k, "<unset>"):
            va, vb = a.get(k, "<unset>"), b.get(k, "<unset>")
            if isinstance(va, list) or isinstance(vb, list):
                out.append(f"{k} changed")
            else:
                out.append(f"{k}: {va} -> {vb}")
    return out


def scene_hash(path: Path) -> str:
    """The ``scene_hash`` attribute of a published ``quasistatic.h5`` / ``dynamics.h5``: the key
    the learn stages and the report build on; errors say which stage to (re)run."""
    from pipelines.store import h5_attr
    if not Path(path).exists():
        raise FileNotFoundError(f"{path} does not exist: run the stage that writes it first "
                                f"(python3 -m pipelines dataset/dynamics --scene ...)")
    h = h5_attr(path, "scene_hash")
    if h is None:
        raise ValueError(f"{path} has no scene_hash attribute; regenerate it with the pipeline")
    h = str(h.decode() if isinstance(h, bytes) else h)
    if h.startswith("incomplete:"):
        raise ValueError(f"{path} is incomplete ({h[:24]}...): rerun its stage to finish it")
    return h
