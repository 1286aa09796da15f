"""Per-scanner measurement sessions: the connection phases of a scanner as a small state machine.

A scanner namespace is *waiting for header* until a SequenceHeader arrives; lines of a measurement whose
header has not been seen yet are held (bounded) and counted. A header starts a
:class:`MeasurementSession`, which is

- *configuring* while its worker thread builds the pipeline (seconds on a cache miss: the templates are
  simulated). Lines are held in a backlog bounded in lines and bytes; what overflows is counted and
  reported (``configure_buffer_full``), oldest first. Event ``session_configuring`` carries an estimate.
- *catching up* once configured, if lines were held: the backlog is assembled into frames, in order, and
  the worker processes every one of them at full speed (its queue in catch-up mode, no latest-frame-wins),
  while new lines queue behind the backlog. Event ``session_catching_up`` says how many frames.
- *streaming* once the backlog is processed (or at once when there was none): lines -> FrameAssembler ->
  worker queue, latest-frame-wins when the pipeline falls behind. Event ``session_streaming``: ready.
- *ended* (its ACQ_LAST_IN_MEASUREMENT line, a new header on the scanner, or server shutdown) or *failed*
  (the pipeline could not be configured for this header).

A new ``measurement_uid``, or a changed header under the same uid, ends the current session and starts a
new one. Tracking starts at the first *full* frame: a server that joins mid-measurement drops the frame in
progress (the first frame out of the assembler, when it lacks lines; the lines of a frame may arrive in any
order, so no single line marks its start). ACQ_LAST_IN_MEASUREMENT ends the session once every open frame has
completed (whole, or at the idle flush), as reordered lines of the last frame may still follow it.

A header without ``tick_us`` (a spec-only adapter that does not know its scanner's tick) is reported
(``tick_unknown``); the frame assembler infers the tick from the stamps against TR, and its notes become
events (``tick_inferred``, ``tick_mismatch``).

Everything here runs on the dispatcher thread except what the worker thread calls back; no Zenoh here.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from smarttrack.pipelines.assembly import FrameAssembler, LateLine
from smarttrack.pipelines.frame import Frame
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import AcqFlag, Level, ReadoutLine, SequenceHeader

from .configure import ConfigureEstimate
from .events import EventLog
from .metrics import Counters, LatencyWindow
from .worker import Processed, Worker

log = logging.getLogger(__name__)


class State:
    WAITING_FOR_HEADER = "waiting_for_header"
    CONFIGURING = "configuring"
    CATCHING_UP = "catching_up"
    STREAMING = "streaming"
    ENDED = "ended"
    FAILED = "failed"
    ACTIVE = (CONFIGURING, CATCHING_UP, STREAMING)


@dataclass(frozen=True)
class SessionSettings:
    """Bounds of one server's sessions.

    Attributes
    ----------
    max_queued_frames : int
        Depth of the latest-frame-wins queue in front of the pipeline.
    max_buffered_lines : int
        Lines kept while the pipeline is being configured (and while it catches up), and per scanner while
        its header is unknown.
    max_buffered_mib : float
        The same backlogs bounded in MiB of line data; also the bound of the frames a catch-up holds.
    idle_flush_s : float
        An open frame that gets no line for this long is completed as it is (the stream stalled).
    history : int
        Ended sessions kept for the status queryable.
    """

    max_queued_frames: int = 2
    # The paper's protocol sends ~470 lines (2.8 MiB) per second; a cold start that simulates two planes'
    # templates takes ~8 s on the development machine. Both bounds leave a minute of room.
    max_buffered_lines: int = 32768
    max_buffered_mib: float = 256.0
    idle_flush_s: float = 1.0
    history: int = 16

    def __post_init__(self) -> None:
        if (self.max_queued_frames < 1 or self.max_buffered_lines < 1 or not self.max_buffered_mib > 0
                or self.idle_flush_s <= 0 or self.history < 0):
            raise ValueError(f"invalid session settings: {self}")

    @property
    def max_buffered_bytes(self) -> int:
        return int(self.max_buffered_mib * 2**20)


# A held line costs its samples plus the ReadoutLine object, its idx and geometry tuples.
LINE_OVERHEAD_BYTES = 512
# Backlog lines assembled per dispatcher pass while catching up: the dispatcher keeps draining the ingest
# FIFO in between (a 256 MiB backlog at once would hold it for seconds).
BACKLOG_LINES_PER_POLL = 1024


def line_nbytes(line: ReadoutLine) -> int:
    """Bytes a held line takes (its samples, its traj, and the object around them)."""
    return line.data.nbytes + (0 if line.traj is None else line.traj.nbytes) + LINE_OVERHEAD_BYTES


class LineBacklog:
    """Lines held in arrival order, bounded in count and bytes; the oldest go first when full.

    Parameters
    ----------
    max_lines : int
    max_bytes : int
    """

    def __init__(self, max_lines: int, max_bytes: int):
        self.max_lines = max_lines
        self.max_bytes = max_bytes
        self._lines: deque[tuple[ReadoutLine, int, int]] = deque()
        self._frames: Counter[tuple[int, int]] = Counter()
        self.nbytes = 0

    def append(self, line: ReadoutLine, received_ns: int) -> int:
        """Hold ``line``; return how many older lines were discarded to make room."""
        size = line_nbytes(line)
        dropped = 0
        while self._lines and (len(self._lines) >= self.max_lines or self.nbytes + size > self.max_bytes):
            self.popleft()
            dropped += 1
        self._lines.append((line, received_ns, size))
        self._frames[(line.idx.slice, line.idx.repetition)] += 1
        self.nbytes += size
        return dropped

    def popleft(self) -> tuple[ReadoutLine, int]:
        line, received_ns, size = self._lines.popleft()
        self.nbytes -= size
        key = (line.idx.slice, line.idx.repetition)
        self._frames[key] -= 1
        if not self._frames[key]:
            del self._frames[key]
        return line, received_ns

    def clear(self) -> int:
        """Discard everything; return how many lines."""
        n = len(self._lines)
        self._lines.clear()
        self._frames.clear()
        self.nbytes = 0
        return n

    @property
    def n_frames(self) -> int:
        """Frames (plane, repetition) the held lines belong to."""
        return len(self._frames)

    @property
    def mib(self) -> float:
        return self.nbytes / 2**20

    def last_uid(self) -> str | None:
        return self._lines[-1][0].measurement_uid if self._lines else None

    def __len__(self) -> int:
        return len(self._lines)

    def __iter__(self):
        return ((line, received_ns) for line, received_ns, _ in self._lines)


# Levels of the assembler's notes that the session turns into events (pipelines.assembly).
TICK_NOTE_LEVELS = {"tick_inferred": Level.INFO, "tick_mismatch": Level.WARNING}


# A processor factory builds (on the worker thread) the function that turns a Frame into a result.
ProcessorFactory = Callable[[SequenceHeader], Callable[[Frame], Any]]
# A sink factory gives (on the dispatcher thread) the function that publishes a session's results.
SinkFactory = Callable[["MeasurementSession"], Callable[[Processed[Frame]], None]]


class MeasurementSession:
    """One (scanner, measurement_uid): assembler, backlog, worker and counters.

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
    estimate : ConfigureEstimate, optional
        How long configuring should take (reported in ``session_configuring``).
    """

    def __init__(self, scanner: str, header: SequenceHeader, make_processor: ProcessorFactory,
                 make_sink: SinkFactory, events: EventLog, settings: SessionSettings,
                 estimate: ConfigureEstimate | None = None):
        self.scanner = scanner
        self.header = header
        self.events = events
        self.settings = settings
        self.estimate = estimate
        self.state = State.CONFIGURING
        self.counters = Counters()
        self.latency_ms = LatencyWindow()
        self.assembler = FrameAssembler(header)
        self.started_unix_s = time.time()
        self.configure_s: float | None = None
        self.catch_up_frames: int | None = None  # frames of the backlog when configuring ended
        self.catch_up_s: float | None = None  # configured -> last backlog frame processed
        self.tick_us: float | None = header.tick_us
        self.failure: str | None = None
        self.end_reason: str | None = None
        self._t0 = time.perf_counter()
        self._configured_perf: float | None = None
        self._backlog = LineBacklog(settings.max_buffered_lines, settings.max_buffered_bytes)
        self._gate_open = False  # opens with the first frame that leaves the assembler
        self._end_seen = False  # the ACQ_LAST_IN_MEASUREMENT line came
        self._last_line_perf = time.perf_counter()
        self._ready = threading.Event()
        self._failed = threading.Event()
        self._caught_up = threading.Event()
        # Told of every frame handed to the worker queue, the frame dropped for it (if any) and how many were
        # dropped (more than one when a catch-up byte bound needed room); the sink factory may set it (the
        # node's Prometheus counters). Dispatcher thread.
        self.on_frame: Callable[[Frame, Frame | None, int], None] | None = None
        sink = make_sink(self)
        self.worker: Worker[Frame] = Worker(
            name=f"pipeline-{scanner}-{header.measurement_uid}",
            configure=lambda: make_processor(header),
            sink=self._counting(sink),
            on_ready=self._ready.set,
            on_failure=self._on_failure,
            on_error=self._on_error,
            capacity=settings.max_queued_frames,
            on_caught_up=self._caught_up.set,
            size_of=lambda frame: frame.kspace.nbytes,
        )

    @property
    def measurement_uid(self) -> str:
        return self.header.measurement_uid

    @property
    def pipeline_ready(self) -> bool:
        """The worker has configured the pipeline (the session leaves *configuring* at its next poll)."""
        return self._ready.is_set()

    @property
    def backlog(self) -> LineBacklog:
        """Lines held while configuring, and those queued behind them while catching up."""
        return self._backlog

    def start(self) -> None:
        """Report what configuring will take, then configure on the worker thread."""
        context: dict[str, Any] = {"measurement_uid": self.measurement_uid}
        if self.estimate is not None:
            context.update(estimate_s=round(self.estimate.estimate_s, 3), templates=self.estimate.cache,
                           fftw_planned=self.estimate.fftw_planned, estimate_measured=self.estimate.measured)
            what = {"miss": "simulating templates", "hit": "templates cached",
                    "none": "no templates"}[self.estimate.cache]
            message = f"configuring the pipeline ({what}), about {self.estimate.estimate_s:.1f} s"
        else:
            message = "configuring the pipeline"
        self.events.emit(self.scanner, Level.INFO, "session_configuring", message, **context)
        if self.header.tick_us is None:
            self.events.emit(self.scanner, Level.WARNING, "tick_unknown",
                             f"header has no tick_us: frame times wait for the tick inferred from the time stamps "
                             f"against TR {self.header.tr_ms:g} ms", measurement_uid=self.measurement_uid)
        self.worker.start()

    # ------------------------------------------------------------------------------ dispatcher thread
    def add_line(self, line: ReadoutLine, received_ns: int) -> None:
        """Take one line of this measurement (its uid was checked by the caller)."""
        self._last_line_perf = time.perf_counter()
        if self.state == State.CONFIGURING or (self.state == State.CATCHING_UP and self._backlog):
            self._hold(line, received_ns)
            return
        if self.state in (State.ENDED, State.FAILED):
            self.counters.add(f"lines_while_{self.state}")
            return
        self._assemble(line, received_ns)

    def poll(self) -> None:
        """Housekeeping: leave configuring, work off the backlog, start streaming, complete a stalled frame."""
        if self.state == State.CONFIGURING:
            if self._failed.is_set():
                self.state = State.FAILED
                self.counters.add("lines_dropped_configuring", self._backlog.clear())
            elif self._ready.is_set():
                self._configured()
        if self.state == State.CATCHING_UP:
            self._drain_backlog(BACKLOG_LINES_PER_POLL)
            if self.state == State.CATCHING_UP and self._caught_up.is_set():
                self._streaming()
        if self.state in (State.STREAMING, State.CATCHING_UP) and not self._backlog \
                and self.assembler.open_frame is not None:
            if time.perf_counter() - self._last_line_perf > self.settings.idle_flush_s:
                for frame in self.assembler.flush():
                    self._submit_first_whole(frame)
                self._relay_assembler_notes()
                if self._end_seen:
                    self.end("last_in_measurement")

    def end(self, reason: str, drain_backlog: bool = True) -> None:
        """Complete the open frame, let the worker finish its queue, and stop taking lines.

        A configured session assembles the lines it still holds first (``drain_backlog``); the frames
        they make are processed with the rest of the queue.
        """
        if self.state in (State.ENDED, State.FAILED):
            return
        was = self.state
        self.state = State.ENDED
        self.end_reason = reason
        if was == State.CATCHING_UP and drain_backlog:
            while self._backlog:
                self._assemble(*self._backlog.popleft())
        if was in (State.STREAMING, State.CATCHING_UP):
            for frame in self.assembler.flush():
                self._submit_first_whole(frame)
            self._relay_assembler_notes()
        left = self._backlog.clear()
        if left:
            self.counters.add("lines_dropped_configuring" if was == State.CONFIGURING else "lines_while_ended", left)
        if was == State.CATCHING_UP:
            self.worker.queue.backlog_handed_over()
        self.worker.finish()
        self.events.emit(self.scanner, Level.INFO, "session_ended", f"measurement ended ({reason})",
                         measurement_uid=self.measurement_uid, reason=reason)

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Server shutdown: end, drop waiting frames, wait for the worker; True if it stopped in time."""
        self.end("shutdown", drain_backlog=False)
        self.worker.stop()
        return self.worker.join(timeout_s)

    def summary(self) -> dict[str, Any]:
        """JSON-like state for the status queryable."""
        c = self.counters.snapshot()
        c.update({f"assembler_{k}": int(v) for k, v in self.assembler.counters.items()})
        latency = {k: (None if v != v else v) for k, v in self.latency_ms.summary().items()}  # NaN -> None
        queue = self.worker.queue
        return {
            "scanner": self.scanner,
            "measurement_uid": self.measurement_uid,
            "state": self.state,
            "started_unix_s": self.started_unix_s,
            "configure_estimate_s": None if self.estimate is None else self.estimate.estimate_s,
            "templates": None if self.estimate is None else self.estimate.cache,
            "configure_s": self.configure_s,
            "catch_up_frames": self.catch_up_frames,
            "catch_up_s": self.catch_up_s,
            "tick_us": self.tick_us,
            "failure": self.failure,
            "end_reason": self.end_reason,
            "backlog_lines": len(self._backlog),
            "backlog_mib": round(self._backlog.mib, 3),
            "queue_depth": len(queue),
            "queue_mib": round(queue.nbytes / 2**20, 3),
            "queue_catching_up": queue.catching_up,
            "frames_dropped": queue.n_dropped,
            "frames_dropped_catching_up": queue.n_dropped_catching_up,
            "frames_processed": self.worker.n_processed,
            "frames_failed": self.worker.n_failed,
            "counters": c,
            "latency_ms": latency,
        }

    def _hold(self, line: ReadoutLine, received_ns: int) -> None:
        dropped = self._backlog.append(line, received_ns)
        if dropped:
            self.counters.add("lines_dropped_configuring", dropped)
            s = self.settings
            self.events.emit(self.scanner, Level.WARNING, "configure_buffer_full",
                             f"backlog full ({s.max_buffered_lines} lines / {s.max_buffered_mib:g} MiB) while the "
                             f"pipeline is {self.state.replace('_', ' ')}: oldest lines discarded",
                             measurement_uid=self.measurement_uid,
                             lines_dropped=self.counters["lines_dropped_configuring"])

    def _configured(self) -> None:
        now = time.perf_counter()
        self.configure_s = now - self._t0
        self._configured_perf = now
        if not self._backlog:
            self.catch_up_frames = 0
            self._streaming()
            return
        self.catch_up_frames = self._backlog.n_frames
        # Catch-up holds at most what the line backlog could: the frames are those lines, assembled.
        per_frame = max(1, self.header.profiles_per_frame * self.header.n_echoes)
        self.worker.queue.catch_up(max_items=math.ceil(self.settings.max_buffered_lines / per_frame) + 1,
                                   max_bytes=self.settings.max_buffered_bytes)
        self.state = State.CATCHING_UP
        self.events.emit(self.scanner, Level.INFO, "session_catching_up",
                         f"pipeline configured in {self.configure_s:.2f} s; processing the {self.catch_up_frames} "
                         f"frames that arrived meanwhile ({len(self._backlog)} lines, {self._backlog.mib:.1f} MiB) "
                         f"in order", measurement_uid=self.measurement_uid, frames=self.catch_up_frames,
                         lines=len(self._backlog), configure_s=round(self.configure_s, 3))

    def _drain_backlog(self, max_lines: int) -> None:
        for _ in range(max_lines):
            if not self._backlog or self.state != State.CATCHING_UP:
                break
            self._assemble(*self._backlog.popleft())
        if self.state == State.CATCHING_UP and not self._backlog and self.worker.queue.backlog_handed_over():
            self._streaming()

    def _streaming(self) -> None:
        was_catching_up = self.state == State.CATCHING_UP
        self.state = State.STREAMING
        context: dict[str, Any] = {"measurement_uid": self.measurement_uid, "configure_s": round(self.configure_s, 3),
                                   "caught_up_frames": self.catch_up_frames or 0}
        if was_catching_up:
            self.catch_up_s = time.perf_counter() - self._configured_perf
            context["catch_up_s"] = round(self.catch_up_s, 3)
            message = (f"caught up with {self.catch_up_frames} frames in {self.catch_up_s:.2f} s "
                       f"(configured in {self.configure_s:.2f} s); tracking live")
        else:
            message = f"pipeline configured in {self.configure_s:.2f} s; tracking"
        self.events.emit(self.scanner, Level.INFO, "session_streaming", message, **context)

    def _assemble(self, line: ReadoutLine, received_ns: int) -> None:
        if line.has(AcqFlag.LAST_IN_MEASUREMENT):
            self._end_seen = True  # its frame may still miss reordered lines: the end waits for them
        try:
            frames = self.assembler.add(line, received_ns)
        except ProtocolError as exc:
            context = {"measurement_uid": self.measurement_uid, "field": exc.field,
                       "repetition": line.idx.repetition, "plane": line.idx.slice}
            if isinstance(exc, LateLine) and exc.late:  # its frame was processed without it
                self.events.emit(self.scanner, Level.WARNING, "line_late", str(exc), **context)
            else:
                self.events.emit(self.scanner, Level.WARNING, "line_rejected", str(exc), **context)
            frames = []
        self._relay_assembler_notes()
        for frame in frames:
            self._submit_first_whole(frame)
        if self._end_seen and self.assembler.open_frame is None:
            self.end("last_in_measurement", drain_backlog=False)

    def _submit_first_whole(self, frame: Frame) -> None:
        """Submit ``frame``, unless it is the first and lacks lines: the frame in progress when this server
        joined mid-measurement (its lines may arrive in any order, so no single line marks a frame's start)."""
        if not self._gate_open:
            self._gate_open = True
            if not frame.complete:
                self.counters.add("lines_before_first_frame", frame.lines_received)
                return
        self._submit(frame)

    def _relay_assembler_notes(self) -> None:
        """The assembler's notes on the time base (tick inferred, tick against TR) as events."""
        take = getattr(self.assembler, "take_notes", None)
        if take is not None:
            notes = list(take())
        else:
            pending = getattr(self.assembler, "notes", None)
            if not pending:
                return
            notes = list(pending)
            pending.clear()
        for note in notes:
            code = str(note.code)
            context = dict(getattr(note, "context", None) or {})
            if code == "tick_inferred" and isinstance(context.get("tick_us"), int | float):
                self.tick_us = float(context["tick_us"])
            level = getattr(note, "level", None) or TICK_NOTE_LEVELS.get(code, Level.INFO)
            context.setdefault("measurement_uid", self.measurement_uid)
            self.events.emit(self.scanner, level, code, str(note.message), **context)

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
        catching_up = self.worker.queue.catching_up
        n_dropped_before = self.worker.queue.n_dropped
        dropped = self.worker.submit(frame)
        if dropped is not None:
            why = ("catch-up backlog over its bounds" if catching_up else "pipeline behind")
            how = "oldest first" if catching_up else "latest frame wins"
            self.events.emit(self.scanner, Level.WARNING, "frame_dropped",
                             f"{why}: dropped frame {dropped.frame} plane {dropped.plane} ({how})",
                             measurement_uid=self.measurement_uid,
                             frame=dropped.frame, plane=dropped.plane, frames_dropped=self.worker.queue.n_dropped,
                             catching_up=catching_up)
        if self.on_frame is not None:
            self.on_frame(frame, dropped, self.worker.queue.n_dropped - n_dropped_before)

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
        See :class:`MeasurementSession`. A ``make_processor`` with an ``estimate(header)`` method
        (:class:`~smarttrack.server.configure.PipelineFactory`) also says how long configuring will take.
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
        self._waiting: dict[str, LineBacklog] = {}
        self._ended: deque[MeasurementSession] = deque(maxlen=self.settings.history)
        self._retiring: list[MeasurementSession] = []

    def on_header(self, scanner: str, header: SequenceHeader) -> MeasurementSession | None:
        """Start a session for ``header`` unless it is the one already running; return the new one."""
        cur = self.current.get(scanner)
        if cur is not None and cur.state in State.ACTIVE and cur.header == header:
            self.counters.add("headers_repeated")
            return None
        if cur is not None:
            reason = ("new_measurement" if cur.measurement_uid != header.measurement_uid else "header_changed")
            cur.end(reason)
            self._retire(cur)
        session = MeasurementSession(scanner, header, self.make_processor, self.make_sink, self.events,
                                     self.settings, self._estimate(header))
        self.current[scanner] = session
        self.counters.add("sessions_started")
        self.events.emit(scanner, Level.INFO, "session_started",
                         f"header of measurement {header.measurement_uid}: configuring the pipeline",
                         measurement_uid=header.measurement_uid, n_planes=len(header.planes),
                         n_echoes=header.n_echoes, matrix=f"{header.matrix[0]}x{header.matrix[1]}")
        session.start()
        held = self._waiting.pop(scanner, None)
        for line, received_ns in held or ():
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
        held = self._waiting.get(scanner)
        if held is None:
            held = self._waiting[scanner] = LineBacklog(self.settings.max_buffered_lines,
                                                        self.settings.max_buffered_bytes)
        if held.last_uid() != line.measurement_uid:
            self.events.emit(scanner, Level.WARNING, "waiting_for_header",
                             f"lines of measurement {line.measurement_uid} but no header for it yet; holding "
                             f"up to {self.settings.max_buffered_lines} lines / {self.settings.max_buffered_mib:g} "
                             f"MiB", measurement_uid=line.measurement_uid)
        self.counters.add("lines_without_header", held.append(line, received_ns))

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

    def backlog(self) -> tuple[int, float]:
        """Lines and MiB held now, over every scanner (configuring, catching up, or waiting for a header)."""
        lines, mib = 0, 0.0
        for s in self.current.values():
            lines += len(s.backlog)
            mib += s.backlog.mib
        for held in self._waiting.values():
            lines += len(held)
            mib += held.mib
        return lines, mib

    def summaries(self) -> list[dict[str, Any]]:
        """Status of current, finishing and recently ended sessions, plus scanners still waiting for a header."""
        out = [s.summary() for s in self._ended]
        out += [s.summary() for s in self._retiring]
        out += [s.summary() for s in self.current.values()]
        for scanner, held in self._waiting.items():
            if held and scanner not in self.current:
                out.append({"scanner": scanner, "measurement_uid": held.last_uid(),
                            "state": State.WAITING_FOR_HEADER, "held_lines": len(held),
                            "held_mib": round(held.mib, 3)})
        return out

    def _estimate(self, header: SequenceHeader) -> ConfigureEstimate | None:
        estimate = getattr(self.make_processor, "estimate", None)
        if estimate is None:
            return None
        try:
            return estimate(header)
        except Exception:  # an estimate must never keep a session from starting
            log.exception("estimating the configure time failed")
            return None

    def _retire(self, session: MeasurementSession) -> None:
        self._retiring.append(session)
