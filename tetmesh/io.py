"""Atomic file writes: a file appears whole or not at all (also after a crash or ``kill -9``).

Lives in the foundation package so that both the model builder (``tetmesh.build``) and the
pipeline's sample store (``pipelines.store``) use the one implementation: a temporary file
in the target's directory, flushed and fsynced, then ``os.replace``d, then the directory
fsynced so the rename itself survives a power loss.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, mode: str, write) -> Path:
    """Write ``path`` through ``write(file)`` (file opened with ``mode``) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def atomic_savez(path: Path, compressed: bool = False, **arrays) -> Path:
    """Write ``arrays`` to ``path`` (.npz, zip-deflated when ``compressed``) atomically."""
    save = np.savez_compressed if compressed else np.savez
    return atomic_write(path, "wb", lambda f: save(f, **arrays))


def atomic_write_text(path: Path, text: str) -> Path:
    """Write text atomically."""
    return atomic_write(path, "w", lambda f: f.write(text))
