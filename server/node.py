"""The server node: wires one Zenoh session to ingest, sessions, workers and publishers.

Threads and what they may do:

- Zenoh callback threads: :class:`~smarttrack.server.ingest.Ingest` only (decode, validate, enqueue).
- the *dispatcher* thread (here): drains the ingest FIFO into the per-scanner sessions, publishes queued
  events, takes a status snapshot when the status thread asks for one, and does housekeeping. It never
  runs the pipeline, never encodes or sends a status reply.
- one *worker* thread per measurement session: configures its Pipeline, processes frames, publishes poses
  and metrics; one *image* thread per scanner puts its images (latest wins, :mod:`.publish`).
- the *status* thread (:class:`~smarttrack.server.status.StatusService`): answers status queries from the
  dispatcher's snapshot, rate-limited.
- the *consumers* thread (:class:`~smarttrack.server.consumers.ConsumerMonitor`): names subscribers that
  do not read.

Keys (``<prefix>/<scanner>/...``, scanner may be ``*``): subscribes ``lines`` and ``header`` (an
AdvancedSubscriber with history, so a server started mid-measurement gets the header from the scanner's
AdvancedPublisher cache), declares the ``status`` queryable and the ``alive`` liveliness token, and publishes
``poses``, ``metrics``, ``images/<kind>`` and ``events`` per concrete scanner.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import zenoh
from zenoh.ext import HistoryConfig, declare_advanced_subscriber

from smarttrack.pipelines.frame import Frame
from smarttrack.pipelines.result import STALE_AFTER_MS, is_stale
from smarttrack.protocol import keys
from smarttrack.protocol.codec import encode
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import Event, Level, SequenceHeader

from .configure import PipelineFactory
from .consumers import DEFAULT_SEND_QUEUE_KIB, ConsumerMonitor
from .events import EventLog
from .ingest import DEFAULT_CAPACITY_MIB, Inbound, Ingest
from .metrics import Counters
from .prometheus import ServerMetrics
from .publish import ScannerPublishers
from .session import MeasurementSession, ProcessorFactory, SessionManager, SessionSettings, State
from .status import StatusService, StatusSnapshot
from .worker import Processed

log = logging.getLogger(__name__)

# The namespace of the events of scanners that get no publishers of their own (over the bound below): the
# scanner id goes into the event's context. A scanner id of this name is served like any other, its events
# share the key.
SHARED_NAMESPACE = "_server"
_DISPATCH_POLL_S = 0.01
_MAX_BATCH = 512  # inbound messages handled between two housekeeping passes


def pipeline_processor(chain: Any, cache_dir: str | Path | None = None) -> PipelineFactory:
    """The factory that builds a configured :class:`~smarttrack.pipelines.chain.Pipeline` per header, with
    its templates (and density weights) kept under ``cache_dir`` (None: the default cache directory)."""
    return PipelineFactory(chain, cache_dir)


class ServerNode:
    """A running tracking server on an open Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
        Opened by the caller (and closed by it after :meth:`close`).
    make_processor : ProcessorFactory
        ``header -> process(frame)``; normally :func:`pipeline_processor`.
    prefix : str
        Key prefix.
    scanner : str
        Scanner id to serve, or ``*`` for every scanner.
    config : dict
        JSON-like description of what the server runs (reported by the status queryable).
    settings : SessionSettings
        Queue and buffer bounds.
    ingest_capacity : int
        Depth of the FIFO between the Zenoh callbacks and the dispatcher.
    ingest_capacity_mib : float
        The same FIFO's bound in MiB of payload.
    metrics : ServerMetrics, optional
        Prometheus metrics to observe into (a new registry of this node's own by default).
    slow_consumer_kib : int
        A subscriber link holding more than this in its send queue for 1.5 s is a slow consumer.
    """

    def __init__(
        self,
        session: zenoh.Session,
        make_processor: ProcessorFactory,
        prefix: str = keys.DEFAULT_PREFIX,
        scanner: str = "*",
        config: dict[str, Any] | None = None,
        settings: SessionSettings | None = None,
        ingest_capacity: int = 8192,
        ingest_capacity_mib: float = DEFAULT_CAPACITY_MIB,
        metrics: ServerMetrics | None = None,
        slow_consumer_kib: int = DEFAULT_SEND_QUEUE_KIB,
    ):
        if scanner != "*":
            keys.check_chunk(scanner, "scanner id")
        for chunk in prefix.split("/"):
            keys.check_chunk(chunk, "prefix chunk")
        self.session = session
        self.prefix = prefix
        self.scanner = scanner
        self.config = dict(config or {})
        self.counters = Counters()
        self.events = EventLog()
        self.prometheus = metrics if metrics is not None else ServerMetrics()
        self.ingest = Ingest(
            prefix,
            self.counters,
            self.events,
            capacity=ingest_capacity,
            capacity_mib=ingest_capacity_mib,
            metrics=self.prometheus,
        )
        self.manager = SessionManager(make_processor, self._make_sink, self.events, settings)
        self.prometheus.watch_sessions(self._sessions_active)
        self._publishers: dict[str, ScannerPublishers] = {}
        self._publishers_lock = threading.Lock()
        self._shared_events: zenoh.Publisher | None = None  # <prefix>/_server/events, declared when first needed
        self._stop = threading.Event()
        self._started_s = time.monotonic()
        self._dispatcher = threading.Thread(target=self._dispatch, name="dispatcher", daemon=True)
        self._declared: list[Any] = []
        self._header_sub: zenoh.ext.AdvancedSubscriber[None] | None = None
        self._status: StatusService | None = None
        self._consumers: ConsumerMonitor | None = None
        self._slow_consumer_kib = slow_consumer_kib

    # ----------------------------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Declare everything and start the dispatcher; the liveliness token goes last (= ready)."""
        s = self.session
        lines_key = keys.selector("lines", self.prefix, self.scanner)
        header_key = keys.selector("header", self.prefix, self.scanner)
        status_key = keys.selector("status", self.prefix, self.scanner)
        self._declared.append(s.declare_subscriber(lines_key, self.ingest.on_line))
        self._header_sub = declare_advanced_subscriber(
            s, header_key, self.ingest.on_header, history=HistoryConfig(detect_late_publishers=True, max_samples=1)
        )
        # Answered on the status thread from the dispatcher's snapshots: a query flood never delays frames.
        self._status = StatusService(s, status_key, self._status_reply_key, self.counters)
        self._consumers = ConsumerMonitor(
            s, self.counters, self.events, self._scanners_with_outputs, send_queue_kib=self._slow_consumer_kib
        )
        self._consumers.start()
        self._dispatcher.start()
        self._token = s.liveliness().declare_token(keys.selector("alive", self.prefix, self.scanner))
        log.info(
            "serving %s (lines %s, header %s, status %s)",
            self.prefix + "/" + self.scanner,
            lines_key,
            header_key,
            status_key,
        )

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop taking input, finish or stop the workers, publish the last events, undeclare everything.

        The AdvancedSubscriber is undeclared explicitly: one still declared makes ``Session.close`` hang.
        """
        self._token.undeclare()
        for sub in self._declared:
            sub.undeclare()
        self._declared.clear()
        if self._header_sub is not None:
            self._header_sub.undeclare()
            self._header_sub = None
        self._stop.set()
        self._dispatcher.join(timeout_s)
        self.manager.close(timeout_s)
        if self._consumers is not None:
            self._consumers.close()
        self._publish_events()
        if self._status is not None:
            self._status.close()
            self._status = None
        with self._publishers_lock:
            for pubs in self._publishers.values():
                pubs.undeclare()
            self._publishers.clear()
        if self._shared_events is not None:
            self._shared_events.undeclare()
            self._shared_events = None

    @property
    def uptime_s(self) -> float:
        return time.monotonic() - self._started_s

    # ---------------------------------------------------------------------------------- dispatcher
    def _dispatch(self) -> None:
        fifo = self.ingest.fifo
        while not self._stop.is_set():
            try:
                item = fifo.get(timeout=_DISPATCH_POLL_S)
            except queue.Empty:
                item = None
            n = 0
            while item is not None:
                self._handle(item)
                n += 1
                if n >= _MAX_BATCH:
                    break
                try:
                    item = fifo.get_nowait()
                except queue.Empty:
                    item = None
            try:
                self.manager.poll()
                self._publish_events()
                self._provide_status()
            except Exception:  # housekeeping must never end the dispatcher
                self.counters.add("dispatcher_errors")
                log.exception("dispatcher housekeeping failed")

    def _handle(self, item: Inbound) -> None:
        try:
            if isinstance(item.message, SequenceHeader):
                self.counters.add("headers_accepted")
                self.manager.on_header(item.scanner, item.message)
            else:
                self.counters.add("lines_accepted")
                self.manager.on_line(item.scanner, item.message, item.received_ns)
        except Exception as exc:  # a bug for one message must not stop the others
            self.counters.add("dispatcher_errors")
            log.exception("dispatching a message of %s failed", item.scanner)
            self.events.emit(item.scanner, Level.ERROR, "dispatch_error", f"{type(exc).__name__}: {exc}")

    def _publishers_for(self, scanner: str) -> ScannerPublishers | None:
        """The publishers of ``scanner``'s namespace; None when ``max_scanners`` namespaces have publishers
        and each of them has a session running (counted, ``namespaces_refused``).

        At most ``max_scanners`` namespaces hold publishers, the bound of the scanner ids with resources: a
        namespace whose scanner has no running session (it ended, was refused, or only sent lines) gives its
        publishers back to make room. The session manager admits at most ``max_scanners`` ids, so a session
        always finds room.
        """
        with self._publishers_lock:
            pubs = self._publishers.get(scanner)
            if pubs is None:
                limit = self.manager.settings.max_scanners
                if len(self._publishers) >= limit:
                    running = {s.scanner for s in self.manager.active_sessions()}
                    for idle in [k for k in self._publishers if k not in running][: len(self._publishers) - limit + 1]:
                        self._publishers.pop(idle).undeclare()
                        self.counters.add("namespaces_released")
                if len(self._publishers) >= limit:
                    self.counters.add("namespaces_refused")
                    return None
                pubs = ScannerPublishers(self.session, ScannerKeys(self.prefix, scanner), self.counters)
                self._publishers[scanner] = pubs
            return pubs

    def _make_sink(self, session: MeasurementSession) -> Callable[[Processed[Frame]], None]:
        pubs = self._publishers_for(session.scanner)
        if pubs is None:
            raise RuntimeError(
                f"{self.manager.settings.max_scanners} scanner namespaces have running sessions; "
                f"not serving {session.scanner!r}"
            )

        session.on_frame = partial(self.prometheus.frame_assembled, session.scanner)
        session.on_busy = pubs.pose_pending

        def sink(p: Processed[Frame]) -> None:
            published_ns = pubs.publish_frame(p)
            session.latency_ms.add((published_ns - p.item.last_line_ns) / 1e6)
            self.prometheus.frame_published(session.scanner, p, published_ns)
            if is_stale(p.item.last_line_ns, published_ns, STALE_AFTER_MS):
                # Published with stale = true (pipelines.result.pose_frame); counted and said.
                session.counters.add("frames_stale")
                self.events.emit(
                    session.scanner,
                    Level.WARNING,
                    "frame_stale",
                    f"frame {p.item.frame} published {(published_ns - p.item.last_line_ns) / 1e6:.0f} ms "
                    "after its last line: marked stale",
                    measurement_uid=session.measurement_uid,
                    frame=p.item.frame,
                    plane=p.item.plane,
                )
            for event in p.complete().events:
                self.events.add(session.scanner, event)

        return sink

    def _sessions_active(self) -> dict[str, bool]:
        """Scanner -> whether its current session is active (read by a metrics scrape, off the dispatcher)."""
        return {scanner: s.state in State.ACTIVE for scanner, s in list(self.manager.current.items())}

    def _publish_events(self) -> None:
        for scanner, event in self.events.drain():
            pubs = self._publishers_for(scanner)
            if pubs is not None:
                pubs.publish_event(event)
            else:
                self._publish_shared_event(scanner, event)

    def _publish_shared_event(self, scanner: str, event: Event) -> None:
        """An event of a scanner without publishers of its own (refused, over ``max_scanners``): on
        ``<prefix>/_server/events``, its scanner id in the context (``scanner``); counted."""
        if self._shared_events is None:
            self._shared_events = self.session.declare_publisher(
                ScannerKeys(self.prefix, SHARED_NAMESPACE).events,
                encoding=keys.ENCODING,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA,
                express=True,
            )
        self.counters.add("events_shared_namespace")
        self._shared_events.put(encode(dataclasses.replace(event, context={**event.context, "scanner": scanner})))

    def _scanners_with_outputs(self) -> list[str]:
        with self._publishers_lock:
            return list(self._publishers)

    def _provide_status(self) -> None:
        if self._status is not None and self._status.want_snapshot():
            self._status.publish(self._status_snapshot())

    def _status_reply_key(self, asked: str) -> tuple[str, str | None]:
        """The key a status reply goes out on, and the scanner it is about (None: all)."""
        parts = asked.split("/")
        if "*" not in asked and "$" not in asked and len(parts) >= 2:
            return asked, parts[-2]
        return f"{self.prefix}/{self.scanner if self.scanner != '*' else 'server'}/status", None

    def _status_snapshot(self) -> StatusSnapshot:
        """Counters, configuration and sessions now (on the dispatcher, which owns the sessions)."""
        counters = self.counters.snapshot()
        counters.update({f"sessions.{k}": v for k, v in self.manager.counters.snapshot().items()})
        counters.update(
            events_emitted=self.events.n_emitted,
            events_suppressed=self.events.n_suppressed,
            events_overflow=self.events.n_overflow,
            ingest_queue_depth=self.ingest.fifo.qsize(),
        )
        backlog_lines, backlog_mib = self.manager.backlog()
        counters.update(backlog_lines=backlog_lines, backlog_kib=int(backlog_mib * 1024))
        if self._consumers is not None:
            counters.update(slow_consumers_now=self._consumers.n_slow_now)
        config = dict(self.config, prefix=self.prefix, scanner=self.scanner)
        estimator = getattr(self.manager.make_processor, "estimator", None)
        if estimator is not None:
            configure = estimator.snapshot()
            counters.update(cache_hits=configure["cache_hits"], cache_misses=configure["cache_misses"])
            config["configure"] = configure
        return StatusSnapshot(self.uptime_s, config, counters, self.manager.summaries(), time.monotonic())
