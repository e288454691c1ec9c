"""Atomic file writes: a file appears whole or not at all (also after a crash or ``kill -9``).

Lives in the foundation package so that both the model builder (``tetmesh.build``) and the
pipeline's sample store (``pipelines.store``) use the one implementation: a temporary file
in the target's directory, flushed and fsynced, then ``os.replace``d, then the directory
fsynced so the rename itself survives a power loss. Temporary names are unique (two writers
never share one) and the file gets the mode the umask gives a new file, not ``mkstemp``'s 0600.
``locked`` holds a directory for one writer and names the holder to anyone else.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import tempfile
import time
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


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


def temporary(path: Path) -> tuple[int, Path]:
    """A new uniquely named file beside ``path`` (open fd, name) with the umask's mode."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())
    return fd, Path(tmp)


def publish(tmp: Path, path: Path) -> Path:
    """fsync ``tmp`` and rename it to ``path``, then fsync the directory."""
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(Path(path).parent)
    return Path(path)


def atomic_write(path: Path, mode: str, write) -> Path:
    """Write ``path`` through ``write(file)`` (file opened with ``mode``) atomically."""
    path = Path(path)
    fd, tmp = temporary(path)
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


class LockedError(RuntimeError):
    """Another process holds the directory; the message names it."""


@contextlib.contextmanager
def locked(d: Path, what: str = ""):
    """Hold ``d/.lock`` (an exclusive ``flock``, released by the OS when the holder dies, also
    on ``kill -9``) while the block runs; the file names the holder (pid, host, command, time).

    Raises ``LockedError`` naming the holder when another process has it."""
    import fcntl
    d = Path(d)
    d.mkdir(parents=True, exist_ok=True)
    p = d / ".lock"
    fd = os.open(p, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = json.loads(Path(p).read_text() or "{}")
            except (OSError, ValueError):
                holder = {}
            who = ", ".join(f"{k} {holder[k]}" for k in ("pid", "host", "command", "since") if k in holder)
            raise LockedError(f"{d} is in use by another run ({who or 'holder unknown'}); wait for it to "
                              f"finish, or use another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                 "command": what or " ".join(sys.argv[:3]),
                                 "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}).encode())
        yield p
    finally:
        os.close(fd)            # releases the flock
