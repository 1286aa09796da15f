"""Counters, per-frame latency and the FrameMetrics message.

Server latency of a frame = receive time of its last line -> the moment its PoseFrame is handed to Zenoh
(both ``time.time_ns()`` of the server host). The end-to-end latency a navigation client sees adds the
scanner -> server transport and is measured by ``smart-client soak``.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from collections.abc import Iterable, Mapping

import numpy as np

from smarttrack.pipelines.frame import Frame
from smarttrack.protocol.messages import FrameMetrics

NS_PER_MS = 1_000_000


class Counters:
    """A thread-safe ``collections.Counter`` of named event counts."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: Counter[str] = Counter()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def update(self, counts: Mapping[str, int]) -> None:
        with self._lock:
            self._c.update(counts)

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self._c[name]

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {k: int(v) for k, v in sorted(self._c.items())}


def percentiles_ms(values_ms: Iterable[float], qs: tuple[float, ...] = (50.0, 99.0)) -> dict[str, float]:
    """``{"p50": .., "p99": .., "max": .., "mean": .., "n": ..}`` of latencies in ms (NaN when empty)."""
    a = np.asarray(list(values_ms), dtype=np.float64)
    out: dict[str, float] = {"n": int(a.size)}
    if a.size == 0:
        out.update({f"p{q:g}": float("nan") for q in qs})
        out.update(max=float("nan"), mean=float("nan"))
        return out
    out.update({f"p{q:g}": float(np.percentile(a, q)) for q in qs})
    out.update(max=float(a.max()), mean=float(a.mean()))
    return out


class LatencyWindow:
    """The last ``capacity`` per-frame latencies (ms) of one session, for the status queryable."""

    def __init__(self, capacity: int = 1000):
        self._lock = threading.Lock()
        self._ms: deque[float] = deque(maxlen=capacity)

    def add(self, ms: float) -> None:
        with self._lock:
            self._ms.append(float(ms))

    def summary(self) -> dict[str, float]:
        with self._lock:
            values = list(self._ms)
        return percentiles_ms(values)


def frame_metrics(
    frame: Frame, stage_ms: Mapping[str, float], published_ns: int, queue_depth: int, frames_dropped: int
) -> FrameMetrics:
    """The FrameMetrics message of one processed frame.

    Parameters
    ----------
    frame : Frame
        The assembled frame (its line counts and receive times).
    stage_ms : mapping of str to float
        Wall time per pipeline stage in ms, plus the server's own ``queue_wait``.
    published_ns : int
        ``time.time_ns()`` at which the frame's PoseFrame was published.
    queue_depth : int
        Frames waiting behind this one when it was taken from the worker queue.
    frames_dropped : int
        Frames of this session dropped so far by latest-frame-wins.
    """
    return FrameMetrics(
        measurement_uid=frame.measurement_uid,
        frame=frame.frame,
        plane=frame.plane,
        lines_expected=frame.lines_expected,
        lines_received=frame.lines_received,
        lines_missing=frame.lines_missing,
        lines_duplicate=frame.lines_duplicate,
        first_line_ns=frame.first_line_ns,
        last_line_ns=frame.last_line_ns,
        published_ns=published_ns,
        stage_ms={k: max(0.0, float(v)) for k, v in stage_ms.items()},
        queue_depth=queue_depth,
        frames_dropped=frames_dropped,
    )
