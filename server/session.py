"""Per-scanner measurement sessions: the connection phases of a scanner as a small state machine.

A scanner namespace is *waiting for header* until a SequenceHeader arrives; lines of a measurement whose
header has not been seen yet are held (bounded) and counted. A header starts a
:class:`MeasurementSession`, which is *configuring* while its worker thread builds the pipeline (lines are
buffered, bounded), then *streaming* (lines -> FrameAssembler -> worker queue), then *ended* (its
ACQ_LAST_IN_MEASUREMENT line, a new header on the scanner, or server shutdown) or *failed* (the pipeline
could not be configured for this header). A new ``measurement_uid``, or a changed header under the same
uid, ends the current session and starts a new one.

Tracking starts at the first *full* frame: a server that joins mid-measurement skips lines until a frame
starts (a line flagged ACQ_FIRST_IN_REPETITION, or the first echo of the first profile of a frame).

Everything here runs on the dispatcher thread except what the worker thread calls back; no Zenoh here.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.frame import Frame
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import AcqFlag, Level, ReadoutLine, SequenceHeader

from .events import EventLog
from .metrics import Counters, LatencyWindow
from .worker import Processed, Worker

log = logging.getLogger(__name__)


class State:
    WAITING_FOR_HEADER = "waiting_for_header"
    CONFIGURING = "configuring"
    STREAMING = "streaming"
    ENDED = "ended"
    FAILED = "failed"


@dataclass(frozen=True)
class SessionSettings:
    """Bounds of one server's sessions.

    Attributes
    ----------
    max_queued_frames : int
        Depth of the latest-frame-wins queue in front of the pipeline.
    max_buffered_lines : int
        Lines kept while the pipeline is being configured, and per scanner while its header is unknown.
    idle_flush_s : float
        An open frame that gets no line for this long is completed as it is (the stream stalled).
    history : int
        Ended sessions kept for the status queryable.
    """

    max_queued_frames: int = 2
    max_buffered_lines: int = 4096
    idle_flush_s: float = 1.0
    history: int = 16

    def __post_init__(self) -> None:
        if self.max_queued_frames < 1 or self.max_buffered_lines < 1 or self.idle_flush_s <= 0 or self.history < 0:
            raise ValueError(f"invalid session settings: {self}")


# A processor factory builds (on the worker thread) the function that turns a Frame into a result.
ProcessorFactory = Callable[[SequenceHeader], Callable[[Frame], Any]]
# A sink factory gives (on the dispatcher thread) the function that publishes a session's results.
SinkFactory = Callable[["MeasurementSession"], Callable[[Processed[Frame]], None]]


def is_frame_start(line: ReadoutLine, header: SequenceHeader) -> bool:
    """True if ``line`` is the first one a scanner acquires of its frame."""
    if line.has(AcqFlag.FIRST_IN_REPETITION):
        return True
    first_profile = (line.idx.repetition % header.acceleration) * header.profiles_per_frame
    return line.idx.kspace_encode_step_1 == first_profile and line.idx.contrast == 0


class MeasurementSession:
    """One (scanner, measurement_uid): assembler, worker and counters.

    Parameters
    ----------
    scanner : str
        Scanner id (the key chunk).
    header : SequenceHeader
        The measurement's header.
    make_processor : ProcessorFactory
        Called on the worker thread with ``header``; returns ``process(frame) -> result``.
    make_sink : SinkFactory
        Called once here; returns the function the worker calls with each processed frame.
    events : EventLog
        Where this session reports.
    settings : SessionSettings
        Queue and buffer bounds.
    """

    def __init__(self, scanner: str, header: SequenceHeader, make_processor: ProcessorFactory,
                 make_sink: SinkFactory, events: EventLog, settings: SessionSettings):
        self.scanner = scanner
        self.header = header
        self.events = events
        self.settings = settings
        self.state = State.CONFIGURING
        self.counters = Counters()
        self.latency_ms = LatencyWindow()
        self.assembler = FrameAssembler(header)
        self.started_unix_s = time.time()
        self.configure_s: float | None = None
        self.failure: str | None = None
        self.end_reason: str | None = None
        self._t0 = time.perf_counter()
        self._buffer: deque[tuple[ReadoutLine, int]] = deque()
        self._gate_open = False
        self._last_line_perf = time.perf_counter()
        self._ready = threading.Event()
        self._failed = threading.Event()
        sink = make_sink(self)
        self.worker: Worker[Frame] = Worker(
            name=f"pipeline-{scanner}-{header.measurement_uid}",
            configure=lambda: make_processor(header),
            sink=self._counting(sink),
            on_ready=self._ready.set,
            on_failure=self._on_failure,
            on_error=self._on_error,
            capacity=settings.max_queued_frames,
        )

    @property
    def measurement_uid(self) -> str:
        return self.header.measurement_uid

    def start(self) -> None:
        self.worker.start()

    # ------------------------------------------------------------------------------ dispatcher thread
    def add_line(self, line: ReadoutLine, received_ns: int) -> None:
        """Take one line of this measurement (its uid was checked by the caller)."""
        self._last_line_perf = time.perf_counter()
        if self.state == State.CONFIGURING:
            if len(self._buffer) >= self.settings.max_buffered_lines:
                self._buffer.popleft()
                self.counters.add("lines_dropped_configuring")
                self.events.emit(self.scanner, Level.WARNING, "configure_buffer_full",
                                 f"pipeline still configuring; buffer of {self.settings.max_buffered_lines} lines "
                                 f"full, oldest lines discarded", measurement_uid=self.measurement_uid)
            self._buffer.append((line, received_ns))
            return
        if self.state in (State.ENDED, State.FAILED):
            self.counters.add(f"lines_while_{self.state}")
            return
        self._assemble(line, received_ns)

    def poll(self) -> None:
        """Housekeeping: start streaming once configured, complete a stalled frame."""
        if self.state == State.CONFIGURING:
            if self._failed.is_set():
                self.state = State.FAILED
                self.counters.add("lines_dropped_configuring", len(self._buffer))
                self._buffer.clear()
            elif self._ready.is_set():
                self.configure_s = time.perf_counter() - self._t0
                self.state = State.STREAMING
                self.events.emit(self.scanner, Level.INFO, "session_streaming",
                                 f"pipeline configured in {self.configure_s:.2f} s; tracking",
                                 measurement_uid=self.measurement_uid, buffered_lines=len(self._buffer))
                while self._buffer:
                    self._assemble(*self._buffer.popleft())
        if self.state == State.STREAMING and self.assembler.open_frame is not None:
            if time.perf_counter() - self._last_line_perf > self.settings.idle_flush_s:
                for frame in self.assembler.flush():
                    self._submit(frame)

    def end(self, reason: str) -> None:
        """Complete the open frame, let the worker finish its queue, and stop taking lines."""
        if self.state in (State.ENDED, State.FAILED):
            return
        if self.state == State.STREAMING:
            for frame in self.assembler.flush():
                self._submit(frame)
        else:
            self.counters.add("lines_dropped_configuring", len(self._buffer))
            self._buffer.clear()
        self.state = State.ENDED
        self.end_reason = reason
        self.worker.finish()
        self.events.emit(self.scanner, Level.INFO, "session_ended", f"measurement ended ({reason})",
                         measurement_uid=self.measurement_uid, reason=reason)

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Server shutdown: end, drop waiting frames, wait for the worker; True if it stopped in time."""
        self.end("shutdown")
        self.worker.stop()
        return self.worker.join(timeout_s)

    def summary(self) -> dict[str, Any]:
        """JSON-like state for the status queryable."""
        c = self.counters.snapshot()
        c.update({f"assembler_{k}": int(v) for k, v in self.assembler.counters.items()})
        latency = {k: (None if v != v else v) for k, v in self.latency_ms.summary().items()}  # NaN -> None
        return {
            "scanner": self.scanner,
            "measurement_uid": self.measurement_uid,
            "state": self.state,
            "started_unix_s": self.started_unix_s,
            "configure_s": self.configure_s,
            "failure": self.failure,
            "end_reason": self.end_reason,
            "queue_depth": len(self.worker.queue),
            "frames_dropped": self.worker.queue.n_dropped,
            "frames_processed": self.worker.n_processed,
            "frames_failed": self.worker.n_failed,
            "counters": c,
            "latency_ms": latency,
        }

    def _assemble(self, line: ReadoutLine, received_ns: int) -> None:
        if not self._gate_open:
            if not is_frame_start(line, self.header):
                self.counters.add("lines_before_first_frame")
                return
            self._gate_open = True
        try:
            frames = self.assembler.add(line, received_ns)
        except ProtocolError as exc:
            self.events.emit(self.scanner, Level.WARNING, "line_rejected", str(exc),
                             measurement_uid=self.measurement_uid, field=exc.field,
                             repetition=line.idx.repetition, plane=line.idx.slice)
            return
        for frame in frames:
            self._submit(frame)
        if line.has(AcqFlag.LAST_IN_MEASUREMENT):
            self.end("last_in_measurement")

    def _submit(self, frame: Frame) -> None:
        if not frame.complete:
            self.events.emit(self.scanner, Level.WARNING, "lines_missing",
                             f"frame {frame.frame} plane {frame.plane}: {frame.lines_missing} of "
                             f"{frame.lines_expected} lines missing", measurement_uid=self.measurement_uid,
                             frame=frame.frame, plane=frame.plane, lines_missing=frame.lines_missing)
        if frame.lines_duplicate:
            self.events.emit(self.scanner, Level.WARNING, "lines_duplicate",
                             f"frame {frame.frame} plane {frame.plane}: {frame.lines_duplicate} duplicate lines",
                             measurement_uid=self.measurement_uid, frame=frame.frame, plane=frame.plane)
        dropped = self.worker.submit(frame)
        if dropped is not None:
            self.events.emit(self.scanner, Level.WARNING, "frame_dropped",
                             f"pipeline behind: dropped frame {dropped.frame} plane {dropped.plane} "
                             f"(latest frame wins)", measurement_uid=self.measurement_uid,
                             frame=dropped.frame, plane=dropped.plane, frames_dropped=self.worker.queue.n_dropped)

    # ---------------------------------------------------------------------------------- worker thread
    def _counting(self, sink: Callable[[Processed[Frame]], None]) -> Callable[[Processed[Frame]], None]:
        def counted(p: Processed[Frame]) -> None:
            sink(p)
            self.counters.add("frames_published")
        return counted

    def _on_failure(self, exc: BaseException) -> None:
        self.failure = f"{type(exc).__name__}: {exc}"
        self.events.emit(self.scanner, Level.ERROR, "configure_failed",
                         f"cannot serve measurement {self.measurement_uid}: {self.failure}",
                         measurement_uid=self.measurement_uid)
        self._failed.set()

    def _on_error(self, frame: Frame, exc: BaseException) -> None:
        self.events.emit(self.scanner, Level.ERROR, "frame_failed",
                         f"frame {frame.frame} plane {frame.plane}: {type(exc).__name__}: {exc}",
                         measurement_uid=self.measurement_uid, frame=frame.frame, plane=frame.plane)


