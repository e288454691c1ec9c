"""Dask: a local cluster by default, an existing scheduler when given; no home-made scheduler.

Workers are single-threaded processes with BLAS/OpenMP pinned to one thread:
the parallelism is across tasks (poses, motions), not inside a solve, and
threads inside a worker would compete with the other workers for the cores.
"""
from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1", "MALLOC_TRIM_THRESHOLD_": "65536"}


@dataclass(frozen=True)
class TaskFailure:
    """A task that still raised after its retries."""
    index: int
    error: str


# seconds to wait for an existing scheduler: it answers in milliseconds when it is there
CONNECT_TIMEOUT = 5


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
            yield c
        finally:
            c.close()
        return
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}; pass --workers 1 or more")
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


def pin_threads() -> None:
    """Pin BLAS pools to one thread in this process (for workers not started by ``client``)."""
    for k, v in THREAD_ENV.items():
        os.environ.setdefault(k, v)


def run(c, fn: Callable, items: Iterable, *, retries: int = 2, progress: bool = True,
        desc: str = "tasks", on_result: Callable | None = None) -> tuple[list, list[TaskFailure]]:
    """Run ``fn(item)`` for every item on the cluster, results as they complete.

    Each task is retried up to ``retries`` times if it raises; a task on a
    worker that dies is rescheduled by Dask itself. Returns the results in item
    order (None where the task failed) and the failures.
    """
    items = list(items)
    futures = [c.submit(fn, it, retries=retries, pure=False) for it in items]
    return gather(futures, progress=progress, desc=desc, on_result=on_result)


def gather(futures: list, *, progress: bool = True, desc: str = "tasks",
           on_result: Callable | None = None) -> tuple[list, list[TaskFailure]]:
    """Collect futures with a progress bar; failures are reported, not raised."""
    from distributed import as_completed
    from tqdm import tqdm
    index = {f.key: i for i, f in enumerate(futures)}
    results: list = [None] * len(futures)
    failures: list[TaskFailure] = []
    with tqdm(total=len(futures), desc=desc, disable=not progress, unit="task") as bar:
        for fut in as_completed(futures):
            i = index[fut.key]
            try:
                results[i] = fut.result()
                if on_result is not None:
                    on_result(results[i])
            except Exception as e:  # noqa: BLE001 - every task error is reported with its index
                failures.append(TaskFailure(i, f"{type(e).__name__}: {e}"))
            bar.update(1)
    return results, failures


def chunks(n: int, size: int) -> Iterator[slice]:
    """Consecutive slices of ``range(n)`` of at most ``size``."""
    for s in range(0, n, size):
        yield slice(s, min(n, s + size))
