"""Dask: a local cluster by default, an existing scheduler when given; no home-made scheduler.

Workers are single-threaded processes with BLAS/OpenMP pinned to one thread:
the parallelism is across tasks (poses, motions), not inside a solve, and
threads inside a worker would compete with the other workers for the cores.

A worker writes the samples it solves itself, so before a stage sends a task
``preflight`` checks every worker: it imports this package at the client's code
version and sees the client's output directory (shared, at the same absolute path).
While tasks run, ``gather`` stops with an error once no worker has been left for
``NO_WORKER_TIMEOUT`` (the stored samples stay; a rerun resumes).
"""
from __future__ import annotations

import contextlib
import logging
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

from pipelines.progress import steps

THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}
# glibc reads these when a worker's process starts (Dask's nanny sets them before it spawns one).
# Dask's default trim threshold (64 KiB) also fixes the mmap threshold at 128 KiB and trims a freed
# array off the heap's top, so the Hessian-sized arrays of every Newton iteration were mapped and
# page-faulted in afresh; below 64 MiB they now stay on the heap, which keeps at most 64 MiB free
HEAP_KEEP = 64 << 20
HEAP_ENV = {"MALLOC_TRIM_THRESHOLD_": str(HEAP_KEEP), "MALLOC_MMAP_THRESHOLD_": str(HEAP_KEEP)}


@dataclass(frozen=True)
class TaskFailure:
    """A task that still raised after its retries."""
    index: int
    error: str


# seconds to wait for an existing scheduler: it answers in milliseconds when it is there
CONNECT_TIMEOUT = 5
# seconds to wait for a scheduler's first worker: workers started beside it join within seconds,
# and a batch system's still queued should be reported, not waited for unseen
WORKER_WAIT = 60
# seconds a run waits with no worker at all before it stops: a nanny restarts a dead worker within
# seconds, a lost node's workers do not come back by themselves
NO_WORKER_TIMEOUT = 60
# seconds between checks that workers are left while tasks run
POLL = 1.0


class ClusterError(RuntimeError):
    """The cluster cannot run a stage's tasks; the message names the fix."""


def scheduler_address(address: str) -> str:
    """``address`` checked as "[tcp://]host:port" (port an integer in 1..65535), with the
    protocol; a malformed one is a ``ValueError`` naming ``--scheduler`` and the form."""
    a = str(address).strip()
    proto, sep, rest = a.rpartition("://")
    proto = proto if sep else "tcp"
    host, colon, port = rest.rpartition(":")
    if proto not in ("tcp", "tls", "ws", "wss") or not colon or not host or not port.isdigit() \
            or not 0 < int(port) < 65536:
        raise ValueError(f"--scheduler {address!r} is not a scheduler address; use tcp://HOST:PORT "
                         f"(e.g. tcp://127.0.0.1:8786)")
    return f"{proto}://{host}:{port}"


@contextlib.contextmanager
def client(workers: int = 2, scheduler: str | None = None, quiet: bool = True):
    """A ``distributed.Client``: on ``scheduler`` if given, else on a fresh local cluster.

    Parameters
    ----------
    workers : number of local worker processes (one thread each).
    scheduler : address of an existing scheduler ("tcp://host:8786"); then
        ``workers`` is ignored and the cluster is not shut down on exit.
    """
    from distributed import Client, LocalCluster
    if scheduler:
        address = scheduler_address(scheduler)
        try:
            c = Client(address, timeout=f"{CONNECT_TIMEOUT}s")
        except (OSError, TimeoutError) as e:
            raise RuntimeError(f"--scheduler {scheduler}: no Dask scheduler answered within {CONNECT_TIMEOUT} s "
                               f"({type(e).__name__}); start one (`dask scheduler`) and its workers, or drop "
                               f"--scheduler to use local workers") from None
        try:
            try:
                c.wait_for_workers(1, timeout=WORKER_WAIT)
            except TimeoutError:
                raise ClusterError(f"--scheduler {address}: no worker joined within {WORKER_WAIT} s; start "
                                   f"workers (`dask worker {address}`; see the README, 'Running on a "
                                   f"cluster')") from None
            yield c
        finally:
            c.close()
        return
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}; pass --workers 1 or more")
    import dask
    spawn = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}), **HEAP_ENV)
    with dask.config.set({"distributed.nanny.pre-spawn-environ": spawn}):   # read by each nanny
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0", env=dict(THREAD_ENV),
                               silence_logs=logging.ERROR if quiet else logging.WARNING)
    c = Client(cluster)
    try:
        yield c
    finally:
        c.close()
        cluster.close()


