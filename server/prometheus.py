"""Prometheus metrics of one server: what is observed where, and the HTTP endpoint that exposes them.

Every :class:`~smarttrack.server.node.ServerNode` has its own :class:`ServerMetrics` on its own
``CollectorRegistry`` (several nodes in one process, as in the tests, never share a time series);
``smart-server --metrics-port`` serves it with ``prometheus_client``'s HTTP server (:class:`MetricsServer`).

Observations are made where the numbers already exist, on the thread that has them:

- Zenoh callback threads (:class:`~smarttrack.server.ingest.Ingest`): lines received and malformed;
- the dispatcher (a session's frame assembly): lines missing and duplicate per assembled frame, frames
  dropped by the worker queue;
- the worker (the node's sink, after the pose is handed to Zenoh): frames processed, the frame latency,
  the stage times and the devices of the pose.

Label children are looked up once per (scanner, plane[, stage]) and kept, so an observation is the
``prometheus_client`` update alone (a lock per value). Active sessions and device counts are read when
scraped. Scanner labels are bounded (:data:`MAX_SCANNER_LABELS`; beyond it ``_other``) because scanner ids
come from the network.

Units are Prometheus base units: seconds, bytes.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, ProcessCollector, start_http_server
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

from smarttrack.pipelines.frame import Frame
from smarttrack.protocol.messages import DeviceState

from .worker import Processed

log = logging.getLogger(__name__)

NAMESPACE = "smarttrack"
MAX_SCANNER_LABELS = 256  # as many scanner namespaces as a node declares publishers for
OTHER_SCANNER = "_other"
# Last line in -> pose out: ~10 ms on the paper's protocol, up to seconds when frames queue (catch-up).
LATENCY_BUCKETS_S = (
    0.002,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.075,
    0.1,
    0.15,
    0.2,
    0.3,
    0.5,
    1.0,
    2.0,
    5.0,
    float("inf"),
)
# One stage: 0.06 ms (queue wait) to ~10 ms (phase correlation) measured, 200 ms on a loaded machine.
STAGE_BUCKETS_S = (
    0.0005,
    0.001,
    0.002,
    0.003,
    0.005,
    0.0075,
    0.01,
    0.015,
    0.02,
    0.03,
    0.05,
    0.075,
    0.1,
    0.2,
    float("inf"),
)
QUEUE_WAIT_STAGE = "queue_wait"  # the server's own stage in stage_ms: queued -> taken by the worker


class ServerMetrics:
    """The metrics of one server on a registry of its own.

    Parameters
    ----------
    registry : CollectorRegistry, optional
        Where to register; a new one by default.
    process : bool
        Also register the process collector (``process_resident_memory_bytes``, CPU seconds, open fds).

    Attributes
    ----------
    registry : CollectorRegistry
        What :class:`MetricsServer` exposes.
    """

    def __init__(self, registry: CollectorRegistry | None = None, process: bool = True):
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry

        def counter(name: str, documentation: str, labels: list[str]) -> Counter:
            return Counter(name, documentation, labels, namespace=NAMESPACE, registry=r)

        self.lines_received = counter(
            "lines_received", "Samples received on the lines key (every one, malformed too)", ["scanner"]
        )
        self.lines_malformed = counter(
            "lines_malformed", "Samples on the lines key that are not a valid ReadoutLine", ["scanner"]
        )
        self.lines_missing = counter("lines_missing", "Lines an assembled frame lacks", ["scanner", "plane"])
        self.lines_duplicate = counter(
            "lines_duplicate", "Lines that arrived a second time for their frame", ["scanner", "plane"]
        )
        self.frames_processed = counter(
            "frames_processed", "Frames processed and posed (PoseFrame handed to Zenoh)", ["scanner", "plane"]
        )
        self.frames_dropped = counter(
            "frames_dropped",
            "Frames dropped by the worker queue (latest-frame-wins or catch-up bounds)",
            ["scanner", "plane"],
        )
        self.frame_latency = Histogram(
            "frame_latency_seconds",
            "Server latency per frame: receive time of its last line -> pose handed to Zenoh",
            ["scanner", "plane"],
            namespace=NAMESPACE,
            registry=r,
            buckets=LATENCY_BUCKETS_S,
        )
        self.stage_duration = Histogram(
            "stage_duration_seconds",
            "Wall time per chain stage and frame (stage queue_wait: queued -> taken)",
            ["scanner", "plane", "stage"],
            namespace=NAMESPACE,
            registry=r,
            buckets=STAGE_BUCKETS_S,
        )
        if process:
            ProcessCollector(registry=r)
        # Label children by scanner id (and plane), created under the lock, then read without it (a dict
        # lookup is atomic under the GIL): the hot path is the lookup and prometheus_client's own update.
        self._lock = threading.Lock()
        self._scanners: set[str] = set()
        self._lines: dict[str, tuple[Any, Any]] = {}
        self._planes: dict[tuple[str, int], _PlaneSeries] = {}
        self._sessions: Callable[[], dict[str, bool]] | None = None
        r.register(_StateCollector(self))

    # ---------------------------------------------------------------------------------- observations
    def line_received(self, scanner: str) -> None:
        """One sample on ``<prefix>/<scanner>/lines`` (Zenoh callback thread)."""
        (self._lines.get(scanner) or self._line_series(scanner))[0].inc()

    def line_malformed(self, scanner: str) -> None:
        """One sample on the lines key that did not decode into a valid line (Zenoh callback thread)."""
        (self._lines.get(scanner) or self._line_series(scanner))[1].inc()

    def frame_assembled(self, scanner: str, frame: Frame, dropped: Frame | None, n_dropped: int = 1) -> None:
        """A frame handed to the worker queue, the (newest) one dropped for it and how many were (dispatcher
        thread); the drops are labelled with ``dropped``'s plane."""
        if frame.lines_missing or frame.lines_duplicate:
            series = self._plane_series(scanner, frame.plane)
            if frame.lines_missing:
                series.lines_missing.inc(frame.lines_missing)
            if frame.lines_duplicate:
                series.lines_duplicate.inc(frame.lines_duplicate)
        if dropped is not None and n_dropped > 0:
            self._plane_series(scanner, dropped.plane).frames_dropped.inc(n_dropped)

    def frame_published(self, scanner: str, p: Processed[Frame], published_ns: int) -> None:
        """A processed frame whose pose went out at ``published_ns`` (worker thread, in the sink)."""
        frame = p.item
        series = self._plane_series(scanner, frame.plane)
        series.frames_processed.inc()
        series.frame_latency.observe(max(0.0, (published_ns - frame.last_line_ns) / 1e9))
        stages = series.stages
        for stage, ms in p.complete().stage_ms.items():  # the stages after the poses too
            (stages.get(stage) or series.stage(stage)).observe(max(0.0, ms / 1e3))
        (stages.get(QUEUE_WAIT_STAGE) or series.stage(QUEUE_WAIT_STAGE)).observe(max(0.0, p.queue_wait_ms / 1e3))
        by_state: dict[str, int] = {}
        for d in p.result.poses:
            by_state[d.state] = by_state.get(d.state, 0) + 1
        series.devices = by_state  # one reference assignment: the scrape reads whole dicts, never a half one

    def watch_sessions(self, sessions: Callable[[], dict[str, bool]]) -> None:
        """Where the scrape reads the scanners and whether each has an active measurement session."""
        self._sessions = sessions

    # --------------------------------------------------------------------------------------- helpers
    def _scanner(self, scanner: str) -> str:
        """The label of ``scanner``: itself while fewer than MAX_SCANNER_LABELS are known, else ``_other``."""
        if scanner in self._scanners or len(self._scanners) < MAX_SCANNER_LABELS:
            self._scanners.add(scanner)
            return scanner
        return OTHER_SCANNER

    def _line_series(self, scanner: str) -> tuple[Any, Any]:
        with self._lock:
            label = self._scanner(scanner)
            pair = (self.lines_received.labels(label), self.lines_malformed.labels(label))
            if label == scanner:  # ids past the bound are not kept: a flood of them must not grow the dict
                self._lines[scanner] = pair
            return pair

    def _plane_series(self, scanner: str, plane: int) -> _PlaneSeries:
        series = self._planes.get((scanner, plane))
        if series is None:
            with self._lock:
                series = self._planes.get((scanner, plane))
                if series is None:
                    series = _PlaneSeries(self, self._scanner(scanner), str(plane))
                    if series.scanner == scanner:
                        self._planes[(scanner, plane)] = series
        return series

    def _collect_state(self) -> Iterator[GaugeMetricFamily]:
        active = dict(self._sessions()) if self._sessions is not None else {}
        sessions = GaugeMetricFamily(
            f"{NAMESPACE}_sessions_active",
            "Measurement sessions configuring, catching up or streaming",
            labels=["scanner"],
        )
        for scanner, is_active in sorted(active.items()):
            sessions.add_metric([scanner], 1.0 if is_active else 0.0)
        yield sessions
        devices = GaugeMetricFamily(
            f"{NAMESPACE}_tracked_devices",
            "Devices in the latest posed frame, by tracker state (0 once the session ended)",
            labels=["scanner", "plane", "state"],
        )
        for (scanner, _), series in sorted(self._planes.copy().items()):
            if series.devices is None:
                continue
            by_state = series.devices if active.get(scanner, False) else {}
            for state in DeviceState.ALL:
                devices.add_metric([scanner, series.plane, state], float(by_state.get(state, 0)))
        yield devices


