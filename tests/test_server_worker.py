"""The latest-frame-wins queue and the worker thread in front of the pipeline."""

from __future__ import annotations

import threading
import time

import pytest

from smarttrack.server.worker import LatestFrameQueue, Processed, Worker


def test_latest_frame_queue_drops_oldest_when_full_and_counts():
    q: LatestFrameQueue[int] = LatestFrameQueue(2)
    assert [q.put(i) for i in range(5)] == [None, None, 0, 1, 2]
    assert q.n_dropped == 3 and len(q) == 2
    item, _, behind = q.get(timeout_s=0)
    assert (item, behind) == (3, 1)
    q.close()
    assert q.get(timeout_s=0)[0] == 4
    assert q.get(timeout_s=0) is None
    with pytest.raises(RuntimeError, match="closed"):
        q.put(9)


def test_latest_frame_queue_rejects_zero_capacity():
    with pytest.raises(ValueError, match="capacity"):
        LatestFrameQueue(0)


def _worker(process, capacity=1, configure_delay_s=0.0):
    done: list[Processed[int]] = []
    errors: list[tuple[int, BaseException]] = []
    failures: list[BaseException] = []
    ready = threading.Event()

    def configure():
        time.sleep(configure_delay_s)
        return process

    w = Worker("test", configure, done.append, ready.set, failures.append, lambda i, e: errors.append((i, e)),
               capacity=capacity)
    return w, done, errors, failures, ready


def test_worker_behind_keeps_latest_frames_and_bounds_latency():
    gate = threading.Event()

    def slow(i: int) -> int:
        gate.wait(5)
        return i * 10

    w, done, _, _, ready = _worker(slow, capacity=1)
    w.start()
    assert ready.wait(5)
    w.submit(0)
    time.sleep(0.1)  # the worker holds frame 0 in slow()
    dropped = [w.submit(i) for i in range(1, 6)]
    assert dropped == [None, 1, 2, 3, 4]  # only the newest waits
    gate.set()
    w.finish()
    assert w.join(5)
    assert [p.item for p in done] == [0, 5] and [p.result for p in done] == [0, 50]
    assert done[-1].n_dropped == 4 and done[-1].queue_wait_ms >= 0


def test_worker_reports_a_failing_frame_and_goes_on():
    def process(i: int) -> int:
        if i == 1:
            raise ValueError("bad frame")
        return i

    w, done, errors, _, ready = _worker(process, capacity=8)
    w.start()
    for i in range(3):
        w.submit(i)
    w.finish()
    assert w.join(5)
    assert [p.item for p in done] == [0, 2]
    assert [(i, str(e)) for i, e in errors] == [(1, "bad frame")]


def test_worker_configuration_failure_is_reported_not_raised():
    def configure():
        raise ValueError("cannot serve this header")

    failures: list[BaseException] = []
    w = Worker("test", configure, lambda p: None, lambda: None, failures.append, lambda i, e: None)
    w.start()
    assert w.join(5)
    assert [str(f) for f in failures] == ["cannot serve this header"]
