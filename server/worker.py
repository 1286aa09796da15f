"""The bounded queue between frame assembly and the pipeline, and the thread that drains it.

When the pipeline falls behind, the *oldest* waiting frame is dropped (latest-frame-wins) and counted, so
latency stays bounded by ``capacity`` frame times instead of growing without limit. Configuration of the
pipeline (plans, templates: seconds) runs on this thread too, never on the dispatcher or a Zenoh thread.

After a cold start the queue first runs in *catch-up* mode: the frames that arrived while the pipeline was
being configured are a backlog to process in order, every one of them (dropping them would make the
tracker jump seconds of motion). Catch-up holds up to its own item and byte bounds and ends at the first
``get`` that empties the queue once the backlog has been handed over; from then on latest-frame-wins.

Readout lines for the pipeline's per-line work (``Pipeline.on_line``) go through the same queue in a lane of
their own (:meth:`LatestFrameQueue.put_line`): never dropped for a frame, taken in the order they were put
relative to the frames, so the worker grids a frame's lines before it processes the frame, and processes
the frame before it grids the next frame's lines (which use the motion hint the frame leaves). The lane is
bounded; a line it drops sends its frame to the whole-frame path (the frame checks that every line reached
its grid). A frame dropped from the queue takes its waiting lines with it (``n_lines_discarded``): their
work could serve nothing, and left in the lane it would delay every later frame by its length (at 10x
real time, seconds: the lane filled with the lines of frames long dropped). And while two frames or more
wait, the worker is a frame behind: it sheds the lines it takes (``n_lines_shed``) instead of gridding them,
so their frames are reconstructed whole, which costs less than the line work they would wait behind.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

log = logging.getLogger(__name__)

T = TypeVar("T")


class LatestFrameQueue(Generic[T]):
    """A bounded FIFO that drops its oldest item when full.

    Parameters
    ----------
    capacity : int
        Items that may wait in latest-frame-wins mode; the ``capacity + 1``-th put drops the oldest.
    size_of : callable (item) -> int, optional
        Bytes an item holds, for the byte bound of catch-up mode (without it items count 0 bytes).

    Attributes
    ----------
    n_put, n_dropped : int
        Items queued, and dropped to make room (in either mode).
    n_dropped_catching_up : int
        Of ``n_dropped``, those dropped because catch-up reached its bounds.
    n_lines_put, n_lines_dropped : int
        Lines queued for the per-line work, and dropped from a full lane (their frame goes whole-frame).
    n_lines_discarded : int
        Lines taken out of the lane with their dropped frame (:meth:`put` and :meth:`put_line` ``key``).
    n_lines_shed : int
        Lines :meth:`get` passed over while ``SHED_LINES_BEHIND`` frames or more waited.
    """

    def __init__(self, capacity: int, size_of: Callable[[T], int] | None = None):
        if capacity < 1:
            raise ValueError(f"queue capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._size_of = size_of or (lambda item: 0)
        self._items: deque[tuple[T, int, int, Hashable]] = deque()  # (item, queued ns, bytes, key)
        self._bytes = 0
        self._cond = threading.Condition()
        self._closed = False
        self._catching_up = False
        self._catch_up_items = capacity
        self._catch_up_bytes: int | None = None
        self._backlog_handed_over = False
        self._caught_up = False
        self.n_put = 0
        self.n_dropped = 0
        self.n_dropped_catching_up = 0
        self._item_order: deque[int] = deque()  # put order of each waiting item
        self._lines: deque[tuple[int, Any, int, Hashable]] = deque()  # (put order, line, queued ns, key)
        self._order = 0  # put order across both lanes
        self.line_capacity = MAX_QUEUED_LINES
        self.n_lines_put = 0
        self.n_lines_dropped = 0
        self.n_lines_discarded = 0
        self.n_lines_shed = 0

    @property
    def catching_up(self) -> bool:
        """True while the queue holds a backlog in order (no latest-frame-wins)."""
        with self._cond:
            return self._catching_up

    @property
    def nbytes(self) -> int:
        """Bytes of the items waiting (by ``size_of``)."""
        with self._cond:
            return self._bytes

    def catch_up(self, max_items: int, max_bytes: int | None = None) -> None:
        """Hold every item in order, up to ``max_items`` and ``max_bytes``, until the backlog is processed.

        Beyond a bound the oldest item is dropped (and counted in ``n_dropped_catching_up``): the backlog
        grows only when the pipeline is slower than the scanner, and then it would never clear.
        """
        if max_items < 1 or (max_bytes is not None and max_bytes < 1):
            raise ValueError(f"catch-up bounds must be >= 1, got {max_items} items, {max_bytes} bytes")
        with self._cond:
            self._catching_up = True
            self._catch_up_items = max(max_items, self.capacity)
            self._catch_up_bytes = max_bytes
            self._backlog_handed_over = False

    def backlog_handed_over(self) -> bool:
        """No more backlog is coming: catch-up ends at the first :meth:`get` that empties the queue.

        Returns True if it ended here already (nothing left waiting); :meth:`take_caught_up` then stays
        False, since no item remains whose processing would end it.
        """
        with self._cond:
            self._backlog_handed_over = True
            if self._catching_up and not self._items:
                self._catching_up = False
                return True
            return not self._catching_up

    def take_caught_up(self) -> bool:
        """True once after catch-up ended (the last backlog item has been taken)."""
        with self._cond:
            done, self._caught_up = self._caught_up, False
            return done

    def put(self, item: T, key: Hashable = None) -> T | None:
        """Queue ``item``; return the item dropped to make room, if any (the newest of them when a large item
        needed more than one; ``n_dropped`` counts every one). A dropped item's ``key`` (not None) takes the
        waiting lines put with the same key out of the lane. Puts after close are refused."""
        size = int(self._size_of(item))
        with self._cond:
            if self._closed:
                raise RuntimeError("put on a closed LatestFrameQueue")
            dropped = None
            dropped_keys = set()
            while self._items and self._full(size):
                dropped, dropped_key = self._pop_oldest()
                dropped_keys.add(dropped_key)
                self.n_dropped += 1
                if self._catching_up:
                    self.n_dropped_catching_up += 1
            dropped_keys.discard(None)
            if dropped_keys and self._lines:
                kept = deque(w for w in self._lines if w[3] not in dropped_keys)
                self.n_lines_discarded += len(self._lines) - len(kept)
                self._lines = kept
            self._order += 1
            self._items.append((item, time.perf_counter_ns(), size, key))
            self._item_order.append(self._order)
            self._bytes += size
            self.n_put += 1
            self._cond.notify()
            return dropped

    def put_line(self, line: Any, key: Hashable = None) -> bool:
        """Queue a line for the per-line work; False when the lane was full and its oldest line was dropped
        (counted in ``n_lines_dropped``). ``key``: its frame's, as that frame is :meth:`put` (its lines leave
        with it when it is dropped). Lines put after close are ignored (True: nothing was lost that would
        still be processed)."""
        with self._cond:
            if self._closed:
                return True
            dropped = len(self._lines) >= self.line_capacity
            if dropped:
                self._lines.popleft()
                self.n_lines_dropped += 1
            self._order += 1
            self._lines.append((self._order, line, time.perf_counter_ns(), key))
            self.n_lines_put += 1
            self._cond.notify()
            return not dropped

    @property
    def lines_waiting(self) -> int:
        with self._cond:
            return len(self._lines)

    def get(self, timeout_s: float | None = None) -> tuple[T | LineWork, int, int] | None:
        """``(item, queued_perf_ns, depth_behind)``, or None once closed and empty (or on timeout).

        A line put before the oldest waiting item comes first, as a :class:`LineWork`."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self._lines or self._closed, timeout=timeout_s):
                return None
            while self._lines and (not self._items or self._lines[0][0] < self._item_order[0]):
                _, line, line_ns, _ = self._lines.popleft()
                if len(self._items) < SHED_LINES_BEHIND:
                    return LineWork(line), line_ns, len(self._items)
                self.n_lines_shed += 1
            if not self._items:
                return None
            self._item_order.popleft()
            item, t_ns, size, _ = self._items.popleft()
            self._bytes -= size
            if self._catching_up and self._backlog_handed_over and not self._items:
                self._end_catch_up()
            return item, t_ns, len(self._items)

    def _full(self, size: int) -> bool:
        """No room for one more item of ``size`` bytes."""
        if not self._catching_up:
            return len(self._items) >= self.capacity
        over_bytes = self._catch_up_bytes is not None and self._bytes + size > self._catch_up_bytes
        return len(self._items) >= self._catch_up_items or over_bytes

    def _pop_oldest(self) -> tuple[T, Hashable]:
        self._item_order.popleft()
        item, _, size, key = self._items.popleft()
        self._bytes -= size
        return item, key

    def _end_catch_up(self) -> None:
        self._catching_up = False
        self._caught_up = True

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
            self._item_order.clear()
            self._lines.clear()
            self._bytes = 0
            return n

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