class _PlaneSeries:
    """The label children of one (scanner, plane), looked up once, and the devices of its latest frame."""

    def __init__(self, m: ServerMetrics, scanner: str, plane: str):
        self._m = m
        self.scanner = scanner
        self.plane = plane
        self.lines_missing = m.lines_missing.labels(scanner, plane)
        self.lines_duplicate = m.lines_duplicate.labels(scanner, plane)
        self.frames_processed = m.frames_processed.labels(scanner, plane)
        self.frames_dropped = m.frames_dropped.labels(scanner, plane)
        self.frame_latency = m.frame_latency.labels(scanner, plane)
        self.stages: dict[str, Any] = {}
        self.devices: dict[str, int] | None = None

    def stage(self, name: str) -> Any:
        child = self._m.stage_duration.labels(self.scanner, self.plane, name)
        self.stages[name] = child
        return child


class _StateCollector(Collector):
    """Gauges read at scrape time: active sessions per scanner, devices per state."""

    def __init__(self, metrics: ServerMetrics):
        self._metrics = metrics

    def collect(self) -> Iterator[GaugeMetricFamily]:
        return self._metrics._collect_state()

    def describe(self) -> list:
        return []  # names known only when scraped; registering never collects


class MetricsServer:
    """``prometheus_client``'s HTTP server for one registry, on a thread of its own.

    Parameters
    ----------
    registry : CollectorRegistry
        What ``GET /metrics`` (any path) returns, in the Prometheus text format.
    host : str
        Address to bind (``127.0.0.1``: this host only; ``0.0.0.0`` in a container).
    port : int
        TCP port (0: any free one, see :attr:`port`).

    Raises
    ------
    OSError
        The address cannot be bound (port in use, unknown host).
    """

    def __init__(self, registry: CollectorRegistry, host: str = "127.0.0.1", port: int = 9464):
        self._httpd, self._thread = start_http_server(port, addr=host, registry=registry)
        self.host = host
        self.port = int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/metrics"

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop serving and release the port."""
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout_s)
