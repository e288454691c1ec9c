"""Atomic writers: unique temporary names, the umask's mode, the directory lock."""
import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from tetmesh.io import LockedError, atomic_savez, atomic_write_text, locked, temporary


def test_temporary_names_are_unique_and_files_take_the_umask_mode(tmp_path):
    (fa, a), (fb, b) = temporary(tmp_path / "x.h5"), temporary(tmp_path / "x.h5")
    os.close(fa), os.close(fb)
    assert a != b and a.parent == b.parent == tmp_path
    old = os.umask(0o027)
    try:
        p = atomic_write_text(tmp_path / "t.txt", "hi")
        q = atomic_savez(tmp_path / "a.npz", a=np.arange(3))
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o640 and stat.S_IMODE(q.stat().st_mode) == 0o640


def test_a_held_directory_names_its_holder(tmp_path):
    with locked(tmp_path, "fleshforge dataset"):
        with pytest.raises(LockedError, match=rf"in use by another run \(pid {os.getpid()}, host .*"
                                              r"command fleshforge dataset"):
            with locked(tmp_path):
                pass
    with locked(tmp_path):          # released on exit
        pass


def test_the_lock_dies_with_its_holder(tmp_path):
    code = ("import os, sys; from tetmesh.io import locked\n"
            "with locked(sys.argv[1]): os.kill(os.getpid(), 9)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=dict(os.environ, PYTHONPATH=os.getcwd()))
    assert r.returncode == -9
    with locked(tmp_path):          # a kill -9 leaves no stale lock
        pass