MAX_QUEUED_LINES = 4096  # lines waiting for the per-line work (~85 paper-protocol frames of 48 lines)
# Frames waiting from which on the per-line work is shed: one waits whenever a frame's last line has just
# come in (its lines are taken before it); a second means the worker is a whole frame behind.
SHED_LINES_BEHIND = 2


@dataclass(frozen=True)
class LineWork:
    """A readout line waiting in the queue's line lane."""

    line: Any


@dataclass(frozen=True)
class Processed(Generic[T]):
    """What the worker hands to its sink for one item.

    ``result`` is what the processor returned (a frame's poses); :meth:`complete` runs the processor's work
    after them (its ``after_pose``: the images) once, and returns the full result. The sink calls it once the
    poses are out; the worker calls it after a sink that did not.
    """

    item: T
    result: Any
    processing_ms: float
    queue_wait_ms: float
    depth_behind: int
    n_dropped: int
    after_pose: Callable[[], Any] | None = None
    _completed: list[Any] = field(default_factory=list, repr=False, compare=False)

    def complete(self) -> Any:
        if not self._completed:
            full = self.after_pose() if self.after_pose is not None else None
            self._completed.append(self.result if full is None else full)
        return self._completed[0]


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
    on_caught_up : callable () -> None, optional
        Called once the last item of a catch-up backlog (:meth:`LatestFrameQueue.catch_up`) is processed.
    size_of : callable (item) -> int, optional
        Bytes of an item, for the queue's catch-up byte bound.
    on_busy : callable (bool) -> None, optional
        Called with True before an item is processed and with False once it is (raised or not), before the
        sink: while busy, the item's result (a pose) is on its way.
    """

    def __init__(
        self,
        name: str,
        configure: Callable[[], Callable[[T], Any]],
        sink: Callable[[Processed[T]], None],
        on_ready: Callable[[], None],
        on_failure: Callable[[BaseException], None],
        on_error: Callable[[T, BaseException], None],
        capacity: int = 2,
        on_caught_up: Callable[[], None] | None = None,
        size_of: Callable[[T], int] | None = None,
        on_busy: Callable[[bool], None] | None = None,
        pace_s: Callable[[], float] | None = None,
    ):
        self.queue: LatestFrameQueue[T] = LatestFrameQueue(capacity, size_of)
        self.pace_s = pace_s  # the shortest time between two frame starts now (None: not paced)
        self.pacing = False  # waiting out pace_s after a frame (a frame dropped meanwhile names it)
        self.n_paced = 0  # frames after which the worker waited
        self._on_busy = on_busy
        self._on_caught_up = on_caught_up
        self._configure = configure
        self._sink = sink
        self._on_ready = on_ready
        self._on_failure = on_failure
        self._on_error = on_error
        self._stop = threading.Event()
        self.n_processed = 0
        self.n_failed = 0
        self.last_sink_ms = 0.0  # how long the sink (publishing) took for the last item
        # The per-line work of the configured processor (its ``on_line``), None when it has none; set on the
        # worker thread before on_ready, read by the dispatcher to decide whether to queue lines at all.
        self.on_line: Callable[[Any], None] | None = None
        self._after_pose: Callable[[], Any] | None = None  # the processor's work after a frame's poses
        self.n_lines_done = 0
        self.n_lines_failed = 0
        self._sink_since_ns = 0  # perf_counter_ns when the sink call in progress began; 0: none
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, item: T, key: Hashable = None) -> T | None:
        """Queue an item; return the one dropped for it (latest-frame-wins), if any. ``key``: the item's, as
        its lines were submitted (a dropped item's waiting lines are discarded)."""
        return self.queue.put(item, key)

    def submit_line(self, line: Any, key: Hashable = None) -> bool:
        """Queue a line for the processor's per-line work (only once configured with one, see ``on_line``);
        False when it was not queued or a line was dropped for it."""
        if self.on_line is None:
            return False
        return self.queue.put_line(line, key)

    def _line(self, line: Any) -> None:
        on_line = self.on_line
        if on_line is None:
            return
        try:
            on_line(line)
            self.n_lines_done += 1
        except Exception:  # the frame's own check sends it to the whole-frame path
            self.n_lines_failed += 1
            log.exception("%s: per-line work failed", self._thread.name)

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
    def publish_ms(self) -> float:
        """How long the publish in progress has taken so far, else how long the last one took (ms)."""
        since = self._sink_since_ns
        return (time.perf_counter_ns() - since) / 1e6 if since else self.last_sink_ms

    def _process(self, process: Callable[[T], Any], item: T) -> Any:
        if self._on_busy is None:
            return process(item)
        self._on_busy(True)
        try:
            return process(item)
        finally:
            self._on_busy(False)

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
        self.on_line = getattr(process, "on_line", None)
        self._after_pose = getattr(process, "after_pose", None)
        self._on_ready()
        try:
            self._serve(process)
        finally:
            # they hold the pipeline, which must go with the thread (memory of ended sessions)
            self.on_line = self._after_pose = None

    def _pace(self, started_ns: int) -> None:
        """Wait until ``pace_s`` after the frame that started at ``started_ns`` (never while catching up: a
        backlog is processed in order, every frame of it); frames that come meanwhile replace each other."""
        if self.pace_s is None or self.queue.catching_up:
            return
        wait_s = self.pace_s() - (time.perf_counter_ns() - started_ns) / 1e9
        if wait_s <= 0:
            return
        self.n_paced += 1
        self.pacing = True
        try:
            self._stop.wait(wait_s)
        finally:
            self.pacing = False

    def _serve(self, process: Callable[[T], Any]) -> None:
        while not self._stop.is_set():
            got = self.queue.get()
            if got is None:
                break
            work, queued_ns, depth = got
            if isinstance(work, LineWork):
                self._line(work.line)
                continue
            item: T = work
            t0 = time.perf_counter_ns()
            try:
                result = self._process(process, item)
                t1 = self._sink_since_ns = time.perf_counter_ns()
                self.n_processed += 1
                processed = Processed(
                    item=item,
                    result=result,
                    processing_ms=(t1 - t0) / 1e6,
                    queue_wait_ms=(t0 - queued_ns) / 1e6,
                    depth_behind=depth,
                    n_dropped=self.queue.n_dropped,
                    after_pose=self._after_pose,
                )
                try:
                    self._sink(processed)
                finally:
                    processed.complete()  # the work after the poses, where the sink did not ask for it
                self.last_sink_ms = (time.perf_counter_ns() - t1) / 1e6
                self._sink_since_ns = 0
            except Exception as exc:  # one bad frame (or a failed publish) must not end the session
                self._sink_since_ns = 0
                self.n_failed += 1
                log.exception("%s: processing or publishing failed", self._thread.name)
                self._on_error(item, exc)
            if self.queue.take_caught_up() and self._on_caught_up is not None:
                self._on_caught_up()
            self._pace(t0)
