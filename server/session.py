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
new one. A changed header that keeps the reconstruction (:func:`bridgeable_changes`: TE or flip angle only)
is *bridged*: the running session's pipeline keeps processing the new header's lines while the new one
configures (``session_bridged``), then hands over between two frames (``session_handed_over``); the new
pipeline's tracker resumes the old one's checkpoint. A frame with too few profiles to track
(:meth:`SessionSettings.min_frame_profiles`) is counted and not processed (``frame_too_sparse``).
Tracking starts at the first *full* frame: a server that joins mid-measurement drops the frame in
progress (the first frame out of the assembler, when it lacks lines; the lines of a frame may arrive in any
order, so no single line marks its start). ACQ_LAST_IN_MEASUREMENT ends the session once every open frame has
completed (whole, or at the idle flush), as reordered lines of the last frame may still follow it.

A header without ``tick_us`` (a spec-only adapter that does not know its scanner's tick) is reported
(``tick_unknown``); the frame assembler infers the tick from the stamps against TR, and its notes become
events (``tick_inferred``, ``tick_mismatch``).

Resources are bounded (:class:`SessionSettings`): sessions running at once, scanner ids holding resources,
the MiB of lines held for headers not seen yet (per scanner and over all of them), and the memory and
per-frame compute a header's pipeline would take (:mod:`~smarttrack.server.budget`, estimated from the
shapes before anything is allocated). A header beyond a bound is refused (``session_refused``, naming the
bound). A configured session that gets no line for ``idle_timeout_s`` ends (``session_idle``); held lines
that long without their header are discarded (``waiting_expired``). An ended session leaves only its
summary, and its memory is given back to the system once its worker is done (:mod:`~smarttrack.server.memory`).

Everything here runs on the dispatcher thread except what the worker thread calls back; no Zenoh here.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from smarttrack.pipelines.assembly import FrameAssembler, LateLine
from smarttrack.pipelines.frame import Frame
from smarttrack.protocol.consistency import PlaneRotated, moved_planes
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import AcqFlag, Level, ReadoutLine, SequenceHeader