@contextlib.contextmanager
def one_thread():
    """Run the block as a worker runs a task: numba's parallel kernels and BLAS on one thread,
    so a serial run (``--workers 0``) sums in the same order and gives the same bits."""
    import numba
    from threadpoolctl import threadpool_limits
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        numba.set_num_threads(before)


def single_threaded(fn: Callable, *args):
    """``fn(*args)`` inside ``one_thread``: what a stage submits, so that a task sums in the same
    order on a worker started by hand (``dask worker``, without ``THREAD_ENV``) as on ours."""
    with one_thread():
        return fn(*args)


def pin_threads() -> None:
    """Pin BLAS pools to one thread in this process (for workers not started by ``client``)."""
    for k, v in THREAD_ENV.items():
        os.environ.setdefault(k, v)


def preflight(c, out: Path, stage: str) -> None:
    """Check that every worker of ``c`` can run ``stage``'s tasks for the output root ``out``
    (absolute): it imports this package, at this client's code version, and sees and can write
    this client's ``out`` (not a same-named directory of its own). Raises ``ClusterError``
    naming the first worker's problem and the fix."""
    import pipelines
    from pipelines import manifest
    out = Path(out)
    threaded = sorted((w, n) for w, n in c.nthreads().items() if n != 1)
    if threaded:
        w, n = threaded[0]
        raise ClusterError(f"worker {w} runs {n} threads; start workers with --nthreads 1 (and more of "
                           f"them, --nworkers): a task's BLAS pool is per process, so threads would change "
                           f"its sums")
    token = uuid.uuid4().hex
    marker = out / f".fleshforge-probe-{token}"
    marker.write_text(token)
    try:
        answers = c.run(_worker_probe(), str(out), marker.name, token, stage, on_error="return")
    finally:
        marker.unlink(missing_ok=True)
    if not answers:
        raise ClusterError("the cluster has no worker left; start workers and rerun")
    mine = (manifest.code_version(stage), str(Path(pipelines.__file__).parent))
    problems = [(w, p) for w, a in sorted(answers.items()) if (p := worker_problem(a, out, mine))]
    if problems:
        w, p = problems[0]
        more = f" ({len(problems) - 1} more worker(s) too)" if len(problems) > 1 else ""
        raise ClusterError(f"worker {w} {p}{more}")


def worker_problem(answer, out: Path, mine: tuple[str, str]) -> str | None:
    """What stops a worker from running tasks for ``out``, with the fix, from its probe's
    ``answer`` (a dict, or the exception it raised); None when it can. ``mine`` is this
    client's (code version, package directory)."""
    if isinstance(answer, BaseException):
        return f"failed the cluster check ({type(answer).__name__}: {answer}); see its log"
    if "import_error" in answer:
        return (f"cannot import fleshforge ({answer['import_error']}); install it on every worker "
                f"(`pip install -e .` from a checkout they share) or set PYTHONPATH in the workers' "
                f"environment, then restart them")
    if answer["code"] != mine[0]:
        return (f"runs fleshforge code {answer['code']} from {answer['package']}, this client "
                f"{mine[0]} from {mine[1]}; install this version on every worker and restart them")
    if not answer["shared"]:
        return (f"does not see this client's --out {out}; put --out on a filesystem every worker "
                f"mounts at the same absolute path")
    if answer["writable"] is not True:
        return f"cannot write to --out {out} ({answer['writable']}); let the workers' user write there"
    return None


