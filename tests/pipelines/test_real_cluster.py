"""The stages on a real cluster: ``dask scheduler`` and ``dask worker`` processes on loopback,
started here. Runs on it write the files a local run writes; a worker that cannot run the
tasks (no package, another version), a scheduler without workers and workers that all leave
are errors that name the fix, never a silent wait or an empty file."""
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import pipeline_fakes as fakes
from pipelines import cluster, stages
from test_resume import FAKE, SCENE, assert_same_file, reference  # noqa: F401 - the fixture
from tetmesh.scene import parse

# a declared dependency (dask[distributed]): missing, the tests fail, naming the fix
assert importlib.util.find_spec("distributed.cli.dask_worker") is not None, \
    "dask's command line (distributed) is not installed: run `make install`"

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
FAST = dict(FAKE, sleep=0)
# a Python without fleshforge: its imports fail as on a machine where it is not installed
NO_PACKAGE = """
import sys
class NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in {"pipelines", "tetmesh", "fem", "qnn", "springs", "pipeline_fakes"}:
            raise ModuleNotFoundError(f"No module named {name!r}")
sys.meta_path.insert(0, NotInstalled())
from distributed.cli.dask_worker import main
main()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _client(address: str):
    from distributed import Client
    return Client(address, timeout="60s")


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """The address of a ``dask scheduler`` on a free loopback port."""
    port = _free_port()
    log = open(tmp_path_factory.mktemp("scheduler") / "log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
                             str(port), "--no-dashboard"], start_new_session=True, stdout=log, stderr=log)
    try:
        with _client(f"tcp://127.0.0.1:{port}"):        # waits until it answers
            pass
        yield f"tcp://127.0.0.1:{port}"
    finally:
        _kill(proc)
        log.close()


@pytest.fixture
def workers(scheduler, tmp_path):
    """``start(n, pythonpath=..., python_code=..., threads=1)`` starts ``n`` workers in a directory of their
    own (not the test's) and waits until they joined; all are killed, and gone from the
    scheduler, when the test ends."""
    procs = []
    cwd = tmp_path / "workers-cwd"
    cwd.mkdir()

    def start(n: int, pythonpath: str = os.pathsep.join([str(REPO), str(HERE)]), python_code: str | None = None,
              threads: int = 1):
        env = dict(os.environ, PYTHONPATH=pythonpath)     # as by hand: no thread pins (the tasks pin)
        cmd = ([sys.executable, "-c", python_code, "--no-nanny"] if python_code else
               [sys.executable, "-m", "dask", "worker"])
        for _ in range(n):
            procs.append(subprocess.Popen(cmd + [scheduler, "--nthreads", str(threads), "--host", "127.0.0.1",
                                                 "--no-dashboard"], cwd=cwd, env=env, start_new_session=True,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        with _client(scheduler) as c:
            c.wait_for_workers(n, timeout=60)
        return procs[-n:]

    start.cwd = cwd
    yield start
    for p in procs:
        _kill(p)
    with _client(scheduler) as c:
        t0 = time.time()
        while c.nthreads() and time.time() - t0 < 30:
            time.sleep(0.05)


def _out(root: Path, fake: dict) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "fake.json").write_text(__import__("json").dumps(fake))
    return root


def test_stages_on_a_scheduler_write_the_files_of_a_local_run(tmp_path, monkeypatch, scheduler, workers,
                                                              reference):  # noqa: F811
    workers(2)
    with _client(scheduler) as c:           # the workers import this tree, not another install
        files = set(c.run(lambda: __import__("pipelines").__file__).values())
    assert files == {str(REPO / "pipelines" / "__init__.py")}
    sc = parse(SCENE)
    monkeypatch.chdir(tmp_path)
    _out(tmp_path / "out", FAST)
    q = stages.dataset(sc, Path("out"), scheduler=scheduler, physics=fakes.PHYSICS, progress=False)
    d = stages.dynamics(sc, Path("out"), scheduler=scheduler, physics=fakes.PHYSICS, progress=False,
                        segment_frames=10)
    assert q.complete and q.computed == 24 and d.complete and d.computed == 6
    assert q.path == tmp_path / "out" / "fakebar" / "quasistatic.h5"
    assert not list(workers.cwd.rglob("*.npz"))       # nothing under the workers' own directory
    assert_same_file(q.path, reference)
    local = stages.dynamics(sc, _out(tmp_path / "local", FAST), workers=0, physics=fakes.PHYSICS,
                            progress=False, segment_frames=10)
    assert_same_file(d.path, local.path)


def _other_version(tmp_path: Path) -> str:
    """A PYTHONPATH whose ``pipelines`` is this one with a changed task module."""
    root = tmp_path / "v2"
    shutil.copytree(REPO / "pipelines", root / "pipelines", ignore=shutil.ignore_patterns("__pycache__"))
    (root / "fem").symlink_to(REPO / "fem")
    with open(root / "pipelines" / "tasks.py", "a") as f:
        f.write("\nCHANGED = True\n")
    return os.pathsep.join([str(root), str(HERE)])


@pytest.mark.parametrize("worker,message", [
    pytest.param("no_package", r"cannot import fleshforge \(ModuleNotFoundError.*install it on every worker",
                 id="no_package"),
    pytest.param("other_version", r"runs fleshforge code \w+ from .*v2/pipelines, this client \w+ .*install "
                                  r"this version", id="other_version"),
    pytest.param("two_threads", r"runs 2 threads; start workers with --nthreads 1", id="two_threads"),
])
def test_a_worker_that_cannot_run_the_tasks_is_named_before_any_is_sent(tmp_path, workers, scheduler,
                                                                        worker, message):
    if worker == "no_package":
        workers(1, python_code=NO_PACKAGE)
    elif worker == "two_threads":
        workers(1, threads=2)
    else:
        workers(1, pythonpath=_other_version(tmp_path))
    out = _out(tmp_path / "out", FAST)
    with pytest.raises(cluster.ClusterError, match=message):
        stages.dataset(parse(SCENE), out, scheduler=scheduler, physics=fakes.PHYSICS, progress=False)
    assert not (out / "fakebar" / "quasistatic").exists()        # no task was sent
    assert not list(out.glob(".fleshforge-probe-*"))


def test_a_scheduler_without_workers_is_an_error(tmp_path, monkeypatch, scheduler):
    monkeypatch.setattr(cluster, "WORKER_WAIT", 1)
    with pytest.raises(cluster.ClusterError, match=r"no worker joined within 1 s; start workers \(`dask worker"):
        stages.dataset(parse(SCENE), _out(tmp_path, FAST), scheduler=scheduler, physics=fakes.PHYSICS,
                       progress=False)


def test_workers_that_all_leave_stop_the_run_and_a_rerun_resumes(tmp_path, monkeypatch, scheduler, workers):
    monkeypatch.setattr(cluster, "NO_WORKER_TIMEOUT", 2)
    monkeypatch.setattr(cluster, "POLL", 0.2)
    sc = parse(SCENE)
    clean = stages.dynamics(sc, _out(tmp_path / "clean", {}), workers=0, physics=fakes.PHYSICS, progress=False,
                            segment_frames=10)
    procs = workers(2)
    out = _out(tmp_path / "out", {"sleep": 0.3})                  # per segment
    segs = out / "fakebar" / "dynamics" / "samples"

    def kill_after_first_segment():
        t0 = time.time()
        while not (segs.exists() and list(segs.glob("*.npz"))) and time.time() - t0 < 60:
            time.sleep(0.01)
        for p in procs:
            _kill(p)

    killer = threading.Thread(target=kill_after_first_segment)
    killer.start()
    try:
        with pytest.raises(cluster.ClusterError, match=r"no Dask worker left on tcp://127.0.0.1:\d+ for 2 s.*"
                                                       r"rerun to resume"):
            stages.dynamics(sc, out, scheduler=scheduler, physics=fakes.PHYSICS, progress=False,
                            segment_frames=10)
    finally:
        killer.join()
    stored = len(list(segs.glob("*.npz")))
    assert 1 <= stored < 6 and not (out / "fakebar" / "dynamics.h5").exists()
    (out / "fake.json").write_text("{}")
    again = stages.dynamics(sc, out, workers=0, physics=fakes.PHYSICS, progress=False, segment_frames=10)
    assert again.complete and (again.computed, again.reused) == (6 - stored, stored)
    assert_same_file(again.path, clean.path)