from .budget import ResourceEstimate, default_memory_budget_mib
from .configure import ConfigureEstimate
from .events import EventLog
from .memory import release_free_memory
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
        Ended sessions whose summaries are kept for the status queryable (summaries only: an ended
        session's pipeline, assembler and worker are freed).
    max_sessions : int
        Sessions configuring or running at once, over every scanner; a header beyond is refused
        (``session_refused``, bound ``max_sessions``).
    max_scanners : int
        Scanner ids with a running session or held lines at once; a header or line of one more is refused
        (bound ``max_scanners``).
    max_waiting_mib : float
        Lines held for headers not seen yet, over every scanner together (the largest backlog loses its
        oldest lines first).
    idle_timeout_s : float
        A configured session that gets no line for this long ends (``session_idle``) and frees its
        pipeline; lines held this long for a header that never came are discarded (``waiting_expired``).
    memory_budget_mib : float
        What the pipelines of all running sessions may take together, by
        :func:`~smarttrack.server.budget.estimate_resources`; a header whose pipeline would exceed it is
        refused before anything is allocated (bound ``memory_budget``).
    max_compute_ratio : float
        The estimated processing time of a frame over the frame time beyond which a header is refused
        (bound ``compute_budget``): at 2, latest-frame-wins would drop every other frame.
    min_frame_profiles_fraction : float
        A frame with fewer profiles than ``max(2, ceil(fraction * profiles_per_frame))``
        (:meth:`min_frame_profiles`) is not sent to the pipeline: counted (``frames_too_sparse``), event
        ``frame_too_sparse``.
    bridge_header_changes : bool
        A changed header under the same uid that keeps the reconstruction (:func:`bridgeable_changes`) is
        served by the running pipeline until its own is configured (``session_bridged``); False: its lines
        wait in the backlog like those of any new header.
    max_shared_speed : float
        While another scanner's session is streaming (a line within ``STREAMING_S``), a session's worker
        starts a frame no sooner than the frame's
        acquisition time over this after its last one: a stream faster than real time (a replay, an
        attacker) then drops its own frames (latest-frame-wins, ``frame_dropped`` names the pacing) instead
        of taking the other scanners' CPU; alone, it gets as many frames as the CPU allows. 0: off.
    """

    max_queued_frames: int = 2
    # The paper's protocol sends ~470 lines (2.8 MiB) per second; a cold start that simulates two planes'
    # templates takes ~8 s on the development machine. Both bounds leave a minute of room.
    max_buffered_lines: int = 32768
    max_buffered_mib: float = 256.0
    idle_flush_s: float = 1.0
    history: int = 16
    # One scanner room runs one measurement at a time; 4 sessions and 16 ids leave room for a few rooms and
    # for a header change (the old session finishes while the new one configures) without letting a stranger
    # build hundreds of pipelines.
    max_sessions: int = 4
    max_scanners: int = 16
    max_waiting_mib: float = 64.0
    idle_timeout_s: float = 120.0
    memory_budget_mib: float = field(default_factory=default_memory_budget_mib)
    max_compute_ratio: float = 2.0
    bridge_header_changes: bool = True
    # A frame with fewer profiles than this fraction of profiles_per_frame (and never fewer than 2, what the
    # tracker's motion model needs) is not processed: an idle flush after a line or two, or the partial frame
    # a join lands in, gives a PC image of streaks, not of devices. Measured (tests/sparse_frames_bench.py,
    # every third frame cut short): the paper protocol's frames with 4 of 12 profiles still gave a `tracking`
    # report 2.1 mm off, 6 of 12 none; the small protocol's 2 of 8 one 3.7 mm off, 3 and 4 of 8 none.
    min_frame_profiles_fraction: float = 0.5
    # A real scanner cannot stream faster than its TR allows; 1.5x leaves room for a burst after a stall.
    max_shared_speed: float = 1.5

    def __post_init__(self) -> None:
        if (
            self.max_queued_frames < 1
            or self.max_buffered_lines < 1
            or not self.max_buffered_mib > 0
            or self.idle_flush_s <= 0
            or self.history < 0
            or self.max_sessions < 1
            or self.max_scanners < 1
            or not self.max_waiting_mib > 0
            or not self.idle_timeout_s > 0
            or not self.memory_budget_mib > 0
            or not self.max_compute_ratio > 0
            or not 0 <= self.min_frame_profiles_fraction <= 1
            or not self.max_shared_speed >= 0
        ):
            raise ValueError(f"invalid session settings: {self}")

    def min_frame_profiles(self, header: SequenceHeader) -> int:
        """Fewest profiles a frame of ``header`` must have to be processed."""
        return max(MIN_FRAME_PROFILES, math.ceil(self.min_frame_profiles_fraction * header.profiles_per_frame))

    @property
    def max_waiting_bytes(self) -> int:
        return int(self.max_waiting_mib * 2**20)

    @property
    def max_buffered_bytes(self) -> int:
        return int(self.max_buffered_mib * 2**20)


# The tracker's motion model needs the angles and times of at least two profiles (pipelines.tracking).
MIN_FRAME_PROFILES = 2
# A held line costs its samples plus the ReadoutLine object, its idx and geometry tuples.
LINE_OVERHEAD_BYTES = 512
# Backlog lines assembled per dispatcher pass while catching up: the dispatcher keeps draining the ingest
# FIFO in between (a 256 MiB backlog at once would hold it for seconds).
BACKLOG_LINES_PER_POLL = 1024
# A frame dropped while the publish in progress (or the last one) took this long was dropped because
# publishing waited for a client (a blocked put), not because the pipeline is slow; the event says so.
BLOCKED_PUBLISH_MS = 50.0
# A session that had a line this recently is streaming: the others' faster-than-real-time frames are paced
# (SessionSettings.max_shared_speed). A session between measurements, or idle until its timeout, is not.
STREAMING_S = 1.0


# Header fields a running pipeline may keep serving across (contrast, not reconstruction shape or geometry):
# the templates were simulated for the old values, so the peaks are a little weaker, never elsewhere.
BRIDGEABLE_FIELDS = ("te_ms", "flip_angle_deg")
# Beyond this TE change the old templates' white-marker phase would differ too much to lean on.
BRIDGE_MAX_TE_CHANGE_MS = 0.5
# Once the new pipeline is ready, the handover waits for the old assembler to be between frames, at most this
# long (then the open frame is completed as it is: the new assembler drops its remainder as a partial frame).
HANDOVER_WAIT_S = 0.25


def bridgeable_changes(old: SequenceHeader, new: SequenceHeader) -> tuple[str, ...] | None:
    """The fields ``new`` changes if the pipeline of ``old`` can reconstruct ``new``'s lines, else None.

    Bridgeable: the same measurement_uid, and the headers differ at most in :data:`BRIDGEABLE_FIELDS`, with
    as many echoes and each TE within :data:`BRIDGE_MAX_TE_CHANGE_MS`. Every other field (matrix, FOV,
    samples, profiles, angles, acceleration, coils, planes and their geometry, timing) must be equal: the old
    pipeline's density weights, NUFFT plans and plane-to-scanner mapping hold only for them.
    """
    if old.measurement_uid != new.measurement_uid or len(old.te_ms) != len(new.te_ms):
        return None
    if any(abs(a - b) > BRIDGE_MAX_TE_CHANGE_MS for a, b in zip(old.te_ms, new.te_ms, strict=True)):
        return None
    if dataclasses.replace(new, **{f: getattr(old, f) for f in BRIDGEABLE_FIELDS}) != old:
        return None
    return tuple(f for f in BRIDGEABLE_FIELDS if getattr(old, f) != getattr(new, f))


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
    bridge : MeasurementSession, optional
        The running session of the previous header of this measurement, whose pipeline processes this
        header's lines while this one configures (:func:`bridgeable_changes` says it can); it ends at the
        handover, and this session starts with the frame after.
    bridge_changes : tuple of str
        The header fields that changed (for the events).
    """

    def __init__(
        self,
        scanner: str,
        header: SequenceHeader,
        make_processor: ProcessorFactory,
        make_sink: SinkFactory,
        events: EventLog,
        settings: SessionSettings,
        estimate: ConfigureEstimate | None = None,
        bridge: MeasurementSession | None = None,
        bridge_changes: tuple[str, ...] = (),
        pace_s: Callable[[], float] | None = None,
    ):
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
        self.last_line_perf = time.perf_counter()  # the last line's arrival (perf_counter s); also read by the manager
        self._ready = threading.Event()
        self._failed = threading.Event()
        self._caught_up = threading.Event()
        self._bridge = bridge
        self._bridge_changes = bridge_changes
        self._bridge_frames0 = 0 if bridge is None else bridge.counters["frames_submitted"]
        self._ready_perf: float | None = None  # when poll first saw the pipeline ready
        self._bridged_frames: set[tuple[int, int]] = set()  # (plane, repetition) with lines of the next header
        # Told of every frame handed to the worker queue, the frame dropped for it (if any) and how many were
        # dropped (more than one when a catch-up byte bound needed room); the sink factory may set it (the
        # node's Prometheus counters). Dispatcher thread.
        self.on_frame: Callable[[Frame, Frame | None, int], None] | None = None
        # Told when the worker starts and ends processing a frame (the sink factory may set it: the node's
        # publishers hold images back while a pose is on its way).
        self.on_busy: Callable[[bool], None] | None = None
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
            on_busy=self.on_busy,
            pace_s=pace_s,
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
            context.update(
                estimate_s=round(self.estimate.estimate_s, 3),
                templates=self.estimate.cache,
                fftw_planned=self.estimate.fftw_planned,
                repeated=self.estimate.repeated,
                estimate_measured=self.estimate.measured,
            )
            what = {"miss": "simulating templates", "hit": "templates cached", "none": "no templates"}[
                self.estimate.cache
            ]
            message = f"configuring the pipeline ({what}), about {self.estimate.estimate_s:.1f} s"
        else:
            message = "configuring the pipeline"
        self.events.emit(self.scanner, Level.INFO, "session_configuring", message, **context)
        if self._bridge is not None:
            self.counters.add("sessions_bridged")
            changed = ", ".join(self._bridge_changes) or "nothing"
            self.events.emit(
                self.scanner,
                Level.WARNING,
                "session_bridged",
                f"header changed ({changed}) but not the reconstruction: the previous pipeline and "
                f"its templates serve the new header's lines until its own pipeline is configured",
                measurement_uid=self.measurement_uid,
                changed=changed,
                **{f"{f}_before": _plain(getattr(self._bridge.header, f)) for f in self._bridge_changes},
                **{f"{f}_after": _plain(getattr(self.header, f)) for f in self._bridge_changes},
            )
        if self.header.tick_us is None:
            self.events.emit(
                self.scanner,
                Level.WARNING,
                "tick_unknown",
                f"header has no tick_us: frame times wait for the tick inferred from the time stamps "
                f"against TR {self.header.tr_ms:g} ms",
                measurement_uid=self.measurement_uid,
            )
        self.worker.start()

    # ------------------------------------------------------------------------------ dispatcher thread
    def add_line(self, line: ReadoutLine, received_ns: int) -> None:
        """Take one line of this measurement (its uid was checked by the caller)."""
        self.last_line_perf = time.perf_counter()
        bridge = self._bridging() if self.state == State.CONFIGURING else None
        if bridge is not None:
            if self._ready.is_set() and bridge.assembler.open_frame is None:
                self._hand_over(bridge)  # between frames: this line starts the first frame of the new pipeline
            else:
                self.counters.add("lines_bridged")
                bridge.add_bridged_line(line, received_ns)
                return
        self.counters.add("lines_taken")  # every line this session's assembler, backlog or counters got
        if self.state == State.CONFIGURING or (self.state == State.CATCHING_UP and self._backlog):
            self._hold(line, received_ns)
            return
        if self.state in (State.ENDED, State.FAILED):
            self.counters.add(f"lines_while_{self.state}")
            return
        self._assemble(line, received_ns)

    def add_bridged_line(self, line: ReadoutLine, received_ns: int) -> None:
        """Take a line of the next header of this measurement, whose session bridges through this one: the
        frame it belongs to is marked ``bridged`` when it is submitted."""
        self._bridged_frames.add((line.idx.slice, line.idx.repetition))
        self.add_line(line, received_ns)

    def poll(self) -> None:
        """Housekeeping: leave configuring, work off the backlog, start streaming, complete a stalled frame."""
        if self.state == State.CONFIGURING:
            bridge = self._bridging()
            if bridge is not None:
                self._poll_bridge(bridge)
            if self._failed.is_set():
                self.state = State.FAILED
                self.counters.add("lines_dropped_configuring", self._backlog.clear())
                if (bridge := self._bridging()) is not None:
                    bridge.end("header_changed")
            elif self._ready.is_set() and self._bridge_done:
                self._configured()
                if self._end_seen and not self._backlog and self.assembler.open_frame is None:
                    self.end("last_in_measurement")
        if self.state == State.CATCHING_UP:
            self._drain_backlog(BACKLOG_LINES_PER_POLL)
            if self.state == State.CATCHING_UP and self._caught_up.is_set():
                self._streaming()
        if (
            self.state in (State.STREAMING, State.CATCHING_UP)
            and not self._backlog
            and self.assembler.open_frame is not None
        ):
            if time.perf_counter() - self.last_line_perf > self.settings.idle_flush_s:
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
        if (bridge := self._bridging()) is not None:
            bridge.end(reason)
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
        self.events.emit(
            self.scanner,
            Level.INFO,
            "session_ended",
            f"measurement ended ({reason})",
            measurement_uid=self.measurement_uid,
            reason=reason,
        )
        self._account_lines()

    def _account_lines(self) -> None:
        """Event ``measurement_lines``: the lines the measurement's frames should have had against those that
        arrived, so a loss before the server (a whole frame whose lines never reached it) is named, not only
        the lines missing in frames that did arrive."""
        account = self.assembler.line_account()
        c = self.assembler.counters
        missing = account["lines_missing"]
        gaps = ", ".join(
            f"plane {pl} frames {a}-{b}" if b > a else f"plane {pl} frame {a}" for pl, a, b in self.assembler.gaps
        )
        self.counters.add("lines_missing_measured", missing)
        self.counters.add("frames_unseen", account["frames_unseen"])
        self.events.emit(
            self.scanner,
            Level.WARNING if missing else Level.INFO,
            "measurement_lines",
            f"measurement {self.measurement_uid}: {self.counters['lines_taken']} lines taken; "
            f"{account['frames_spanned']} frames spanned, {account['lines_expected']} lines expected, "
            f"{missing} missing ({account['lines_missing_in_frames']} in frames that arrived, "
            f"{account['lines_missing_unseen']} of {account['frames_unseen']} frames of which no line arrived"
            + (f": {gaps}" if gaps else "")
            + ")",
            measurement_uid=self.measurement_uid,
            lines_taken=self.counters["lines_taken"],
            lines_duplicate=int(c["lines_duplicate"]),
            lines_stale=int(c["lines_stale"]),
            lines_rejected=int(c["lines_rejected"]),
            lines_not_assembled=sum(
                self.counters[k] for k in ("lines_dropped_configuring", "lines_while_ended", "lines_while_failed")
            ),
            **account,
        )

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
            "lines_discarded_with_frames": queue.n_lines_discarded,
            "lines_shed_behind": queue.n_lines_shed,
            "frames_processed": self.worker.n_processed,
            "frames_failed": self.worker.n_failed,
            "counters": c,
            "latency_ms": latency,
        }

    def _bridging(self) -> MeasurementSession | None:
        """The previous header's session while its pipeline still serves this session's lines, else None."""
        b = self._bridge
        return b if b is not None and b.state in (State.CATCHING_UP, State.STREAMING) else None

    @property
    def _bridge_done(self) -> bool:
        """No bridge, or it ended and its worker has processed its last frame (and saved the tracker state
        this session's pipeline resumes)."""
        return self._bridge is None or (self._bridging() is None and not self._bridge.worker.alive)

    def _poll_bridge(self, bridge: MeasurementSession) -> None:
        bridge.poll()  # its idle flush; the manager polls only current sessions
        if bridge.end_reason == "last_in_measurement":
            self._end_seen = True
        if self._bridging() is None or not self._ready.is_set():
            return
        now = time.perf_counter()
        if self._ready_perf is None:
            self._ready_perf = now
        if bridge.assembler.open_frame is None or now - self._ready_perf > HANDOVER_WAIT_S:
            self._hand_over(bridge)

    def _hand_over(self, bridge: MeasurementSession) -> None:
        """End the bridge (its open frame completes as it is); this session holds lines until its worker is
        done, then catches up from them."""
        frames = bridge.counters["frames_submitted"] - self._bridge_frames0
        open_frame = bridge.assembler.open_frame
        bridge.end("header_changed")
        self.counters.add("frames_bridged", frames)
        self.events.emit(
            self.scanner,
            Level.INFO,
            "session_handed_over",
            f"pipeline of the new header configured; the previous one served {frames} frames "
            f"({self.counters['lines_bridged']} lines) of it meanwhile and hands over"
            + ("" if open_frame is None else f" (frame {open_frame[1]} plane {open_frame[0]} completed as it was)"),
            measurement_uid=self.measurement_uid,
            frames_bridged=frames,
            lines_bridged=self.counters["lines_bridged"],
            changed=", ".join(self._bridge_changes),
        )

    def _hold(self, line: ReadoutLine, received_ns: int) -> None:
        dropped = self._backlog.append(line, received_ns)
        if dropped:
            self.counters.add("lines_dropped_configuring", dropped)
            s = self.settings
            self.events.emit(
                self.scanner,
                Level.WARNING,
                "configure_buffer_full",
                f"backlog full ({s.max_buffered_lines} lines / {s.max_buffered_mib:g} MiB) while the "
                f"pipeline is {self.state.replace('_', ' ')}: oldest lines discarded",
                measurement_uid=self.measurement_uid,
                lines_dropped=self.counters["lines_dropped_configuring"],
            )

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
        self.worker.queue.catch_up(
            max_items=math.ceil(self.settings.max_buffered_lines / per_frame) + 1,
            max_bytes=self.settings.max_buffered_bytes,
        )
        self.state = State.CATCHING_UP
        self.events.emit(
            self.scanner,
            Level.INFO,
            "session_catching_up",
            f"pipeline configured in {self.configure_s:.2f} s; processing the {self.catch_up_frames} "
            f"frames that arrived meanwhile ({len(self._backlog)} lines, {self._backlog.mib:.1f} MiB) "
            f"in order",
            measurement_uid=self.measurement_uid,
            frames=self.catch_up_frames,
            lines=len(self._backlog),
            configure_s=round(self.configure_s, 3),
        )

    def _drain_backlog(self, max_lines: int) -> None:
        for _ in range(max_lines):
            if not self._backlog or self.state != State.CATCHING_UP:
                break
            self._assemble(*self._backlog.popleft())
        if self.state == State.CATCHING_UP and not self._backlog and self.worker.queue.backlog_handed_over():
            self._streaming()

    def _streaming(self) -> None:
        was_catching_up = self.state == State.CATCHING_UP
        configure_s, configured_perf = self.configure_s, self._configured_perf
        assert configure_s is not None and configured_perf is not None  # set by _configured, which comes first
        self.state = State.STREAMING
        context: dict[str, Any] = {
            "measurement_uid": self.measurement_uid,
            "configure_s": round(configure_s, 3),
            "caught_up_frames": self.catch_up_frames or 0,
        }
        if was_catching_up:
            self.catch_up_s = time.perf_counter() - configured_perf
            context["catch_up_s"] = round(self.catch_up_s, 3)
            message = (
                f"caught up with {self.catch_up_frames} frames in {self.catch_up_s:.2f} s "
                f"(configured in {self.configure_s:.2f} s); tracking live"
            )
        else:
            message = f"pipeline configured in {self.configure_s:.2f} s; tracking"
        self.events.emit(self.scanner, Level.INFO, "session_streaming", message, **context)

    def _assemble(self, line: ReadoutLine, received_ns: int) -> None:
        if line.has(AcqFlag.LAST_IN_MEASUREMENT):
            self._end_seen = True  # its frame may still miss reordered lines: the end waits for them
        accepted = self.assembler.counters["lines_accepted"]
        try:
            frames = self.assembler.add(line, received_ns)
        except ProtocolError as exc:
            context: dict[str, Any] = {
                "measurement_uid": self.measurement_uid,
                "field": exc.field,
                "repetition": line.idx.repetition,
                "plane": line.idx.slice,
            }
            if isinstance(exc, LateLine) and exc.late:  # its frame was processed without it
                self.events.emit(self.scanner, Level.WARNING, "line_late", str(exc), **context)
            elif isinstance(exc, PlaneRotated):  # the templates do not cover the new orientation
                self.events.emit(self.scanner, Level.ERROR, "plane_rotated", str(exc), **context)
            else:
                self.events.emit(self.scanner, Level.WARNING, "line_rejected", str(exc), **context)
            frames = []
        self._relay_assembler_notes()
        # The pipeline's per-line work, on the worker thread in queue order: a line before its own frame, after
        # any older frame it completed (whose tracker update its frame's motion compensation uses).
        per_line = self.worker.on_line is not None and self.assembler.counters["lines_accepted"] > accepted
        own = per_line and any((f.plane, f.frame) == (line.idx.slice, line.idx.repetition) for f in frames)
        if own:
            self._queue_line(line)
        for frame in frames:
            self._submit_first_whole(frame)
        if per_line and not own:
            self._queue_line(line)
        if self._end_seen and self.assembler.open_frame is None:
            self.end("last_in_measurement", drain_backlog=False)

    def _queue_line(self, line: ReadoutLine) -> None:
        if self.worker.submit_line(line, (line.idx.slice, line.idx.repetition)):
            return
        # The lane was full: the per-line work is behind; the frames that lost a line are reconstructed whole.
        self.counters.add("lines_not_gridded")
        self.events.emit(
            self.scanner,
            Level.WARNING,
            "line_work_behind",
            f"the per-line work is {self.worker.queue.line_capacity} lines behind: a line was left ungridded, "
            "its frame is reconstructed whole",
            measurement_uid=self.measurement_uid,
            repetition=line.idx.repetition,
            plane=line.idx.slice,
            lines_not_gridded=self.counters["lines_not_gridded"],
        )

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
        if self._bridged_frames:
            key = (frame.plane, frame.frame)
            frame.bridged = key in self._bridged_frames
            self._bridged_frames.discard(key)
        n_profiles, minimum = len(frame.profiles), self.settings.min_frame_profiles(self.header)
        if n_profiles < minimum:
            self.counters.add("frames_too_sparse")
            self.events.emit(
                self.scanner,
                Level.WARNING,
                "frame_too_sparse",
                f"frame {frame.frame} plane {frame.plane}: {n_profiles} of "
                f"{self.header.profiles_per_frame} profiles ({frame.lines_received} lines), fewer "
                f"than the {minimum} a frame needs: not processed",
                measurement_uid=self.measurement_uid,
                frame=frame.frame,
                plane=frame.plane,
                profiles=n_profiles,
                min_profiles=minimum,
                lines_received=frame.lines_received,
                lines_expected=frame.lines_expected,
                frames_too_sparse=self.counters["frames_too_sparse"],
            )
            return
        self.counters.add("frames_submitted")
        if not frame.complete:
            self.events.emit(
                self.scanner,
                Level.WARNING,
                "lines_missing",
                f"frame {frame.frame} plane {frame.plane}: {frame.lines_missing} of "
                f"{frame.lines_expected} lines missing",
                measurement_uid=self.measurement_uid,
                frame=frame.frame,
                plane=frame.plane,
                lines_missing=frame.lines_missing,
            )
        if frame.lines_duplicate:
            self.events.emit(
                self.scanner,
                Level.WARNING,
                "lines_duplicate",
                f"frame {frame.frame} plane {frame.plane}: {frame.lines_duplicate} duplicate lines",
                measurement_uid=self.measurement_uid,
                frame=frame.frame,
                plane=frame.plane,
            )
        catching_up = self.worker.queue.catching_up
        n_dropped_before = self.worker.queue.n_dropped
        dropped = self.worker.submit(frame, (frame.plane, frame.frame))
        if dropped is not None:
            why = "catch-up backlog over its bounds" if catching_up else "pipeline behind"
            publish_ms = self.worker.publish_ms
            if not catching_up and publish_ms >= BLOCKED_PUBLISH_MS:  # the worker waited for a client
                why = f"publishing blocked for {publish_ms:.0f} ms (a client not reading?)"
            elif not catching_up and self.worker.pacing:
                why = (
                    f"paced to {self.settings.max_shared_speed:g}x real time while other scanners are served "
                    "(this stream is faster)"
                )
            how = "oldest first" if catching_up else "latest frame wins"
            self.events.emit(
                self.scanner,
                Level.WARNING,
                "frame_dropped",
                f"{why}: dropped frame {dropped.frame} plane {dropped.plane} ({how})",
                measurement_uid=self.measurement_uid,
                frame=dropped.frame,
                plane=dropped.plane,
                frames_dropped=self.worker.queue.n_dropped,
                catching_up=catching_up,
                publish_ms=round(publish_ms, 1),
                paced=self.worker.pacing,
            )
        if self.on_frame is not None:
            self.on_frame(frame, dropped, self.worker.queue.n_dropped - n_dropped_before)

    # ---------------------------------------------------------------------------------- worker thread
    def _counting(self, sink: Callable[[Processed[Frame]], None]) -> Callable[[Processed[Frame]], None]:
        def counted(p: Processed[Frame]) -> None:
            sink(p)
            self.counters.add("frames_published")
            # which reconstruction served it (pipelines/README.md, "Lines as they arrive")
            path = getattr(p.result, "recon_path", "")
            if path:
                self.counters.add("frames_incremental" if path == "incremental" else "frames_whole_frame")

        return counted

    def _on_failure(self, exc: BaseException) -> None:
        self.failure = f"{type(exc).__name__}: {exc}"
        self.events.emit(
            self.scanner,
            Level.ERROR,
            "configure_failed",
            f"cannot serve measurement {self.measurement_uid}: {self.failure}",
            measurement_uid=self.measurement_uid,
        )
        self._failed.set()

    def _on_error(self, frame: Frame, exc: BaseException) -> None:
        self.events.emit(
            self.scanner,
            Level.ERROR,
            "frame_failed",
            f"frame {frame.frame} plane {frame.plane}: {type(exc).__name__}: {exc}",
            measurement_uid=self.measurement_uid,
            frame=frame.frame,
            plane=frame.plane,
        )


