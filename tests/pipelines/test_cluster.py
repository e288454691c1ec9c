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


def test_task_survives_a_crashed_worker(client, tmp_path):
    marker = tmp_path / "crash.marker"
    results, failures = cluster.run(client, fakes.crash_once, [str(marker)], retries=2, progress=False)
    assert marker.read_text() == "crashed"      # the first attempt did kill its worker
    assert results == [42] and failures == []


def test_raising_task_is_retried(client, tmp_path):
    results, failures = cluster.run(client, fakes.raise_once, [str(tmp_path / "a")], retries=2, progress=False)
    assert results == [7] and failures == []
    results, failures = cluster.run(client, fakes.raise_once, [str(tmp_path / "b")], retries=0, progress=False)
    assert results == [None] and len(failures) == 1 and "injected failure" in failures[0].error


def test_chunks_cover_range_once():
    s = list(cluster.chunks(10, 4))
    assert [(c.start, c.stop) for c in s] == [(0, 4), (4, 8), (8, 10)]