class SessionManager:
    """Routes decoded messages of every scanner to its current MeasurementSession.

    Parameters
    ----------
    make_processor, make_sink : factories
        See :class:`MeasurementSession`.
    events : EventLog
        Shared event queue.
    settings : SessionSettings
        Bounds.
    """

    def __init__(self, make_processor: ProcessorFactory, make_sink: SinkFactory, events: EventLog,
                 settings: SessionSettings | None = None):
        self.make_processor = make_processor
        self.make_sink = make_sink
        self.events = events
        self.settings = settings or SessionSettings()
        self.counters = Counters()
        self.current: dict[str, MeasurementSession] = {}
        self._waiting: dict[str, deque[tuple[ReadoutLine, int]]] = {}
        self._ended: deque[MeasurementSession] = deque(maxlen=self.settings.history)
        self._retiring: list[MeasurementSession] = []

    def on_header(self, scanner: str, header: SequenceHeader) -> MeasurementSession | None:
        """Start a session for ``header`` unless it is the one already running; return the new one."""
        cur = self.current.get(scanner)
        if cur is not None and cur.state in (State.CONFIGURING, State.STREAMING) and cur.header == header:
            self.counters.add("headers_repeated")
            return None
        if cur is not None:
            reason = ("new_measurement" if cur.measurement_uid != header.measurement_uid else "header_changed")
            cur.end(reason)
            self._retire(cur)
        session = MeasurementSession(scanner, header, self.make_processor, self.make_sink, self.events,
                                     self.settings)
        self.current[scanner] = session
        self.counters.add("sessions_started")
        self.events.emit(scanner, Level.INFO, "session_started",
                         f"header of measurement {header.measurement_uid}: configuring the pipeline",
                         measurement_uid=header.measurement_uid, n_planes=len(header.planes),
                         n_echoes=header.n_echoes, matrix=f"{header.matrix[0]}x{header.matrix[1]}")
        session.start()
        held = self._waiting.pop(scanner, deque())
        for line, received_ns in held:
            if line.measurement_uid == header.measurement_uid:
                session.add_line(line, received_ns)
            else:
                self.counters.add("lines_without_header")
        return session

    def on_line(self, scanner: str, line: ReadoutLine, received_ns: int) -> None:
        cur = self.current.get(scanner)
        if cur is not None and cur.measurement_uid == line.measurement_uid:
            cur.add_line(line, received_ns)
            return
        # No header for this measurement yet (late joiner before its history reply, or a scanner that sends
        # lines first): hold a bounded number, count the rest.
        held = self._waiting.setdefault(scanner, deque())
        if not held or held[-1][0].measurement_uid != line.measurement_uid:
            self.events.emit(scanner, Level.WARNING, "waiting_for_header",
                             f"lines of measurement {line.measurement_uid} but no header for it yet; holding "
                             f"up to {self.settings.max_buffered_lines} lines", measurement_uid=line.measurement_uid)
        if len(held) >= self.settings.max_buffered_lines:
            held.popleft()
            self.counters.add("lines_without_header")
        held.append((line, received_ns))

    def poll(self) -> None:
        for session in list(self.current.values()):
            session.poll()
        still = []
        for s in self._retiring:
            if s.worker.alive:
                still.append(s)
            else:
                self._ended.append(s)
        self._retiring = still

    def close(self, timeout_s: float = 5.0) -> None:
        for session in list(self.current.values()) + self._retiring:
            if not session.stop(timeout_s):
                log.warning("worker of %s/%s did not stop within %.1f s", session.scanner,
                            session.measurement_uid, timeout_s)

    def state_of(self, scanner: str) -> str:
        cur = self.current.get(scanner)
        return cur.state if cur is not None else State.WAITING_FOR_HEADER

    def summaries(self) -> list[dict[str, Any]]:
        """Status of current, finishing and recently ended sessions, plus scanners still waiting for a header."""
        out = [s.summary() for s in self._ended]
        out += [s.summary() for s in self._retiring]
        out += [s.summary() for s in self.current.values()]
        for scanner, held in self._waiting.items():
            if held and scanner not in self.current:
                out.append({"scanner": scanner, "measurement_uid": held[-1][0].measurement_uid,
                            "state": State.WAITING_FOR_HEADER, "held_lines": len(held)})
        return out

    def _retire(self, session: MeasurementSession) -> None:
        self._retiring.append(session)