class SessionManager:
    """Routes decoded messages of every scanner to its current MeasurementSession, within the bounds.

    Parameters
    ----------
    make_processor, make_sink : factories
        See :class:`MeasurementSession`. A ``make_processor`` with an ``estimate(header)`` method
        (:class:`~smarttrack.server.configure.PipelineFactory`) also says how long configuring will take;
        one with ``resources(header, max_queued_frames)`` says what the pipeline will hold and take per
        frame, and headers beyond the settings' budgets are refused.
    events : EventLog
        Shared event queue.
    settings : SessionSettings
        Bounds.
    """

    def __init__(
        self,
        make_processor: ProcessorFactory,
        make_sink: SinkFactory,
        events: EventLog,
        settings: SessionSettings | None = None,
    ):
        self.make_processor = make_processor
        self.make_sink = make_sink
        self.events = events
        self.settings = settings or SessionSettings()
        self.counters = Counters()
        self.current: dict[str, MeasurementSession] = {}
        self._waiting: dict[str, LineBacklog] = {}
        self._waiting_seen: dict[str, float] = {}  # scanner -> monotonic time of its last held line
        # Summaries, not sessions: an ended session would keep its assembler and worker (and, through
        # them, whatever the pipeline left behind) alive for as long as it stays in the history.
        self._ended: deque[dict[str, Any]] = deque(maxlen=self.settings.history)
        self._retiring: list[MeasurementSession] = []
        self._refused: dict[str, str] = {}  # scanner -> measurement_uid of its last refused header
        self._resources: dict[int, ResourceEstimate] = {}  # id(session) -> its estimate, while it runs
        self._released: set[int] = set()  # ids of the ended current sessions whose memory was given back
        self._release_pending = False  # a retired session was forgotten: its memory is to be given back
        self.release_ms: float | None = None  # how long the last release took

    def on_header(self, scanner: str, header: SequenceHeader) -> MeasurementSession | None:
        """Start a session for ``header`` unless it is the one already running or it is refused (a bound or
        a budget: counted, event ``session_refused``); return the new one."""
        cur = self.current.get(scanner)
        if cur is not None and cur.state in State.ACTIVE and cur.header == header:
            self.counters.add("headers_repeated")
            return None
        moved = None if cur is None or cur.state not in State.ACTIVE else moved_planes(cur.header, header)
        if moved is not None:
            # A plane translated mid-measurement, the header sent again: the lines carry where each plane is
            # now, so the running session (its templates, its tracks) goes on.
            self.counters.add("headers_planes_moved")
            self.events.emit(
                scanner,
                Level.INFO,
                "header_planes_moved",
                f"header of measurement {header.measurement_uid} moves plane(s) {list(moved)}: session continues",
                measurement_uid=header.measurement_uid,
                planes=",".join(str(i) for i in moved),
            )
            return None
        resources = self._resources_of(header)
        refusal = self._refusal(scanner, cur, resources)
        changes = None
        if (
            cur is not None
            and refusal is None
            and self.settings.bridge_header_changes
            and cur.state in (State.CATCHING_UP, State.STREAMING)
        ):
            changes = bridgeable_changes(cur.header, header)
        if cur is not None and (refusal is None or refusal[0] in BUDGET_BOUNDS):
            # The scanner moved on to another measurement: the old one ends even if the new one is refused;
            # a bridged one ends at the handover (the new session ends it).
            reason = "new_measurement" if cur.measurement_uid != header.measurement_uid else "header_changed"
            if changes is None:
                cur.end(reason)
            self._retire(cur)
            del self.current[scanner]
        if refusal is not None:
            self._refuse(scanner, header, *refusal, resources)
            return None
        self._refused.pop(scanner, None)
        session = MeasurementSession(
            scanner,
            header,
            self.make_processor,
            self.make_sink,
            self.events,
            self.settings,
            self._estimate(header),
            bridge=cur if changes is not None else None,
            bridge_changes=changes or (),
            pace_s=lambda: self.frame_pace_s(scanner, header),
        )
        if resources is not None:
            self._resources[id(session)] = resources
        self.current[scanner] = session
        self.counters.add("sessions_started")
        context: dict[str, Any] = {} if resources is None else resources.context()
        self.events.emit(
            scanner,
            Level.INFO,
            "session_started",
            f"header of measurement {header.measurement_uid}: configuring the pipeline",
            measurement_uid=header.measurement_uid,
            n_planes=len(header.planes),
            n_echoes=header.n_echoes,
            matrix=f"{header.matrix[0]}x{header.matrix[1]}",
            **context,
        )
        session.start()
        held = self._waiting.pop(scanner, None)
        self._waiting_seen.pop(scanner, None)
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
        if self._refused.get(scanner) == line.measurement_uid:
            self.counters.add("lines_refused")
            self.events.emit(
                scanner,
                Level.WARNING,
                "lines_refused",
                f"lines of measurement {line.measurement_uid}, whose header was refused: discarded",
                measurement_uid=line.measurement_uid,
                lines_refused=self.counters["lines_refused"],
            )
            return
        # No header for this measurement yet (late joiner before its history reply, or a scanner that sends
        # lines first): hold a bounded number, count the rest.
        held = self._waiting.get(scanner)
        if held is None:
            if scanner not in self.current and len(self._live_scanner_ids()) >= self.settings.max_scanners:
                self.counters.add("lines_refused")
                self.counters.add("sessions_refused_max_scanners_lines")
                self.events.emit(
                    scanner,
                    Level.ERROR,
                    "session_refused",
                    f"lines of a new scanner id, but {self.settings.max_scanners} scanner ids are "
                    f"active (bound max_scanners): discarded",
                    measurement_uid=line.measurement_uid,
                    bound="max_scanners",
                    limit=self.settings.max_scanners,
                )
                return
            s = self.settings
            held = self._waiting[scanner] = LineBacklog(
                s.max_buffered_lines, min(s.max_buffered_bytes, s.max_waiting_bytes)
            )
        if held.last_uid() != line.measurement_uid:
            self.events.emit(
                scanner,
                Level.WARNING,
                "waiting_for_header",
                f"lines of measurement {line.measurement_uid} but no header for it yet; holding "
                f"up to {self.settings.max_buffered_lines} lines / "
                f"{min(self.settings.max_buffered_mib, self.settings.max_waiting_mib):g} MiB",
                measurement_uid=line.measurement_uid,
            )
        self._waiting_seen[scanner] = time.monotonic()
        dropped = held.append(line, received_ns)
        dropped += self._bound_waiting(scanner)
        if dropped:
            self.counters.add("lines_without_header", dropped)
            self.events.emit(
                scanner,
                Level.WARNING,
                "waiting_buffer_full",
                f"lines held for headers not seen yet are over their bound "
                f"({self.settings.max_waiting_mib:g} MiB over every scanner): oldest discarded",
                measurement_uid=line.measurement_uid,
                lines_dropped=dropped,
                lines_without_header=self.counters["lines_without_header"],
            )

    def poll(self) -> None:
        for session in list(self.current.values()):
            session.poll()
        self._end_idle()
        still = []
        for s in self._retiring:
            if s.worker.alive:
                still.append(s)
            else:
                self._forget(s)
        self._retiring = still
        # A worker that just ended dropped its pipeline: give its memory back (see server.memory).
        done = [s for s in self.current.values() if not s.worker.alive and s.state in (State.ENDED, State.FAILED)]
        released = {id(s) for s in done}
        if released - self._released or self._release_pending:
            self._release_pending = False
            self.counters.add("memory_releases")
            self.release_ms = release_free_memory()
        self._released = released

    def close(self, timeout_s: float = 5.0) -> None:
        for session in list(self.current.values()) + self._retiring:
            if not session.stop(timeout_s):
                log.warning(
                    "worker of %s/%s did not stop within %.1f s", session.scanner, session.measurement_uid, timeout_s
                )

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
        out = [dict(s) for s in self._ended]
        out += [s.summary() for s in self._retiring]
        out += [s.summary() for s in self.current.values()]
        for scanner, held in self._waiting.items():
            if held and scanner not in self.current:
                out.append(
                    {
                        "scanner": scanner,
                        "measurement_uid": held.last_uid(),
                        "state": State.WAITING_FOR_HEADER,
                        "held_lines": len(held),
                        "held_mib": round(held.mib, 3),
                    }
                )
        return out

    def active_sessions(self) -> list[MeasurementSession]:
        """Sessions configuring or running, and ended ones whose worker still finishes its queue."""
        out = [s for s in self.current.values() if s.state in State.ACTIVE or s.worker.alive]
        return out + [s for s in self._retiring if s not in out]

    def memory_in_use_mib(self) -> float:
        """Estimated memory of the pipelines of :meth:`active_sessions`."""
        return sum(r.memory_mib for s in self.active_sessions() if (r := self._resources.get(id(s))) is not None)

    # --------------------------------------------------------------------------------------- bounds
    def _live_scanner_ids(self) -> set[str]:
        """Scanner ids holding resources: a session that runs (or finishes), or lines held for a header."""
        ids = {s.scanner for s in self.active_sessions()}
        ids.update(scanner for scanner, held in self._waiting.items() if held)
        return ids

    def _resources_of(self, header: SequenceHeader) -> ResourceEstimate | None:
        resources = getattr(self.make_processor, "resources", None)
        if resources is None:
            return None
        try:
            return resources(header, self.settings.max_queued_frames)
        except Exception:  # an estimate that fails must not keep a valid header from being served
            log.exception("estimating the resources of a pipeline failed")
            return None

    def _refusal(
        self, scanner: str, cur: MeasurementSession | None, resources: ResourceEstimate | None
    ) -> tuple[str, float, str] | None:
        """``(bound, limit, why)`` if a new session for ``scanner`` is beyond a bound, else None."""
        s = self.settings
        replaced = cur if cur is not None and cur.state in State.ACTIVE else None
        others = [x for x in self.active_sessions() if x is not replaced]
        running = [x for x in others if x.state in State.ACTIVE]
        if len(running) >= s.max_sessions:
            return "max_sessions", s.max_sessions, f"{len(running)} sessions are running"
        live = self._live_scanner_ids()
        if scanner not in live and len(live) >= s.max_scanners:
            return "max_scanners", s.max_scanners, f"{len(live)} scanner ids are active"
        if resources is None:
            return None
        in_use = sum(r.memory_mib for x in others if (r := self._resources.get(id(x))) is not None)
        if resources.memory_mib + in_use > s.memory_budget_mib:
            return (
                "memory_budget",
                s.memory_budget_mib,
                f"its pipeline needs about {resources.memory_mib:.0f} MiB, with {in_use:.0f} MiB in use",
            )
        if resources.compute_ratio > s.max_compute_ratio:
            return (
                "compute_budget",
                s.max_compute_ratio,
                f"a frame would take about {resources.compute_ms_per_frame:.0f} ms to process, "
                f"{resources.compute_ratio:.1f} x its {resources.frame_ms:.0f} ms frame time",
            )
        return None

    def frame_pace_s(self, scanner: str, header: SequenceHeader) -> float:
        """The shortest time between two frame starts of ``scanner``'s session of ``header`` now (worker
        thread): a frame's acquisition time over ``max_shared_speed`` while another scanner's session has had
        a line within :data:`STREAMING_S`, else 0."""
        speed = self.settings.max_shared_speed
        if speed <= 0:
            return 0.0
        now = time.perf_counter()
        others = [s for sc, s in list(self.current.items()) if sc != scanner]
        if not any(now - s.last_line_perf <= STREAMING_S for s in others):
            return 0.0
        return header.tr_ms * header.profiles_per_frame * 1e-3 / speed

    def _refuse(
        self,
        scanner: str,
        header: SequenceHeader,
        bound: str,
        limit: float,
        why: str,
        resources: ResourceEstimate | None,
    ) -> None:
        self._refused[scanner] = header.measurement_uid
        self.counters.add("sessions_refused")
        self.counters.add(f"sessions_refused_{bound}")
        unit = {"memory_budget": " MiB", "compute_budget": " x the frame time"}.get(bound, "")
        context: dict[str, Any] = {} if resources is None else resources.context()
        if resources is not None and bound == "memory_budget":
            context["memory_in_use_mib"] = round(self.memory_in_use_mib(), 1)
        self.events.emit(
            scanner,
            Level.ERROR,
            "session_refused",
            f"header of measurement {header.measurement_uid} refused: {why} (bound {bound}: {limit:g}{unit})",
            measurement_uid=header.measurement_uid,
            bound=bound,
            limit=limit,
            matrix=f"{header.matrix[0]}x{header.matrix[1]}",
            n_profiles=header.n_profiles,
            **context,
        )
        held = self._waiting.pop(scanner, None)
        self._waiting_seen.pop(scanner, None)
        if held:
            self.counters.add("lines_refused", held.clear())

    def _bound_waiting(self, scanner: str) -> int:
        """Discard the oldest lines of the largest waiting backlogs until all of them fit their bound."""
        limit = self.settings.max_waiting_bytes
        total = sum(b.nbytes for b in self._waiting.values())
        dropped = 0
        mine = self._waiting[scanner]
        while total > limit:
            # the line just held is never the one discarded
            candidates = [b for b in self._waiting.values() if len(b) > (1 if b is mine else 0)]
            if not candidates:
                break
            largest = max(candidates, key=lambda b: b.nbytes)
            before = largest.nbytes
            largest.popleft()
            total -= before - largest.nbytes
            dropped += 1
        return dropped

    def _end_idle(self) -> None:
        """End configured sessions that got no line for ``idle_timeout_s``; discard held lines as old."""
        timeout_s = self.settings.idle_timeout_s
        now = time.perf_counter()
        for session in list(self.current.values()):
            if session.state not in (State.CATCHING_UP, State.STREAMING):
                continue
            last = max(session.last_line_perf, session._configured_perf or 0.0)
            if now - last > timeout_s:
                self.counters.add("sessions_idle")
                self.events.emit(
                    session.scanner,
                    Level.WARNING,
                    "session_idle",
                    f"no line for {now - last:.0f} s (idle timeout {timeout_s:g} s): the session "
                    f"ends and frees its pipeline",
                    measurement_uid=session.measurement_uid,
                    idle_s=round(now - last, 1),
                    idle_timeout_s=timeout_s,
                )
                session.end("idle")
        mono = time.monotonic()
        for scanner, seen in list(self._waiting_seen.items()):
            if mono - seen > timeout_s:
                held = self._waiting.pop(scanner, None)
                del self._waiting_seen[scanner]
                if held:
                    n, mib, uid = len(held), held.mib, held.last_uid()
                    assert uid is not None  # held is not empty
                    self.counters.add("lines_without_header", held.clear())
                    self.counters.add("waiting_expired")
                    self.events.emit(
                        scanner,
                        Level.WARNING,
                        "waiting_expired",
                        f"{n} lines ({mib:.1f} MiB) of measurement {uid} held {timeout_s:g} s for a "
                        f"header that never came: discarded",
                        measurement_uid=uid,
                        lines=n,
                    )
        # A scanner whose session ended and whose worker is done keeps only its summary.
        for scanner, session in list(self.current.items()):
            if (
                session.state in (State.ENDED, State.FAILED)
                and not session.worker.alive
                and now - session.last_line_perf > timeout_s
            ):
                del self.current[scanner]
                self._forget(session)

    def _forget(self, session: MeasurementSession) -> None:
        self._resources.pop(id(session), None)
        self._ended.append(session.summary())
        self._release_pending = True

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


def _plain(value: Any) -> str | int | float | bool:
    """A header value as an event context value (a tuple as its comma-joined items)."""
    return ",".join(f"{v:g}" for v in value) if isinstance(value, tuple) else value


# Refusals by a budget of the new header's own: the scanner did move on, so its running session ends.
BUDGET_BOUNDS = ("memory_budget", "compute_budget")
