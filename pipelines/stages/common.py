"""What the data stages share: their reports, the serial runner, the Dask client, messages."""
from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from pipelines import cluster
from pipelines.progress import steps


@dataclass(frozen=True)
class StageReport:
    """What a stage run did.

    computed : samples solved in this run; reused : found up to date on disk;
    failed : samples whose solve did not converge (stored in ``failed/``, not
    ground truth); corrupted : sample files that did not read back and were
    recomputed; changes : input settings that differ from the last run;
    missing : samples neither stored nor recorded as failed (a task that failed,
    or a wave that could not run after it): the run is incomplete.
    """
    computed: int
    reused: int
    failed: int
    seconds: float
    path: Path
    message: str
    corrupted: int = 0
    changes: tuple = ()
    task_failures: tuple = ()
    missing: int = 0

    @property
    def complete(self) -> bool:
        """No task failed and no sample is missing (the CLI exits non-zero otherwise)."""
        return not self.task_failures and not self.missing


@dataclass(frozen=True)
class ValidationReport:
    """Problems found in a scene's published files (``ok`` iff none)."""
    ok: bool
    problems: tuple
    checked: tuple
    message: str
    multi_equilibrium: int = 0


def changes_note(changes: list[str]) -> str:
    if not changes:
        return ""
    shown = "; ".join(changes[:4]) + (f"; +{len(changes) - 4} more" if len(changes) > 4 else "")
    return f" (inputs changed since the last run: {shown})"


def machine_cores() -> int:
    """Cores this process may run on (its CPU affinity)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:        # not Linux
        return os.cpu_count() or 1


def local_workers(workers: int) -> int:
    """``workers`` capped at the machine's cores, saying so on stderr (more processes than
    cores only add memory and contention)."""
    cores = machine_cores()
    if workers > cores:
        print(f"fleshforge: --workers {workers} is more than the {cores} core(s) here: using {cores}",
              file=sys.stderr)
        return cores
    return workers


@contextlib.contextmanager
def client(workers, scheduler, out: Path, stage: str):
    """A Dask client on ``scheduler``, or on a local cluster of ``workers`` (capped at the cores),
    every worker checked to run ``stage``'s tasks for the absolute output root ``out``
    (``cluster.preflight``) before the stage sends one."""
    with cluster.client(workers=workers if scheduler else local_workers(workers), scheduler=scheduler) as c:
        cluster.preflight(c, out, stage)
        yield c


def task_slots(c, workers: int, scheduler) -> int:
    """Threads the tasks run on: the cluster's own count on a scheduler (which starts no
    workers of ours), else the local workers. Decides task sizes only, never results."""
    if not scheduler:
        return min(max(workers, 1), machine_cores())
    return sum(c.nthreads().values()) or 1


def run_serial(fn, items, progress: bool, desc: str):
    """``fn(item)`` for every item in this process, on one thread like a worker (the same
    bits); failures reported like a Dask task's, progress like ``pipelines.progress.steps``."""
    results, failures = [], []
    items = list(items)
    with steps(len(items), desc, progress) as bar:
        for i, it in enumerate(items):
            try:
                with cluster.one_thread():
                    results.append(fn(it))
            except Exception as e:  # noqa: BLE001 - reported like a Dask task failure
                results.append(None)
                failures.append(cluster.TaskFailure(i, f"{type(e).__name__}: {e}"))
            bar.update(1)
    return results, failures