def _worker_probe():
    """The check ``preflight`` runs on a worker. Built in this function so that it pickles by
    its code, not by name: it must also run on a worker that cannot import this package."""
    def probe(out, marker, token, stage):
        import os
        import socket
        answer = {}
        try:
            import pipelines
            from pipelines import manifest
            answer.update(package=os.path.dirname(pipelines.__file__), code=manifest.code_version(stage))
        except Exception as e:  # noqa: BLE001 - reported to the client, which names the fix
            answer["import_error"] = f"{type(e).__name__}: {e}"
        try:
            with open(os.path.join(out, marker)) as f:
                answer["shared"] = f.read() == token
        except OSError:
            answer["shared"] = False
        mine = os.path.join(out, f"{marker}.{socket.gethostname()}.{os.getpid()}")
        try:
            os.close(os.open(mine, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            os.unlink(mine)
            answer["writable"] = True
        except OSError as e:
            answer["writable"] = e.strerror or type(e).__name__
        return answer
    return probe


def run(c, fn: Callable, items: Iterable, *, retries: int = 2, progress: bool = True,
        desc: str = "tasks", on_result: Callable | None = None) -> tuple[list, list[TaskFailure]]:
    """Run ``fn(item)`` for every item on the cluster (``single_threaded``), results as they complete.

    Each task is retried up to ``retries`` times if it raises; a task on a
    worker that dies is rescheduled by Dask itself. Returns the results in item
    order (None where the task failed) and the failures.
    """
    items = list(items)
    futures = [c.submit(single_threaded, fn, it, retries=retries, pure=False) for it in items]
    return gather(c, futures, progress=progress, desc=desc, on_result=on_result)


def gather(c, futures: list, *, progress: bool = True, desc: str = "tasks",
           on_result: Callable | None = None) -> tuple[list, list[TaskFailure]]:
    """Collect the futures of client ``c`` as they finish, with progress (``pipelines.progress.steps``); task
    failures are reported, not raised. Raises ``ClusterError`` when the cluster has had no
    worker for ``NO_WORKER_TIMEOUT`` seconds."""
    from distributed import wait
    index = {f.key: i for i, f in enumerate(futures)}
    results: list = [None] * len(futures)
    failures: list[TaskFailure] = []
    pending, alone_since = set(futures), None
    with steps(len(futures), desc, progress) as bar:
        while pending:
            try:
                done, not_done = wait(pending, timeout=POLL, return_when="FIRST_COMPLETED")
                pending = set(not_done)
            except TimeoutError:
                alone_since = None if c.nthreads() else alone_since or time.monotonic()
                if alone_since is not None and time.monotonic() - alone_since > NO_WORKER_TIMEOUT:
                    raise ClusterError(no_workers_message(c, len(pending), len(futures))) from None
                continue
            for fut in sorted(done, key=lambda f: index[f.key]):
                i = index[fut.key]
                try:
                    if fut.status != "error":
                        try:
                            results[i] = fut.result(timeout=max(POLL, 1.0))
                        except TimeoutError:
                            # its result was held by a worker that has since left: Dask computes
                            # it again, so it is pending again (and the no-worker clock applies)
                            pending.add(fut)
                            continue
                    else:
                        fut.result()
                    if on_result is not None:
                        on_result(results[i])
                except Exception as e:  # noqa: BLE001 - every task error is reported with its index
                    failures.append(TaskFailure(i, f"{type(e).__name__}: {e}"))
                bar.update(1)
    return results, failures


def no_workers_message(c, pending: int, total: int) -> str:
    """Why a run stopped when its workers left, and how to finish it."""
    address = getattr(c.scheduler, "address", "the scheduler")
    return (f"no Dask worker left on {address} for {NO_WORKER_TIMEOUT} s, {pending} of {total} task(s) "
            f"unfinished; the finished samples are stored: start workers (`dask worker {address}`) and "
            f"rerun to resume")


def chunks(n: int, size: int, slots: int | None = None) -> Iterator[slice]:
    """Consecutive slices of ``range(n)`` of at most ``size``; with ``slots`` (the tasks that run
    at once) also of at most 1/(2 slots) of what is left, so the last tasks shrink to one item
    and no slot waits long on another's last task (guided self-scheduling)."""
    s = 0
    while s < n:
        k = max(1, int(size if slots is None else min(size, -(-(n - s) // (2 * max(int(slots), 1))))))
        yield slice(s, min(n, s + k))
        s += k
