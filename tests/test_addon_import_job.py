"""The background import's job (cvr_addon.import_job) without Blender: states, progress of
several files, failures, cancelling during the work and after it."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from core import codec
from core.errors import CvrCancelled, CvrInputError
from cvr_addon import import_job, pipeline


def _ball(path, n: int) -> str:
    z, y, x = np.mgrid[-1 : 1 : n * 1j, -1 : 1 : (n + 2) * 1j, -1 : 1 : (n + 4) * 1j]
    np.save(path, (1000.0 * np.clip(1.2 - np.sqrt(x * x + y * y + z * z), 0, 1)).astype("f4"))
    return str(path)


def _wait(job: import_job.ImportJob) -> str:
    deadline = time.monotonic() + 120
    while (state := job.step()) == import_job.RUNNING:
        assert time.monotonic() < deadline, "the job did not end"
        time.sleep(0.005)
    return state


def test_two_files_progress_in_order_and_match_a_direct_prepare(tmp_path):
    reqs = [
        pipeline.ImportRequest(path=_ball(tmp_path / f"b{i}.npy", 12 + 4 * i), block=4)
        for i in range(2)
    ]
    seen: list[tuple[float, str, int]] = []
    job = import_job.ImportJob(reqs, on_progress=lambda f, m: seen.append((f, m, job.index)))
    assert job.step() == import_job.NEW
    job.start()
    assert _wait(job) == import_job.DONE
    fractions = [f for f, _m, _i in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    # the first file fills the first half of the bar, the second the rest
    assert max(f for f, _m, i in seen if i == 0) == 0.5
    assert min(f for f, _m, i in seen if i == 1) >= 0.5
    assert [p.shape for p in job.results] == [(12, 14, 16), (16, 18, 20)]
    direct = pipeline.prepare(reqs[1])
    np.testing.assert_array_equal(
        codec.decode(job.results[1].compressed), codec.decode(direct.compressed)
    )
    with pytest.raises(RuntimeError, match="only once"):
        job.start()


def test_a_missing_file_fails_the_job_and_the_next_file_is_not_read(tmp_path):
    calls: list[str] = []

    def prepare(req, progress=None, cancel=None):
        calls.append(req.path)
        return pipeline.prepare(req, progress=progress, cancel=cancel)

    missing = str(tmp_path / "missing.npy")
    reqs = [pipeline.ImportRequest(path=p) for p in (missing, _ball(tmp_path / "b.npy", 8))]
    job = import_job.ImportJob(reqs, prepare=prepare)
    job.start()
    assert _wait(job) == import_job.FAILED
    assert isinstance(job.error, CvrInputError) and "no such file" in str(job.error)
    assert job.current_path == missing and calls == [missing]
    with pytest.raises(RuntimeError, match="FAILED, not DONE"):
        _ = job.results


def test_cancel_during_the_encode_stops_it_with_no_results(tmp_path):
    req = pipeline.ImportRequest(path=_ball(tmp_path / "b.npy", 48), block=4)
    reached = threading.Event()
    job = import_job.ImportJob([req], on_progress=lambda f, _m: f > 0.1 and reached.set())
    job.start()
    assert reached.wait(60)
    job.cancel()
    assert job.wait(60) == import_job.CANCELLED
    assert isinstance(job.error, CvrCancelled)
    assert job.progress[0] < 1.0
    with pytest.raises(RuntimeError, match="CANCELLED"):
        _ = job.results


def test_cancel_after_the_work_still_hands_out_nothing(tmp_path):
    job = import_job.ImportJob([pipeline.ImportRequest(path=_ball(tmp_path / "b.npy", 8))])
    job.start()
    assert job.wait(60) == import_job.DONE
    job.cancel()
    assert job.step() == import_job.CANCELLED and job.error is None


def test_run_in_the_calling_thread(tmp_path):
    req = pipeline.ImportRequest(path=_ball(tmp_path / "b.npy", 8))
    threads: set[str] = set()
    job = import_job.ImportJob(
        [req], on_progress=lambda _f, _m: threads.add(threading.current_thread().name)
    )
    (prepared,) = job.run()
    assert prepared.shape == (8, 10, 12) and threads == {threading.current_thread().name}
    stopped = import_job.ImportJob([req])
    stopped.cancel()
    with pytest.raises(CvrCancelled):
        stopped.run()
    with pytest.raises(CvrInputError, match="no file was given"):
        import_job.ImportJob([])
