"""The bounded queue between frame assembly and the pipeline, and the thread that drains it.

When the pipeline falls behind, the *oldest* waiting frame is dropped (latest-frame-wins) and counted, so
latency stays bounded by ``capacity`` frame times instead of growing without limit. Configuration of the
pipeline (plans, templates: seconds) runs on this thread too, never on the dispatcher or a Zenoh thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


class LatestFrameQueue(Generic[T]):
    """A bounded FIFO that drops its oldest item when full.

    Parameters
    ----------
    capacity : int
        Items that may wait; the ``capacity + 1``-th put drops the oldest.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"queue capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._items: deque[tuple[T, int]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.n_put = 0
        self.n_dropped = 0

    def put(self, item: T) -> T | None:
        """Queue ``item``; return the item dropped to make room, if any. Puts after close are refused."""
        with self._cond:
            if self._closed:
                raise RuntimeError("put on a closed LatestFrameQueue")
            dropped = None
            if len(self._items) >= self.capacity:
                dropped = self._items.popleft()[0]
                self.n_dropped += 1
            self._items.append((item, time.perf_counter_ns()))
            self.n_put += 1
            self._cond.notify()
            return dropped

    def get(self, timeout_s: float | None = None) -> tuple[T, int, int] | None:
        """``(item, queued_perf_ns, depth_behind)``, or None once closed and empty (or on timeout)."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._closed, timeout=timeout_s):
                return None
            if not self._items:
                return None
            item, t_ns = self._items.popleft()
            return item, t_ns, len(self._items)

    def close(self) -> None:
        """No more puts; :meth:`get` returns what is left, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def clear(self) -> int:
        """Discard everything waiting; return how many."""
        with self._cond:
            n = len(self._items)
            self._items.clear()
            return n

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass(frozen=True)
class Processed(Generic[T]):
    """What the worker hands to its sink for one item."""

    item: T
    result: Any
    processing_ms: float
    queue_wait_ms: float
    depth_behind: int
    n_dropped: int


class Worker(Generic[T]):
    """A thread that configures once, then processes queued items one at a time.

    Parameters
    ----------
    name : str
        Thread name (for logs).
    configure : callable () -> process
        Runs first, on the worker thread; returns the per-item function. An exception ends the worker and
        is passed to ``on_failure``.
    sink : callable (Processed) -> None
        Called on the worker thread with each result (publishing happens here).
    on_ready, on_failure : callables
        Called once configuration succeeded / raised.
    on_error : callable (item, exception) -> None
        Called when processing one item raised; the worker goes on with the next.
    capacity : int
        Depth of the latest-frame-wins queue.
    """

    def __init__(self, name: str, configure: Callable[[], Callable[[T], Any]], sink: Callable[[Processed[T]], None],
                 on_ready: Callable[[], None], on_failure: Callable[[BaseException], None],
                 on_error: Callable[[T, BaseException], None], capacity: int = 2):
        self.queue: LatestFrameQueue[T] = LatestFrameQueue(capacity)
        self._configure = configure
        self._sink = sink
        self._on_ready = on_ready
        self._on_failure = on_failure
        self._on_error = on_error
        self._stop = threading.Event()
        self.n_processed = 0
        self.n_failed = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, item: T) -> T | None:
        """Queue an item; return the one dropped for it (latest-frame-wins), if any."""
        return self.queue.put(item)

    def finish(self) -> None:
        """Process what is queued, then end (the stream ended)."""
        self.queue.close()

    def stop(self) -> None:
        """End as soon as the current item is done; waiting items are discarded."""
        self._stop.set()
        self.queue.clear()
        self.queue.close()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for the thread; True if it ended."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        try:
            process = self._configure()
        except BaseException as exc:  # configuration errors are reported, never raised into the thread
            if isinstance(exc, ValueError):  # a header the pipeline cannot serve: expected, no traceback
                log.error("%s: configuration failed: %s", self._thread.name, exc)
            else:
                log.exception("%s: configuration failed", self._thread.name)
            self.queue.close()
            self._on_failure(exc)
            return
        if self._stop.is_set():
            return
        self._on_ready()
        while not self._stop.is_set():
            got = self.queue.get()
            if got is None:
                break
            item, queued_ns, depth = got
            t0 = time.perf_counter_ns()
            try:
                result = process(item)
                t1 = time.perf_counter_ns()
                self.n_processed += 1
                self._sink(Processed(item=item, result=result, processing_ms=(t1 - t0) / 1e6,
                                     queue_wait_ms=(t0 - queued_ns) / 1e6, depth_behind=depth,
                                     n_dropped=self.queue.n_dropped))
            except Exception as exc:  # one bad frame (or a failed publish) must not end the session
                self.n_failed += 1
                log.exception("%s: processing or publishing failed", self._thread.name)
                self._on_error(item, exc)
