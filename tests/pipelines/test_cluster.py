import os

import numpy as np
import pytest

import pipeline_fakes as fakes
from pipelines import cluster


@pytest.fixture(scope="module")
def client():
    with cluster.client(workers=2) as c:
        yield c


def test_workers_are_single_threaded(client):
    assert set(client.run(fakes.thread_env).values()) == {"1"}
    assert set(client.run(fakes.mkl_sequential).values()) == {True}   # MKL's TBB layer would not be
    assert len(client.scheduler_info()["workers"]) == 2


def test_workers_reuse_heap_memory(client):
    # with Dask's default trim threshold a worker maps or re-faults every large array afresh;
    # HEAP_ENV's thresholds, set before the worker's process starts, keep them on the heap
    assert max(client.run(fakes.page_faults).values()) < 4000


def test_task_survives_a_crashed_worker(client, tmp_path):
    marker = tmp_path / "crash.marker"
    results, failures = cluster.run(client, fakes.crash_once, [str(marker)], retries=2, progress=False)
    assert marker.read_text() == "crashed"      # the first attempt did kill its worker
    assert results == [42] and failures == []
    assert max(client.run(fakes.page_faults).values()) < 4000   # the restarted worker's heap too


def test_raising_task_is_retried(client, tmp_path):
    results, failures = cluster.run(client, fakes.raise_once, [str(tmp_path / "a")], retries=2, progress=False)
    assert results == [7] and failures == []
    results, failures = cluster.run(client, fakes.raise_once, [str(tmp_path / "b")], retries=0, progress=False)
    assert results == [None] and len(failures) == 1 and "injected failure" in failures[0].error


def test_chunks_cover_range_once():
    s = list(cluster.chunks(10, 4))
    assert [(c.start, c.stop) for c in s] == [(0, 4), (4, 8), (8, 10)]


def test_guided_chunks_cover_the_range_once_and_shrink_to_one_at_the_end():
    for n, size, slots in ((310, 16, 2), (115, 16, 2), (7, 4, 3), (1, 16, 2)):
        s = list(cluster.chunks(n, size, slots))
        assert [c.start for c in s] == [0] + [c.stop for c in s[:-1]] and s[-1].stop == n
        sizes = [c.stop - c.start for c in s]
        left = n - np.array([c.start for c in s])
        assert max(sizes) <= size and np.all(np.array(sizes) <= np.ceil(left / (2 * slots)))
        assert sizes == sorted(sizes, reverse=True) and sizes[-1] == 1
    assert [c.stop - c.start for c in cluster.chunks(310, 16, 2)][:16] == [16] * 16     # the bulk is unchanged


def test_preflight_names_a_worker_that_does_not_see_the_output(tmp_path):
    probe = cluster._worker_probe()
    mine = ("v1", "/src/pipelines")
    elsewhere = probe(str(tmp_path), ".fleshforge-probe-x", "x", "quasistatic")    # no marker there
    assert elsewhere["shared"] is False and elsewhere["writable"] is True
    assert "does not see this client's --out" in cluster.worker_problem(dict(elsewhere, code="v1"), tmp_path, mine)
    ok = {"code": "v1", "package": "/src/pipelines", "shared": True, "writable": True}
    assert cluster.worker_problem(ok, tmp_path, mine) is None
    assert "cannot write to --out" in cluster.worker_problem(dict(ok, writable="Read-only file system"),
                                                             tmp_path, mine)
    assert "failed the cluster check (OSError" in cluster.worker_problem(OSError("x"), tmp_path, mine)


def test_preflight_passes_on_local_workers_and_leaves_nothing(client, tmp_path):
    cluster.preflight(client, tmp_path, "dynamics")
    assert not list(tmp_path.iterdir())


def test_stage_outputs_take_the_umask_mode(tmp_path):
    """The published HDF5, the samples and the input record: 0666 less the umask, not 0600."""
    import json
    import stat
    from pipelines import stages
    from tetmesh.scene import parse
    (tmp_path / "fake.json").write_text(json.dumps({}))
    old = os.umask(0o027)
    try:
        r = stages.dataset(parse({"name": "fakebar", "poses": {"random": 3, "joints": ["lower"]}}), tmp_path,
                           workers=0, physics=fakes.PHYSICS, progress=False)
    finally:
        os.umask(old)
    written = [r.path, *(r.path.parent / "quasistatic" / "samples").glob("*.npz")]
    written += [p for p in r.path.parent.rglob("*.json") if p.is_file()]
    assert len(written) >= 5
    assert {stat.S_IMODE(p.stat().st_mode) for p in written} == {0o640}


class _LostResult:
    """A future reported done whose result then has to be computed again (its worker left)."""

    def __init__(self, key, value):
        self.key, self.value, self.status, self.calls = key, value, "finished", 0

    def result(self, timeout=None):
        self.calls += 1
        if self.calls == 1:
            if timeout is None:
                raise AssertionError("result() without a timeout blocks forever when the data is lost")
            raise TimeoutError
        return self.value


def test_a_result_lost_with_its_worker_is_waited_for_again_not_failed_or_blocked(monkeypatch):
    import distributed

    class Client:
        def nthreads(self):
            return {"w": 1}

    monkeypatch.setattr(distributed, "wait", lambda pending, timeout, return_when: (set(pending), set()))
    futs = [_LostResult("a", 1.0), _LostResult("b", 2.0)]
    results, failures = cluster.gather(Client(), futs, progress=False)
    assert results == [1.0, 2.0] and failures == [] and [f.calls for f in futs] == [2, 2]
