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


def _worker(process, capacity=1, configure_delay_s=0.0, pace_s=None):
    done: list[Processed[int]] = []
    errors: list[tuple[int, BaseException]] = []
    failures: list[BaseException] = []
    ready = threading.Event()

    def configure():
        time.sleep(configure_delay_s)
        return process

    w = Worker(
        "test",
        configure,
        done.append,
        ready.set,
        failures.append,
        lambda i, e: errors.append((i, e)),
        capacity=capacity,
        pace_s=pace_s,
    )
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


def test_latest_frame_queue_catch_up_keeps_the_backlog_in_order_then_latest_frame_wins():
    q: LatestFrameQueue[int] = LatestFrameQueue(2)
    q.catch_up(max_items=100)
    assert [q.put(i) for i in range(10)] == [None] * 10  # no latest-frame-wins while catching up
    assert q.catching_up and not q.backlog_handed_over()  # handed over, but ten still wait
    got = [q.get(timeout_s=0)[0] for _ in range(9)]
    assert got == list(range(9)) and q.catching_up and not q.take_caught_up()
    assert q.put(10) is None  # a live frame queued behind the backlog: still kept
    assert [q.get(timeout_s=0)[0] for _ in range(2)] == [9, 10]
    assert not q.catching_up and q.take_caught_up() and not q.take_caught_up()  # reported once
    assert [q.put(i) for i in range(11, 15)] == [None, None, 11, 12]  # latest-frame-wins again
    assert q.n_dropped == 2 and q.n_dropped_catching_up == 0


def test_latest_frame_queue_catch_up_is_bounded_in_items_and_bytes():
    q: LatestFrameQueue[bytes] = LatestFrameQueue(1, size_of=len)
    q.catch_up(max_items=4, max_bytes=1000)
    assert [q.put(bytes(300)) for _ in range(3)] == [None] * 3 and q.nbytes == 900
    dropped = q.put(bytes(300))  # 1200 bytes would exceed the bound: the oldest goes
    assert dropped is not None and q.nbytes == 900 and len(q) == 3
    assert q.n_dropped == q.n_dropped_catching_up == 1
    q.catch_up(max_items=2)
    assert q.put(b"x") is not None and len(q) == 2 and q.n_dropped_catching_up == 3  # two made room


def test_latest_frame_queue_backlog_handed_over_to_an_empty_queue_ends_catch_up_at_once():
    q: LatestFrameQueue[int] = LatestFrameQueue(2)
    q.catch_up(max_items=10)
    assert q.backlog_handed_over() and not q.catching_up
    assert not q.take_caught_up()  # no item left whose processing would report it


def test_worker_processes_a_catch_up_backlog_without_dropping_and_reports_caught_up():
    seen: list[int] = []
    caught_up = threading.Event()

    def process(i: int) -> int:
        seen.append(i)
        return i

    done: list[Processed[int]] = []
    ready = threading.Event()
    w = Worker(
        "test",
        lambda: (time.sleep(0.2), process)[1],
        done.append,
        ready.set,
        lambda e: None,
        lambda i, e: None,
        capacity=1,
        on_caught_up=caught_up.set,
    )
    w.queue.catch_up(max_items=64)
    w.start()
    for i in range(20):  # arrive while the worker is still configuring
        assert w.submit(i) is None
    w.queue.backlog_handed_over()
    assert caught_up.wait(5)
    assert seen == list(range(20)) and w.queue.n_dropped == 0 and not w.queue.catching_up
    w.finish()
    assert w.join(5)


def test_worker_says_when_it_is_busy_with_an_item_also_when_it_fails():
    calls: list = []

    def process(i: int) -> int:
        calls.append(("process", i))
        if i == 1:
            raise ValueError("bad frame")
        return i

    w = Worker(
        "test",
        lambda: process,
        lambda p: calls.append(("sink", p.item)),
        lambda: None,
        lambda e: None,
        lambda i, e: calls.append(("error", i)),
        capacity=8,
        on_busy=lambda busy: calls.append(("busy", busy)),
    )
    w.start()
    for i in range(3):
        w.submit(i)
    w.finish()
    assert w.join(5)

    def item(i: int, end: str) -> list:
        return [("busy", True), ("process", i), ("busy", False), (end, i)]

    assert calls == item(0, "sink") + item(1, "error") + item(2, "sink")


def test_a_paced_worker_starts_frames_no_faster_than_its_pace_and_drops_the_rest():
    """At a pace of 0.2 s a frame, frames put every 20 ms are processed 0.2 s apart, the newest each time;
    the others are dropped (latest wins) while the worker says it is pacing. Pace 0: every frame."""
    starts: list[float] = []
    pace = [0.2]

    def process(i: int) -> int:
        starts.append(time.monotonic())
        return i

    w, done, _, _, ready = _worker(process, capacity=1, pace_s=lambda: pace[0])
    w.start()
    assert ready.wait(5)
    seen_pacing = False
    for i in range(30):
        w.submit(i)
        time.sleep(0.02)
        seen_pacing |= w.pacing
    pace[0] = 0.0
    time.sleep(0.25)  # the last wait ends; from now on every frame is processed
    for i in range(30, 35):
        w.submit(i)
        time.sleep(0.05)
    w.finish()
    assert w.join(5)
    items = [p.item for p in done]
    paced = [t for t, item in zip(starts, items, strict=True) if item < 30]
    assert seen_pacing and w.n_paced >= 2
    assert 2 <= len(paced) <= 5 and min(b - a for a, b in zip(paced, paced[1:], strict=False)) >= 0.19
    assert w.queue.n_dropped >= 30 - len(paced) - 1
    assert items[-5:] == [30, 31, 32, 33, 34]


class _TwoStep:
    """A processor with work after its result (as PipelineProcessor: the poses, then the images)."""

    def __init__(self, log: list[str]):
        self.log = log
        self._pending: int | None = None

    def __call__(self, i: int) -> int:
        self.log.append(f"pose {i}")
        self._pending = i
        return i

    def after_pose(self) -> str | None:
        i, self._pending = self._pending, None
        if i is None:
            return None
        self.log.append(f"images {i}")
        return f"full {i}"


def test_the_sink_completes_a_frame_after_its_poses_and_the_worker_after_a_sink_that_did_not():
    log: list[str] = []
    processor = _TwoStep(log)
    published: list[str] = []

    def sink(p: Processed[int]) -> None:
        log.append(f"published {p.result}")
        if p.item % 2 == 0:  # odd frames: a sink that never asks
            published.append(p.complete())
            assert p.complete() is published[-1]  # once

    w = Worker("test", lambda: processor, sink, lambda: None, pytest.fail, lambda i, e: pytest.fail(str(e)))
    w.start()
    for i in range(4):
        w.submit(i)
        deadline = time.monotonic() + 5
        while f"images {i}" not in log and time.monotonic() < deadline:
            time.sleep(0.005)
    w.finish()
    assert w.join(5)
    assert log == [s for i in range(4) for s in (f"pose {i}", f"published {i}", f"images {i}")]
    assert published == ["full 0", "full 2"]
