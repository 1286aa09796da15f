"""The scanner side: publish a SequenceHeader and its readout lines over Zenoh, paced like a scanner.

- The header goes out through a ``zenoh.ext`` AdvancedPublisher with a one-sample cache and publisher
  detection, so a server that starts mid-measurement still gets it (its AdvancedSubscriber asks for
  history).
- Lines go out RELIABLE with BLOCK congestion control: under a burst Zenoh's default DROP silently loses
  lines (``smart-client soak --congestion drop`` measures how many), BLOCK back-pressures the scanner side.
- Every line put while the lines publisher matches no subscriber (Zenoh's matching status, as this session
  knows it at the put) is counted (:attr:`Streamer.lines_unmatched`, per measurement in
  :attr:`Streamer.unmatched_by_uid`): Zenoh drops such a put by design, with no error, so a server that is
  restarting (its subscriber gone, the new one not yet declared) would otherwise lose lines that no one counts.
- Before the first line the transport is warmed up with a few status queries that carry a 64 KiB payload:
  the first large messages through a fresh Zenoh transport take 5-10 ms each, which would otherwise land on
  the first frame's latency.

The functional core (line sources, looping, pacing) has no Zenoh in it; :class:`Streamer` holds the
publishers and calls it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from zenoh.ext import CacheConfig, declare_advanced_publisher

from smarttrack.protocol.codec import decode, encode
from smarttrack.protocol.keys import ENCODING, ScannerKeys
from smarttrack.protocol.messages import AcqFlag, EncodingIdx, Event, ReadoutLine, SequenceHeader, Status

log = logging.getLogger(__name__)

WARMUP_QUERIES = 3
WARMUP_PAYLOAD_BYTES = 64 * 1024


@dataclass
class LineSource:
    """A measurement to stream: its header and its lines with acquisition times.

    Attributes
    ----------
    header : SequenceHeader
    lines : list of (acquisition_time_s, ReadoutLine)
        In acquisition order; ``acquisition_time_s`` since the first line of the measurement.
    truth : GroundTruth or None
        The scenario's ground truth (``smarttrack.simulation.scenarios.GroundTruth``), None if unknown.
    name : str
        Scenario name or file path, for reports.
    n_devices : int
        Devices in the truth (0 if unknown).
    origin : str
        ``simulated``, or the MRD file it was read from (a cached simulation or a recording).
    events : tuple of Event
        What reading the source inferred, defaulted or tolerated (the MRD reader's notes), for the operator.
    stamp_tick_us : float or None
        The tick of the lines' ``acquisition_time_stamp``: the header's, or inferred from the stamps when
        the header has none (the header is streamed as it is, without a tick).
    """

    header: SequenceHeader
    lines: list[tuple[float, ReadoutLine]]
    truth: Any = None
    name: str = ""
    n_devices: int = 0
    origin: str = "simulated"
    events: tuple[Event, ...] = ()
    stamp_tick_us: float | None = None
    _truth_index: dict | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.stamp_tick_us is None:
            self.stamp_tick_us = self.header.tick_us

    @property
    def duration_s(self) -> float:
        """Acquisition time covered, including one line interval after the last line."""
        if len(self.lines) < 2:
            return 0.0
        t0, t1 = self.lines[0][0], self.lines[-1][0]
        return (t1 - t0) * len(self.lines) / (len(self.lines) - 1)

    @property
    def n_repetitions(self) -> int:
        return 1 + max((ln.idx.repetition for _, ln in self.lines), default=-1)

    def truth_positions(self, plane: int, frame: int) -> np.ndarray | None:
        """True device positions ``(n_devices, 3)`` scanner mm at the mid-time of a frame, or None."""
        if self.truth is None:
            return None
        if self._truth_index is None:
            self._truth_index = {(f.plane, f.frame): f for f in self.truth.frames}
        f = self._truth_index.get((plane, frame))
        return None if f is None else np.asarray(f.position_mm, dtype=np.float64)


def scenario_source(
    name: str, n_frames: int | None = None, seed: int = 0, small: bool = False, cache_dir: str | Path | None = None
) -> LineSource:
    """Simulate scenario ``name`` (``smarttrack.simulation.scenarios``) and keep its lines in memory.

    Parameters
    ----------
    n_frames : int, optional
        Frames *per plane* (the scenario's default if None).
    small : bool
        Use ``smarttrack.simulation.sequence.small_header`` (64 x 64, fast) instead of the paper's protocol.
    cache_dir : path, optional
        Keep the simulated stream there as an MRD file (with its truth) and reuse it next time: simulating
        the paper's protocol is slower than real time.
    """
    from smarttrack.simulation.scenarios import SCENARIOS, make_scenario
    from smarttrack.simulation.sequence import small_header

    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}")
    planes = SCENARIOS[name].planes
    header = small_header(f"sim-{name}-{seed}-small", planes=planes) if small else None
    total = None if n_frames is None else n_frames * len(planes)
    cached = None
    if cache_dir is not None:
        cached = Path(cache_dir) / f"{name}-{'small' if small else 'paper'}-{n_frames}-{seed}.h5"
        if cached.exists():
            try:
                source = mrd_source(cached)
                log.info("reusing the simulated stream %s", cached)
                return dataclasses.replace(source, name=name)
            except (OSError, ValueError) as exc:
                log.warning("ignoring unreadable cache %s: %s", cached, exc)
    sc = make_scenario(name, n_frames=total, seed=seed, header=header)
    lines = list(sc.lines())
    if not lines:
        raise ValueError(f"scenario {name!r} produced no lines")
    source = LineSource(sc.header, lines, sc.truth, name, int(sc.n_devices))
    if cached is not None:
        from smarttrack.protocol.mrd import write_mrd

        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(".tmp.h5")
        write_mrd(tmp, sc.header, (ln for _, ln in lines), truth_json=sc.truth.to_jsonl())
        tmp.replace(cached)
    return source


def mrd_source(path: str | Path, n_frames: int | None = None) -> LineSource:
    """Read an MRD file (``smarttrack.protocol.mrd``); times come from ``acquisition_time_stamp``."""
    from smarttrack.protocol.mrd import read_mrd, read_truth_json

    header, it = read_mrd(path)
    read = []
    for line in it:
        if n_frames is not None and line.idx.repetition >= n_frames:
            break
        read.append(line)
    if not read:
        raise ValueError(f"{path}: no readout lines")
    tick_us = header.tick_us if header.tick_us is not None else stamps_tick_us(header, read, str(path))
    t_first = read[0].acquisition_time_stamp * tick_us * 1e-6
    lines = [(ln.acquisition_time_stamp * tick_us * 1e-6 - t_first, ln) for ln in read]
    truth, n_devices = None, 0
    text = read_truth_json(path)
    if text:
        from smarttrack.simulation.scenarios import GroundTruth

        truth = GroundTruth.from_jsonl(text, f"{path} truth")
        n_devices = len(truth.frames[0].position_mm) if truth.frames else 0
    return LineSource(
        header,
        lines,
        truth,
        str(path),
        n_devices,
        origin=str(path),
        stamp_tick_us=tick_us,
        events=tuple(n.to_event() for n in it.notes),
    )


def stamps_tick_us(header: SequenceHeader, lines: list[ReadoutLine], where: str) -> float:
    """The tick of the lines' time stamps for a header without one, from one stamp per TR against TR.

    Raises ValueError naming ``where`` when the stamps cannot give it (too few TRs, not increasing).
    """
    from smarttrack.protocol.timebase import MIN_TRS, infer_tick_us

    # One stamp per TR: the first echo of every readout, in acquisition order (every plane: planes take turns
    # TR by TR, frame by frame). The first 256 TRs are plenty for the fit and keep a long file cheap.
    tr_stamps = [ln.acquisition_time_stamp for ln in lines if ln.idx.contrast == 0][:256]
    tick = infer_tick_us(tr_stamps, header.tr_ms)
    if tick is None:
        raise ValueError(
            f"{where}: the header has no tick_us and the time stamps of {len(tr_stamps)} TRs do not "
            f"give one (at least {MIN_TRS} increasing stamps, one per TR)"
        )
    return tick


def limit_frames(source: LineSource, n_frames: int) -> LineSource:
    """Only the lines of repetitions ``< n_frames``; the last one gets ACQ_LAST_IN_MEASUREMENT."""
    if n_frames < 1:
        raise ValueError(f"--frames must be >= 1, got {n_frames}")
    kept = [(t, ln) for t, ln in source.lines if ln.idx.repetition < n_frames]
    if not kept:
        raise ValueError(f"no lines in the first {n_frames} frames of {source.name}")
    t, last = kept[-1]
    kept[-1] = (t, dataclasses.replace(last, flags=last.flags | AcqFlag.LAST_IN_MEASUREMENT.bit))
    return dataclasses.replace(source, lines=kept)


def loop_period_repetitions(source: LineSource) -> int:
    """Repetition offset between loops: a multiple of the acceleration, so every frame keeps its profiles."""
    accel = source.header.acceleration
    return int(math.ceil(source.n_repetitions / accel) * accel)


def loop_uid(measurement_uid: str, k: int) -> str:
    """The ``measurement_uid`` of loop ``k`` when every loop is a measurement of its own (loop 0 keeps it)."""
    return measurement_uid if k == 0 else f"{measurement_uid}-loop{k}"


def looped(
    source: LineSource, n_loops: int | None, new_measurements: bool = False
) -> Iterator[tuple[float, ReadoutLine | SequenceHeader]]:
    """The source's lines repeated ``n_loops`` times (forever with None).

    Loop ``k`` shifts ``idx.repetition`` by ``k * loop_period_repetitions``, and acquisition time, time
    stamp and scan counter by one source duration. Frame ``r`` of the stream shows frame
    ``r % loop_period_repetitions`` of the source.

    By default the loops are one continuing measurement: ACQ_LAST_IN_MEASUREMENT is kept only on the last
    line of the last loop, and at every loop the devices jump back to their start within one frame.
    ``new_measurements`` makes every loop after the first a measurement of its own instead: the loop
    starts with its header (the source's, with :func:`loop_uid`; yielded as a ``SequenceHeader`` item at
    the time of its first line), its lines carry that uid, and every loop's last line has
    ACQ_LAST_IN_MEASUREMENT. A jump back is then a new measurement, not a teleport the tracker must
    follow. The frame counters and the scanner clock keep running across measurements (a scanner's do),
    so a report keys frames by ``(plane, repetition)`` over the whole stream.
    """
    period_reps = loop_period_repetitions(source)
    duration_s = source.duration_s
    tick_us = source.stamp_tick_us
    n_lines = len(source.lines)
    end_bit = AcqFlag.LAST_IN_MEASUREMENT.bit
    k = 0
    while n_loops is None or k < n_loops:
        last_loop = n_loops is not None and k == n_loops - 1
        uid = loop_uid(source.header.measurement_uid, k) if new_measurements else None
        if uid is not None and k > 0 and source.lines:
            yield source.lines[0][0] + k * duration_s, dataclasses.replace(source.header, measurement_uid=uid)
        for i, (t, line) in enumerate(source.lines):
            if new_measurements:  # every loop ends its measurement
                flags = (line.flags | end_bit) if i == n_lines - 1 else line.flags & ~end_bit
            else:
                flags = line.flags if (last_loop and i == n_lines - 1) else line.flags & ~end_bit
            if k == 0 and flags == line.flags:
                yield t, line
                continue
            idx = line.idx
            yield (
                t + k * duration_s,
                dataclasses.replace(
                    line,
                    measurement_uid=line.measurement_uid if uid is None else uid,
                    flags=flags,
                    idx=EncodingIdx(
                        idx.kspace_encode_step_1, idx.contrast, idx.repetition + k * period_reps, idx.slice
                    ),
                    scan_counter=(line.scan_counter + k * n_lines) % 2**32,
                    acquisition_time_stamp=int(line.acquisition_time_stamp + round(k * duration_s * 1e6 / tick_us)),
                ),
            )
        k += 1


def query_source_info(session: zenoh.Session) -> zenoh.SourceInfo:
    """The source info a query of this session carries: the server rate-limits status queries per querier
    by it (``smarttrack.server.status.query_source``); without it a querier shares an anonymous bucket."""
    return zenoh.SourceInfo(session.id, 0)


@dataclass
class StreamStats:
    """What a stream did. Times in ns are ``time.time_ns()`` of this host."""

    lines_sent: int = 0
    bytes_sent: int = 0
    started_ns: int = 0
    ended_ns: int = 0
    max_lag_ms: float = 0.0  # worst lateness of a line against its real-time schedule
    put_ms_max: float = 0.0
    interrupted: bool = False
    headers_sent: int = 0  # headers of new measurements within the stream (looped with new_measurements)
    lines_unmatched: int = 0  # lines put while no subscriber matched the lines key (dropped by Zenoh, by design)
    last_sent_ns: dict[tuple[int, int], int] = field(default_factory=dict)  # (plane, repetition) -> last line

    @property
    def duration_s(self) -> float:
        return max(0.0, (self.ended_ns - self.started_ns) / 1e9)


class Streamer:
    """Publishers of one scanner namespace: header (advanced, cached) and lines (reliable, BLOCK).

    Parameters
    ----------
    session : zenoh.Session
        Must have timestamping enabled (the AdvancedPublisher needs it; the shared config helper does it).
    keys : ScannerKeys
        The namespace to publish into.
    congestion : {"block", "drop"}
        Congestion control of the lines; "drop" only to measure what it loses.
    express : bool
        Send each line without batching.
    """

    def __init__(self, session: zenoh.Session, keys: ScannerKeys, congestion: str = "block", express: bool = False):
        if congestion not in ("block", "drop"):
            raise ValueError(f"congestion must be 'block' or 'drop', got {congestion!r}")
        self.session = session
        self.keys = keys
        cc = zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
        # Same priority as the lines: Zenoh keeps order only within a priority, and the header must come first.
        self._header_pub = declare_advanced_publisher(
            session,
            keys.header,
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA_HIGH,
            reliability=zenoh.Reliability.RELIABLE,
            cache=CacheConfig(max_samples=1),
            publisher_detection=True,
        )
        self._lines_pub = session.declare_publisher(
            keys.lines,
            encoding=ENCODING,
            congestion_control=cc,
            reliability=zenoh.Reliability.RELIABLE,
            priority=zenoh.Priority.DATA_HIGH,
            express=express,
        )
        self.lines_unmatched = 0
        self.unmatched_by_uid: dict[str, int] = {}
        # (time_ns, matching) at each put where the matching status differed from the put before
        self.matching_changes: list[tuple[int, bool]] = []
        self._matched: bool | None = None

    @property
    def matching(self) -> bool | None:
        """Whether a subscriber matched the lines key at the last put (None before the first)."""
        return self._matched

    def close(self) -> None:
        self._lines_pub.undeclare()
        self._header_pub.undeclare()

    def __enter__(self) -> Streamer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------ server handshake
    def wait_for_server(self, timeout_s: float) -> bool:
        """Wait until a server's liveliness token covers this scanner; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            replies = self.session.liveliness().get(self.keys.alive, timeout=min(1.0, max(0.1, timeout_s)))
            if any(r.ok is not None for r in replies):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)

    def query_status(self, timeout_s: float = 2.0) -> list[Status]:
        """Status replies of the servers serving this scanner (those that answer within ``timeout_s``)."""
        out = []
        for reply in self.session.get(self.keys.status, timeout=timeout_s, source_info=query_source_info(self.session)):
            if reply.ok is not None:
                try:
                    out.append(decode(reply.ok.payload.to_bytes(), Status))
                except ValueError as exc:
                    log.warning("undecodable status reply: %s", exc)
        return out

    def settled_status(self, max_s: float = 15.0, quiet_s: float = 1.0) -> tuple[Status | None, float]:
        """The first server's status once its count of this scanner's lines stopped growing for ``quiet_s``
        (at most ``max_s``), and the s that took; None if no server answered.

        Lines still queued on their way (in Zenoh's queues and the sockets of scanner, router and server, a
        few MiB when a loaded server reads late) are neither received nor lost: read too early, they look
        lost. A count that no longer grows has every line that will ever arrive. Only fresh replies count
        as evidence: a busy server answers from its last snapshot (``uptime_s`` does not advance), and a
        count repeated from a stale snapshot says nothing.
        """
        key = f"{self.keys.scanner}.lines_received"
        t0 = time.monotonic()
        last: Status | None = None
        last_n, last_uptime, steady_since = -1, -1.0, None
        while True:
            replies = self.query_status(timeout_s=5.0)
            now = time.monotonic()
            if replies and replies[0].uptime_s > last_uptime:  # a fresh snapshot
                n = replies[0].counters.get(key, 0)
                if n != last_n:
                    last_n, steady_since = n, now
                last, last_uptime = replies[0], replies[0].uptime_s
            if (steady_since is not None and now - steady_since >= quiet_s) or now - t0 >= max_s:
                return last, now - t0
            time.sleep(0.25)

    def warm_up(self) -> None:
        """Push a few 64 KiB queries through the transport so the first lines do not pay its set-up."""
        blob = bytes(WARMUP_PAYLOAD_BYTES)
        for _ in range(WARMUP_QUERIES):
            list(
                self.session.get(
                    self.keys.status, payload=blob, timeout=1.0, source_info=query_source_info(self.session)
                )
            )

    def wait_ended(self, measurement_uid: str, timeout_s: float) -> bool:
        """Wait until no server reports the session of ``measurement_uid`` as still taking lines (it ended at
        its ACQ_LAST_IN_MEASUREMENT line, or failed); False after ``timeout_s``.

        A scanner starts its next measurement after the last one's end: lines still queued for a server
        must not meet the next header first.
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            states = [
                s.get("state")
                for status in self.query_status(timeout_s=1.0)
                for s in status.sessions
                if s.get("scanner") == self.keys.scanner and s.get("measurement_uid") == measurement_uid
            ]
            if states and all(st in ("ended", "failed") for st in states):
                return True
            time.sleep(0.05)
        return False

    def wait_configured(self, measurement_uid: str, timeout_s: float) -> bool:
        """Wait until a server reports the session of ``measurement_uid`` as streaming (or failed: False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for status in self.query_status(timeout_s=1.0):
                for s in status.sessions:
                    if s.get("scanner") == self.keys.scanner and s.get("measurement_uid") == measurement_uid:
                        if s.get("state") == "streaming":
                            return True
                        if s.get("state") == "failed":
                            log.error("server cannot serve %s: %s", measurement_uid, s.get("failure"))
                            return False
            time.sleep(0.1)
        return False

    # ------------------------------------------------------------------------------------ streaming
    def publish_header(self, header: SequenceHeader) -> None:
        self._header_pub.put(encode(header))

    def publish_line(self, line: ReadoutLine) -> int:
        """Stamp ``sent_ns``, encode and put one line; return ``sent_ns``.

        A put while no subscriber matches the lines key is counted (``lines_unmatched``): Zenoh drops it.
        """
        sent_ns = time.time_ns()
        payload = encode(dataclasses.replace(line, sent_ns=sent_ns))
        # The session's own view, read at each put (about 1 us): a subscriber declared or gone elsewhere is
        # seen here once its declaration has reached this session through the router.
        matched = bool(self._lines_pub.matching_status.matching)
        if matched != self._matched:
            self.matching_changes.append((sent_ns, matched))
            self._matched = matched
        if not matched:
            self.lines_unmatched += 1
            uid = line.measurement_uid
            self.unmatched_by_uid[uid] = self.unmatched_by_uid.get(uid, 0) + 1
        self._lines_pub.put(payload)
        return sent_ns

    def stream(
        self,
        lines: Iterable[tuple[float, ReadoutLine | SequenceHeader]],
        rate: float | None,
        stop: threading.Event | None = None,
        duration_s: float | None = None,
        on_sent: Callable[[ReadoutLine, int], None] | None = None,
        on_header: Callable[[SequenceHeader], None] | None = None,
    ) -> StreamStats:
        """Publish lines, each at ``t_first + acquisition_time / rate`` (as fast as possible with None).

        A ``SequenceHeader`` item (a new measurement, :func:`looped` with ``new_measurements``) is published
        as the header, or handed to ``on_header``, which publishes it (and may wait for the server first and
        after); the pacing starts again from the next line: the time spent there is a pause between
        measurements, not lateness to catch up on.

        Stops early when ``stop`` is set, or at the first frame boundary after ``duration_s`` of wall time.
        """
        if rate is not None and not rate > 0:
            raise ValueError(f"rate must be > 0, got {rate}")
        stats = StreamStats(started_ns=time.time_ns())
        unmatched_before = self.lines_unmatched
        t_start = t_pace = time.perf_counter()  # the run's start (duration_s) and the pacing's
        t_first: float | None = None
        current: tuple[int, int] | None = None
        for t_acq, line in lines:
            if stop is not None and stop.is_set():
                stats.interrupted = True
                break
            if isinstance(line, SequenceHeader):
                if duration_s is not None and time.perf_counter() - t_start >= duration_s:
                    break
                (self.publish_header if on_header is None else on_header)(line)
                stats.headers_sent += 1
                t_pace, t_first = time.perf_counter(), None
                continue
            now = time.perf_counter()
            frame_key = (line.idx.slice, line.idx.repetition)
            # After duration_s, finish the frame in progress: a frame cut short would count as missing lines.
            if duration_s is not None and now - t_start >= duration_s and frame_key != current:
                break
            current = frame_key
            if rate is not None:
                t_first = t_acq if t_first is None else t_first
                due = t_pace + (t_acq - t_first) / rate
                wait = due - now
                if wait > 0:
                    if stop is not None:
                        if stop.wait(wait):
                            stats.interrupted = True
                            break
                    else:
                        time.sleep(wait)
                else:
                    stats.max_lag_ms = max(stats.max_lag_ms, -wait * 1e3)
            p0 = time.perf_counter()
            sent_ns = self.publish_line(line)
            stats.put_ms_max = max(stats.put_ms_max, (time.perf_counter() - p0) * 1e3)
            stats.lines_sent += 1
            stats.bytes_sent += line.data.nbytes
            stats.last_sent_ns[(line.idx.slice, line.idx.repetition)] = sent_ns
            if on_sent is not None:
                on_sent(line, sent_ns)
        stats.ended_ns = time.time_ns()
        stats.lines_unmatched = self.lines_unmatched - unmatched_before
        return stats
