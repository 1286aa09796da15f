"""``smart-client chaos-soak``: real-time streaming through ``smart-router`` with random faults, measured.

    smart-client chaos-soak --duration-s 1800 --config spheres --out out/chaos [--seed 0] [--small]
                            [--kill-every-s 180] [--stall-every-s 300 --stall-s 60] [--te-change-every-s 120]
                            [--flood-every-s 120 --flood-queries 500] [--burst-every-s 150 --burst-s 3]
                            [--p-drop 0.02 --p-duplicate 0.02 --p-reorder 0.02]

The production topology on loopback: a ``smart-router`` child process, ``smart-server`` joining it as a
peer, this process connected to the router as scanner and navigation client. The simulated scenario (with
its ground truth) is streamed in real time, each pass through it as one measurement with a new
``measurement_uid`` (a real scanner starts a new measurement; the devices return to their start). Faults on
a seeded schedule:

- per frame, with the given probabilities: lines dropped on purpose, lines sent twice, the frame's lines
  shuffled (the last-in-repetition flag stays on its original line);
- the server killed with SIGKILL and started again every ``--kill-every-s`` (with +/-10 % jitter);
- a second subscriber on poses and images that stalls: a callback that blocks, or a FIFO never drained
  (alternately), attached for ``--stall-s``;
- header changes: the same uid with every TE +0.05 ms, and a new uid at every pass;
- floods of ``--flood-queries`` status queries at once;
- bursts at ``--burst-rate`` times real time for ``--burst-s``.

Line accounting is exact per server process: the stream is held (a fraction of a second, its schedule
shifted so nothing is sent late) while the server's counters are read at the start of each server process
and just before it is killed. Lines sent between a kill and the next server's first reading went to no
server and are reported apart, not as lost.

The report (stdout, ``report.json`` and ``report.txt`` in ``--out``, with ``server_rss.csv``/``.png``,
``faults.jsonl`` and the logs of router and server) gives: lines sent, dropped on purpose and duplicated vs
lines the server counted; lines lost silently (sent while a server was up minus what it counted; goal 0);
``tracking`` reports farther than 2 mm from every true device (goal 0); identity changes (a true device
carried by another track id, within a measurement) with and without an ``identity_reset`` event (goal: 0
without); the longest pose gap outside restarts and what was going on then; pose latency p50/p99 (the
scanner-side ``sent_ns`` of a frame's last line -> its PoseFrame here); the server's RSS over time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shlex
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from smarttrack.protocol import keys as keyspace
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import DeviceState, ReadoutLine, SequenceHeader, Status
from smarttrack.server.memory import freeze_long_lived
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import add_zenoh_arguments

from . import report as rpt
from .connect import open_client_session
from .live import SpawnedRouter, SpawnedServer, free_port
from .outputs import OutputCollector, Received
from .streamer import LineSource, Streamer, scenario_source

log = logging.getLogger(__name__)

TRACKING_OFF_MM = 2.0  # a `tracking` report farther than this from every true device is a confident wrong position
IDENTITY_GATE_MM = 5.0  # a track is paired with a true device for identity only this close
TE_CHANGE_MS = 0.05
SETTLE_S = 0.5  # a reading waits until the server's line count has not grown for this long (lines in flight land)
EVENT_WINDOW_S = 1.0  # an identity_reset this long after the pose that shows the change still explains it


@dataclass(frozen=True)
class ChaosPlan:
    """What faults to inject and how often (s of wall time; probabilities per frame)."""

    duration_s: float = 1800.0
    seed: int = 0
    kill_every_s: float = 180.0
    stall_every_s: float = 300.0
    stall_s: float = 60.0
    te_change_every_s: float = 120.0
    flood_every_s: float = 120.0
    flood_queries: int = 500
    burst_every_s: float = 150.0
    burst_s: float = 3.0
    burst_rate: float = 5.0
    p_drop: float = 0.02
    p_duplicate: float = 0.02
    p_reorder: float = 0.02


@dataclass(frozen=True)
class Fault:
    """One timed fault: at ``t_s`` after the stream started."""

    t_s: float
    kind: str  # "kill", "stall", "te_change", "flood", "burst"
    params: dict = field(default_factory=dict)


def fault_schedule(plan: ChaosPlan) -> list[Fault]:
    """The timed faults of a run, seeded by ``plan.seed``, in time order.

    Kills come every ``kill_every_s`` (+/-10 % jitter); every other kind ``round(duration / every)`` times at
    uniformly random times, away from the first and last 5 % of the run. Stalls alternate between a blocking
    callback and an undrained FIFO.
    """
    rng = np.random.default_rng(plan.seed)
    d = plan.duration_s
    out: list[Fault] = []
    if plan.kill_every_s > 0:
        k = 1
        while True:
            t = k * plan.kill_every_s + rng.uniform(-0.1, 0.1) * plan.kill_every_s
            if t > 0.95 * d:
                break
            out.append(Fault(float(t), "kill"))
            k += 1
    every = {
        "stall": plan.stall_every_s,
        "te_change": plan.te_change_every_s,
        "flood": plan.flood_every_s,
        "burst": plan.burst_every_s,
    }
    for kind, every_s in every.items():
        n = int(round(d / every_s)) if every_s > 0 else 0
        for i, t in enumerate(sorted(rng.uniform(0.05 * d, 0.95 * d, n))):
            params: dict[str, Any] = {}
            if kind == "stall":
                params = {"variant": ("callback", "fifo")[i % 2], "for_s": plan.stall_s}
            elif kind == "flood":
                params = {"queries": plan.flood_queries}
            elif kind == "burst":
                params = {"rate": plan.burst_rate, "for_s": plan.burst_s}
            out.append(Fault(float(t), kind, params))
    return sorted(out, key=lambda f: f.t_s)


def frame_faults(
    lines: list[tuple[float, ReadoutLine]],
    rng: np.random.Generator,
    plan: ChaosPlan,
) -> tuple[list[tuple[float, ReadoutLine]], dict[str, int]]:
    """One frame's lines with its line faults applied: shuffled, then some dropped, then some duplicated.

    Times stay in order (a shuffled frame sends other lines at the same instants); a duplicate goes out
    right after its original. Returns the lines to send and what was done (``dropped``, ``duplicated``,
    ``reordered`` 0/1).
    """
    times = [t for t, _ in lines]
    items = [ln for _, ln in lines]
    done = {"dropped": 0, "duplicated": 0, "reordered": 0}
    if len(items) > 1 and rng.random() < plan.p_reorder:
        items = [items[i] for i in rng.permutation(len(items))]
        done["reordered"] = 1
    keep = np.ones(len(items), dtype=bool)
    if rng.random() < plan.p_drop:
        n = int(rng.integers(1, 4))
        keep[rng.choice(len(items), size=min(n, len(items)), replace=False)] = False
        done["dropped"] = int((~keep).sum())
    dup = np.zeros(len(items), dtype=bool)
    if rng.random() < plan.p_duplicate:
        candidates = np.flatnonzero(keep)
        n = min(int(rng.integers(1, 4)), len(candidates))
        dup[rng.choice(candidates, size=n, replace=False)] = True
        done["duplicated"] = n
    out = []
    for t, ln, k, d in zip(times, items, keep, dup, strict=True):
        if k:
            out.append((t, ln))
            if d:
                out.append((t, ln))
    return out, done


def frames_of(source: LineSource) -> list[list[tuple[float, ReadoutLine]]]:
    """The source's lines grouped by repetition (a frame of every plane), in acquisition order."""
    groups: list[list[tuple[float, ReadoutLine]]] = []
    current = None
    for t, ln in source.lines:
        if ln.idx.repetition != current:
            groups.append([])
            current = ln.idx.repetition
        groups[-1].append((t, ln))
    return groups


class ChaosLines:
    """The line stream of a chaos soak, to hand to :meth:`Streamer.stream` with ``rate=1``.

    Yields ``(pace_s, line)``: ``pace_s`` is when to send it (wall s after the first line), which runs faster
    during a burst and is shifted by the time the stream was held. Each pass through the source is a
    measurement of its own (uid ``<uid>-m<k>``); its header goes out (through ``publish_header``) before its
    first line, and a requested TE change before the next frame. It ends at the first frame boundary after
    ``plan.duration_s``. :meth:`hold` stops it between two lines.
    """

    def __init__(
        self,
        source: LineSource,
        plan: ChaosPlan,
        publish_header: Callable[[SequenceHeader], None],
        stop: threading.Event,
        matching: Callable[[], bool | None] = lambda: True,
    ):
        self.source = source
        self.matching = matching  # whether the last put matched a subscriber (Streamer.matching)
        self.plan = plan
        self.publish_header = publish_header
        self.stop = stop
        self.rng = np.random.default_rng(plan.seed + 1)
        self._frames = frames_of(source)
        self._hold = threading.Event()
        self._held = threading.Event()
        self._release = threading.Event()
        self._te_change = threading.Event()
        self.burst_until = 0.0  # time.monotonic() until which lines go at plan.burst_rate
        self.burst_rate = plan.burst_rate
        self.held_s = 0.0
        self.n_generated = 0  # lines of the source taken, before drops and duplicates
        self.n_dropped = 0
        self.n_duplicated = 0
        self.n_reordered_frames = 0
        self.n_sent = 0  # puts, counted by on_sent on the streaming thread
        # "up" while a server process is up (between the readings of its counters), "restart" from the
        # reading before a kill to the first reading of the next process; set while the stream is held.
        self.phase = "up"
        self.n_sent_by: dict[str, int] = {}  # "<phase>_matched" / "<phase>_unmatched" -> puts
        self.last_sent_ns: dict[tuple[str, int, int], int] = {}  # (uid, plane, repetition) -> last line's sent_ns
        self.headers: list[dict[str, Any]] = []  # what header went out when

    # ------------------------------------------------------------------------------ control (any thread)
    def hold(self, timeout_s: float = 5.0) -> bool:
        """Stop the stream between two lines; True once it is held (False: it ended or did not get there)."""
        self._release.clear()
        self._hold.set()
        return self._held.wait(timeout_s)

    def release(self) -> None:
        self._hold.clear()
        self._release.set()

    def request_te_change(self) -> None:
        self._te_change.set()

    def on_sent(self, line: ReadoutLine, sent_ns: int) -> None:
        self.n_sent += 1
        key = f"{self.phase}_{'matched' if self.matching() else 'unmatched'}"
        self.n_sent_by[key] = self.n_sent_by.get(key, 0) + 1
        self.last_sent_ns[(line.measurement_uid, line.idx.slice, line.idx.repetition)] = sent_ns

    # ------------------------------------------------------------------------------------- the stream
    def _send_header(self, header: SequenceHeader, why: str) -> None:
        self.publish_header(header)
        self.headers.append(
            {
                "time_ns": time.time_ns(),
                "uid": header.measurement_uid,
                "why": why,
                "te_ms": list(header.te_ms),
                "after_line": self.n_sent,
            }
        )

    def __iter__(self) -> Iterator[tuple[float, ReadoutLine]]:
        pace = 0.0
        prev_t: float | None = None
        tr_s = self.source.header.tr_ms * 1e-3
        base_uid = self.source.header.measurement_uid
        k = 0
        t_start = time.monotonic()
        while True:
            header = dataclasses.replace(self.source.header, measurement_uid=f"{base_uid}-m{k:03d}")
            self._send_header(header, "new_measurement")
            for frame in self._frames:
                # The run ends here, at a frame boundary, so that every frame counted is sent whole.
                if time.monotonic() - t_start >= self.plan.duration_s:
                    return
                if self._te_change.is_set():
                    self._te_change.clear()
                    header = dataclasses.replace(header, te_ms=tuple(te + TE_CHANGE_MS for te in header.te_ms))
                    self._send_header(header, "te_change")
                lines, done = frame_faults(frame, self.rng, self.plan)
                self.n_generated += len(frame)
                self.n_dropped += done["dropped"]
                self.n_duplicated += done["duplicated"]
                self.n_reordered_frames += done["reordered"]
                for t, line in lines:
                    if self._hold.is_set():
                        t0 = time.monotonic()
                        self._held.set()
                        while not self._release.wait(0.1):
                            if self.stop.is_set():
                                return
                        self._held.clear()
                        # The schedule moves by the hold: nothing after it is sent late (no catch-up burst).
                        self.held_s += time.monotonic() - t0
                        pace += time.monotonic() - t0
                    dt = tr_s if prev_t is None or t < prev_t else t - prev_t
                    prev_t = t
                    speed = self.burst_rate if time.monotonic() < self.burst_until else 1.0
                    pace += dt / speed
                    yield pace, dataclasses.replace(line, measurement_uid=header.measurement_uid)
            k += 1


class StalledSubscriber:
    """A second navigation client on poses and images that stops consuming: its own session, its own thread.

    ``variant="callback"``: the first sample's callback blocks until :meth:`close`; ``"fifo"``: samples go to
    a small FIFO that is never drained.
    """

    def __init__(self, args: argparse.Namespace, keys: ScannerKeys, variant: str):
        from smarttrack.transport.zenoh_config import open_session

        if variant not in ("callback", "fifo"):
            raise ValueError(f"variant must be 'callback' or 'fifo', got {variant!r}")
        self.variant = variant
        self.session = open_session(args)
        self._release = threading.Event()
        self.n_samples = 0
        self._subs = []
        for topic in ("poses", "images"):
            sel = keyspace.selector(topic, keys.prefix, keys.scanner)
            if variant == "callback":
                self._subs.append(self.session.declare_subscriber(sel, self._block))
            else:
                self._subs.append(self.session.declare_subscriber(sel, zenoh.handlers.FifoChannel(4)))

    def _block(self, sample: zenoh.Sample) -> None:
        self.n_samples += 1
        self._release.wait()  # on purpose: this is the misbehaving client

    def close(self, timeout_s: float = 10.0) -> bool:
        """Let go and close its session; False if that did not finish within ``timeout_s``."""
        self._release.set()

        def shut() -> None:
            for sub in self._subs:
                if self.variant == "fifo":
                    while sub.try_recv() is not None:
                        self.n_samples += 1
                sub.undeclare()
            self.session.close()

        th = threading.Thread(target=shut, name="stalled-close", daemon=True)
        th.start()
        th.join(timeout_s)
        return not th.is_alive()


def status_flood(session: zenoh.Session, keys: ScannerKeys, n: int, timeout_s: float = 10.0) -> dict[str, Any]:
    """``n`` status queries at once; how many were answered and how long it took."""
    t0 = time.monotonic()
    pending = [session.get(keys.status, timeout=timeout_s) for _ in range(n)]
    answered = sum(1 for replies in pending if any(r.ok is not None for r in replies))
    return {"queries": n, "answered": answered, "elapsed_s": time.monotonic() - t0}


@dataclass
class Epoch:
    """One server process: its counters (``Status.counters``) and the lines sent when they were read."""

    pid: int
    start_s: float
    start_sent: int = 0
    start_counters: dict[str, int] = field(default_factory=dict)
    end_s: float | None = None
    end_sent: int | None = None
    end_counters: dict[str, int] | None = None
    killed: bool = False
    exact: bool = True  # the stream was held at both readings (False: a reading raced lines in flight)


@dataclass
class ChaosRecord:
    """Everything one chaos run collected (times: ``time.time_ns()`` of this host, or s after the start)."""

    source: LineSource
    plan: ChaosPlan
    scanner: str
    started_ns: int = 0
    ended_ns: int = 0
    poses: list[Received] = field(default_factory=list)
    events: list[Received] = field(default_factory=list)
    epochs: list[Epoch] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    kills_ns: list[int] = field(default_factory=list)
    rss: list[tuple[float, int, int]] = field(default_factory=list)  # (t_s, pid, KiB)
    lines: dict[str, int] = field(default_factory=dict)
    last_sent_ns: dict[tuple[str, int, int], int] = field(default_factory=dict)
    headers: list[dict[str, Any]] = field(default_factory=list)


def _status_counters(statuses: list[Status]) -> dict[str, int] | None:
    return dict(statuses[0].counters) if statuses else None


def run_chaos(
    args: argparse.Namespace, source: LineSource, plan: ChaosPlan, out: Path, stop: threading.Event
) -> ChaosRecord:
    """Run the router, the server and the faulty stream; return what was collected (see the module doc)."""
    keys = ScannerKeys(args.prefix, args.scanner)
    rec = ChaosRecord(source=source, plan=plan, scanner=args.scanner)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args.connect = [endpoint]
    extra = (
        "--scanner",
        args.scanner,
        *(("--cache-dir", args.cache_dir) if args.cache_dir else ()),
        *shlex.split(args.server_args),
    )
    router = SpawnedRouter(endpoint, out / "router.log")
    server = SpawnedServer(args.config, endpoint, out / "server.log", extra, connect=True)
    schedule = fault_schedule(plan)
    with router:
        router.wait_ready(30.0)
        with server:
            server.wait_ready(300.0)
            session = open_client_session(args, "chaos-soak")
            if session is None:
                raise RuntimeError(f"cannot reach smart-router at {endpoint}")
            with session:
                _run_stream(args, session, keys, source, plan, schedule, server, rec, stop)
            rc = server.stop()
            if rc not in (0, None):
                log.warning("smart-server exited with %s; see %s", rc, out / "server.log")
    return rec


def _run_stream(
    args,
    session: zenoh.Session,
    keys: ScannerKeys,
    source: LineSource,
    plan: ChaosPlan,
    schedule: list[Fault],
    server: SpawnedServer,
    rec: ChaosRecord,
    stop: threading.Event,
) -> None:
    collector = OutputCollector(session, keys.prefix, keys.scanner, topics=("poses", "events"))
    stalled: tuple[StalledSubscriber, float, dict] | None = None
    floods: list[threading.Thread] = []
    try:
        with Streamer(session, keys) as streamer:
            if not streamer.wait_for_server(60.0):
                raise RuntimeError(f"no smart-server serves {keys.prefix}/{keys.scanner} (no liveliness token)")
            streamer.warm_up()
            lines = ChaosLines(source, plan, streamer.publish_header, stop, lambda: streamer.matching)
            # The first header waits for the pipeline (template generation on an empty cache is not a fault).
            first = dataclasses.replace(source.header, measurement_uid=f"{source.header.measurement_uid}-m000")
            streamer.publish_header(first)
            if not streamer.wait_configured(first.measurement_uid, args.configure_timeout_s):
                raise RuntimeError(
                    f"the server did not configure {first.measurement_uid} within {args.configure_timeout_s:.0f} s"
                )
            counters = _status_counters(streamer.query_status())
            rec.epochs.append(Epoch(server.pid, 0.0, 0, counters or {}))
            done = threading.Event()
            box: dict[str, Any] = {}

            def stream() -> None:
                try:
                    box["stats"] = streamer.stream(lines, 1.0, stop=stop, on_sent=lines.on_sent)
                except BaseException as exc:  # re-raised on this thread
                    box["error"] = exc
                finally:
                    done.set()

            rec.started_ns = time.time_ns()
            t0 = time.monotonic()
            th = threading.Thread(target=stream, name="chaos-stream", daemon=True)
            th.start()
            pending = list(schedule)
            next_rss = 0.0

            def now_s() -> float:
                return time.monotonic() - t0

            settle: list[float] = []  # s each reading waited for the server's line count to stop growing

            def snapshot(phase: str) -> tuple[dict[str, int] | None, int, bool]:
                """The server's counters and the lines sent, with the stream held and in-flight lines landed;
                the lines after it are counted as sent in ``phase``."""
                held = lines.hold()
                try:
                    status, settle_s = streamer.settled_status(quiet_s=SETTLE_S)
                    settle.append(settle_s)
                    got = _status_counters([status] if status else []), lines.n_sent, held
                    lines.phase = phase
                    return got
                finally:
                    lines.release()

            while not done.wait(0.1):
                for r in collector.take():
                    getattr(rec, r.topic).append(r)
                t = now_s()
                if t >= next_rss:
                    kb = rpt.read_rss_kb(server.pid)
                    if kb is not None:
                        rec.rss.append((t, server.pid, kb))
                    next_rss = t + 1.0
                if stalled is not None and t >= stalled[1]:
                    closed = stalled[0].close()
                    stalled[2].update(released_s=now_s(), closed_cleanly=closed, samples=stalled[0].n_samples)
                    stalled = None
                while pending and pending[0].t_s <= t and not done.is_set():
                    fault = pending.pop(0)
                    entry: dict[str, Any] = {"t_s": now_s(), "kind": fault.kind, **fault.params}
                    rec.faults.append(entry)
                    if fault.kind == "kill":
                        counters, sent, held = snapshot("restart")
                        ep = rec.epochs[-1]
                        ep.end_s, ep.end_sent, ep.end_counters, ep.killed = now_s(), sent, counters, True
                        ep.exact = ep.exact and held
                        rec.kills_ns.append(time.time_ns())
                        server.kill()
                        entry["pid"] = ep.pid
                        server.__enter__()
                        server.wait_ready(300.0)
                        streamer.wait_for_server(30.0)
                        counters, sent, held = snapshot("up")
                        rec.epochs.append(Epoch(server.pid, now_s(), sent, counters or {}, exact=held))
                        entry["restarted_s"] = now_s()
                    elif fault.kind == "stall":
                        if stalled is None:
                            sub = StalledSubscriber(args, keys, fault.params["variant"])
                            stalled = (sub, now_s() + fault.params["for_s"], entry)
                        else:
                            entry["skipped"] = "a stalled subscriber is already attached"
                    elif fault.kind == "te_change":
                        lines.request_te_change()
                    elif fault.kind == "flood":

                        def flood(e=entry, n=fault.params["queries"]) -> None:
                            e.update(status_flood(session, keys, n))

                        floods.append(threading.Thread(target=flood, name="flood", daemon=True))
                        floods[-1].start()
                    elif fault.kind == "burst":
                        lines.burst_rate = fault.params["rate"]
                        lines.burst_until = time.monotonic() + fault.params["for_s"]
            th.join()
            if "error" in box:
                raise box["error"]
            if stalled is not None:
                stalled[2].update(released_s=now_s(), closed_cleanly=stalled[0].close(), samples=stalled[0].n_samples)
                stalled = None
            for f in floods:
                f.join(15.0)
            # The last frames are still in flight; then the last server's counters.
            time.sleep(2.0)
            rec.ended_ns = time.time_ns()
            ep = rec.epochs[-1]
            status, settle_s = streamer.settled_status(quiet_s=SETTLE_S)
            settle.append(settle_s)
            ep.end_counters = _status_counters([status] if status else [])
            ep.end_s, ep.end_sent = now_s(), lines.n_sent
            for r in collector.take():
                getattr(rec, r.topic).append(r)
            rec.lines = {
                "generated": lines.n_generated,
                "sent": lines.n_sent,
                "dropped_on_purpose": lines.n_dropped,
                "duplicated": lines.n_duplicated,
                "reordered_frames": lines.n_reordered_frames,
                **{f"sent_{k}": v for k, v in lines.n_sent_by.items()},
            }
            rec.last_sent_ns = dict(lines.last_sent_ns)
            rec.headers = list(lines.headers)
            rec.faults.append({"t_s": now_s(), "kind": "end", "held_s": lines.held_s})
            rec.lines["count_settled_max_s"] = round(max(settle, default=0.0), 2)
    finally:
        if stalled is not None:
            stalled[0].close()
        collector.close()


# ---------------------------------------------------------------------------------------------- analysis
def line_accounting(rec: ChaosRecord) -> dict[str, Any]:
    """Lines sent vs counted by the server, per server process and in all, every line not counted named.

    ``lost_in_epochs`` = lines sent while a server process was up (between the two readings of its
    counters) minus what it counted as received (``<scanner>.lines_received``: every sample its subscriber
    got, malformed or discarded ones included, each of those on a counter of its own). Of those,
    ``unmatched_while_up`` were put while the scanner's session knew no subscriber on the lines key (Zenoh
    drops such a put by design); ``lost_silently`` is the rest, which no one names.

    The lines sent during restarts (from the reading before a kill to the first reading of the next
    process) are split by the same matching status: ``during_restarts.unmatched`` (no subscriber: dropped by
    Zenoh at the scanner's session), ``during_restarts.to_next_server`` (counted by the new server before
    its first reading) and ``during_restarts.to_killed_server`` (put while the killed server's subscriber was
    still declared, before its death reached the scanner's session through the router: they went down the
    killed process's link). ``explained`` is whether those three add up to what was sent.
    """
    key = f"{rec.scanner}."
    per = []
    in_epochs = counted = 0
    complete = exact = True
    to_next = unread = 0
    for i, ep in enumerate(rec.epochs):
        if i > 0:  # a fresh process counts from 0: what it had before its first reading came during the restart
            to_next += ep.start_counters.get(f"{key}lines_received", 0)
        if ep.end_counters is None or ep.end_sent is None:
            complete = False
            per.append({"pid": ep.pid, "complete": False})
            continue
        sent = ep.end_sent - ep.start_sent
        # The scanner's own counters and the session manager's (one scanner streams here).
        delta = {
            k[len(key) :] if k.startswith(key) else k: v - ep.start_counters.get(k, 0)
            for k, v in ep.end_counters.items()
            if (k.startswith(key) or k.startswith("sessions.")) and v - ep.start_counters.get(k, 0)
        }
        key_rx = f"{key}lines_received"
        if sent and key_rx not in ep.end_counters:  # the reading got no count of this scanner's lines at all
            complete = False
            unread += sent
            per.append({"pid": ep.pid, "complete": False, "lines_sent": sent, "why": "no line count read"})
            continue
        got = delta.get("lines_received", 0)
        in_epochs += sent
        counted += got
        exact = exact and ep.exact
        per.append(
            {
                "pid": ep.pid,
                "complete": True,
                "exact": ep.exact,
                "start_s": ep.start_s,
                "end_s": ep.end_s,
                "killed": ep.killed,
                "lines_sent": sent,
                "lines_counted": got,
                "lost": sent - got,
                "counters": delta,
            }
        )
    sent_total = rec.lines.get("sent", 0)
    unmatched_up = rec.lines.get("sent_up_unmatched", 0)
    restart_matched = rec.lines.get("sent_restart_matched", 0)
    restarts = {
        "sent": sent_total - in_epochs - unread,
        "unmatched": rec.lines.get("sent_restart_unmatched", 0),
        "to_next_server": to_next,
        "to_killed_server": restart_matched - to_next,
    }
    restarts["explained"] = (
        restarts["sent"] == restarts["unmatched"] + restart_matched and restarts["to_killed_server"] >= 0
    )
    lost = in_epochs - counted if complete else None
    return {
        "generated": rec.lines.get("generated", 0),
        "sent": sent_total,
        "dropped_on_purpose": rec.lines.get("dropped_on_purpose", 0),
        "duplicated": rec.lines.get("duplicated", 0),
        "reordered_frames": rec.lines.get("reordered_frames", 0),
        "sent_while_server_up": in_epochs,
        "sent_during_restarts": sent_total - in_epochs - unread,
        "sent_while_unread": unread,  # in server processes whose counters could not be read
        "during_restarts": restarts,
        "counted_by_server": counted,
        "lost_in_epochs": lost,
        "unmatched_while_up": unmatched_up,
        "lost_silently": None if lost is None else lost - unmatched_up,
        "exact": exact,
        "count_settled_max_s": rec.lines.get("count_settled_max_s"),
        "per_server_process": per,
    }


def server_line_accounts(rec: ChaosRecord) -> dict[str, Any]:
    """What the server's ``measurement_lines`` events (one per measurement that ended) say was missing."""
    accounts = [r.message.context for r in rec.events if r.message.code == "measurement_lines"]
    unseen = [
        {"uid": a.get("measurement_uid"), "frames_unseen": a.get("frames_unseen")}
        for a in accounts
        if a.get("frames_unseen")
    ]
    return {
        "measurements": len(accounts),
        "lines_expected": sum(int(a.get("lines_expected", 0)) for a in accounts),
        "lines_missing": sum(int(a.get("lines_missing", 0)) for a in accounts),
        "lines_missing_in_frames": sum(int(a.get("lines_missing_in_frames", 0)) for a in accounts),
        "frames_unseen": sum(int(a.get("frames_unseen", 0)) for a in accounts),
        "with_frames_unseen": unseen[:20],
    }


def _true_positions(source: LineSource, plane: int, frame: int) -> np.ndarray | None:
    true_mm = source.truth_positions(plane, frame)
    if true_mm is None:
        return None
    header = source.header
    return header.planes[plane].to_plane_mm(true_mm) if len(header.planes) == 1 else true_mm


def _reported(p, planar: bool) -> tuple[list, np.ndarray]:
    devs = [d for d in p.devices if d.state != DeviceState.LOST]
    pos = np.asarray([d.plane_mm if planar else d.position_mm for d in devs], dtype=np.float64)
    return devs, pos


def tracking_integrity(rec: ChaosRecord) -> dict[str, Any]:
    """``tracking`` reports far from every true device, and identity changes with and without an event."""
    from scipy.optimize import linear_sum_assignment

    from smarttrack.pipelines.evaluation import track_identity

    src = rec.source
    planar = len(src.header.planes) == 1
    resets = sorted(r.received_ns for r in rec.events if r.message.code == "identity_reset")
    n_tracking = n_off = 0
    worst_mm = 0.0  # of every tracking report, off or not
    off_examples: list[dict[str, Any]] = []
    changes: list[dict[str, Any]] = []
    owner: dict[str, dict[int, int]] = {}  # uid -> true device -> track id
    prev_ns: dict[str, int] = {}
    for r in sorted(rec.poses, key=lambda r: r.received_ns):
        p = r.message
        truth = _true_positions(src, p.plane, p.frame)
        if truth is None or src.n_devices < 1:
            continue
        truth = truth[: src.n_devices]
        devs, pos = _reported(p, planar)
        for d, xy in zip(devs, pos, strict=True):
            if d.state != DeviceState.TRACKING:
                continue
            n_tracking += 1
            off = float(np.linalg.norm(truth - xy, axis=-1).min())
            worst_mm = max(worst_mm, off)
            if off > TRACKING_OFF_MM:
                n_off += 1
                if len(off_examples) < 10:
                    off_examples.append({"uid": p.measurement_uid, "frame": p.frame, "id": d.id, "off_mm": off})
        if not devs:
            continue
        if len(devs) == len(truth):
            pairs = list(enumerate(track_identity(truth, pos)))
        else:
            rows, cols = linear_sum_assignment(np.linalg.norm(pos[:, None] - truth[None], axis=-1))
            pairs = list(zip(rows, cols, strict=True))
        mine = owner.setdefault(p.measurement_uid, {})
        since = prev_ns.get(p.measurement_uid, r.received_ns)
        for i, dev in pairs:
            if np.linalg.norm(pos[i] - truth[dev]) > IDENTITY_GATE_MM:
                continue
            tid = devs[i].id
            if dev in mine and mine[dev] != tid:
                explained = any(since <= t <= r.received_ns + EVENT_WINDOW_S * 1e9 for t in resets)
                changes.append(
                    {
                        "uid": p.measurement_uid,
                        "frame": p.frame,
                        "device": int(dev),
                        "old_id": mine[dev],
                        "new_id": tid,
                        "with_event": explained,
                    }
                )
            mine[dev] = tid
        prev_ns[p.measurement_uid] = r.received_ns
    silent = [c for c in changes if not c["with_event"]]
    return {
        "tracking_reports": n_tracking,
        "tracking_off_2mm": n_off,
        "tracking_max_mm": worst_mm,
        "tracking_off_examples": off_examples,
        "identity_changes": len(changes),
        "identity_changes_silent": len(silent),
        "frames_with_silent_identity_changes": len({(c["uid"], c["frame"]) for c in silent}),
        "identity_reset_events": len(resets),
        "identity_change_examples": changes[:10],
    }


def pose_gaps(rec: ChaosRecord, top: int = 5) -> dict[str, Any]:
    """Gaps between consecutive poses here; those spanning a kill are the restarts, the rest count.

    Each of the longest says what was going on (faults, headers) and where the time went, from the pose that
    ended it: ``frames_between`` (frames of that stream skipped: dropped or not posed), ``lines_sent_gap_ms``
    (between the last lines of the two frames at the scanner side: a late scanner), ``server_wait_ms`` (its
    last line received -> published, less processing: held while configuring, queued), ``processing_ms``
    and ``delivery_ms`` (published -> received here).
    """
    poses = sorted(rec.poses, key=lambda r: r.received_ns)
    if len(poses) < 2:
        return {"longest_outside_restarts_ms": None, "restarts": [], "longest": []}
    kills = np.asarray(rec.kills_ns, dtype=np.int64)
    gaps = []
    restarts = []
    for pa, pb in zip(poses[:-1], poses[1:], strict=True):
        a, b = pa.received_ns, pb.received_ns
        spans_kill = bool(((kills >= a) & (kills <= b)).any()) if len(kills) else False
        if spans_kill:
            restarts.append(
                {
                    "kill_to_pose_s": float((b - kills[(kills >= a) & (kills <= b)][0]) / 1e9),
                    "gap_ms": float((b - a) / 1e6),
                }
            )
        else:
            gaps.append((int(b - a), int(a), pa.message, pb.message))
    gaps.sort(key=lambda g: -g[0])
    longest = []
    for g, a, ma, mb in gaps[:top]:
        b = a + g  # the ending pose's receive time
        at_s = (a - rec.started_ns) / 1e9
        during = [
            f["kind"] + (f"({f['variant']})" if "variant" in f else "")
            for f in rec.faults
            if f["kind"] in ("stall", "flood", "burst", "te_change")
            and f["t_s"] - 1.0 <= at_s <= f["t_s"] + f.get("for_s", 1.0) + 1.0
        ]
        during += [h["why"] for h in rec.headers if a - 1e9 <= h["time_ns"] <= a + g]
        sent_a = rec.last_sent_ns.get((ma.measurement_uid, ma.plane, ma.frame))
        sent_b = rec.last_sent_ns.get((mb.measurement_uid, mb.plane, mb.frame))
        lat = mb.latency
        longest.append(
            {
                "gap_ms": g / 1e6,
                "at_s": at_s,
                "during": sorted(set(during)),
                "frames": f"{ma.measurement_uid}:{ma.frame} -> {mb.measurement_uid}:{mb.frame}",
                "frames_between": mb.frame - ma.frame - 1 if mb.measurement_uid == ma.measurement_uid else None,
                "lines_sent_gap_ms": None if sent_a is None or sent_b is None else (sent_b - sent_a) / 1e6,
                "server_wait_ms": (lat.published_ns - lat.last_line_received_ns) / 1e6 - lat.processing_ms,
                "processing_ms": lat.processing_ms,
                "delivery_ms": (b - lat.published_ns) / 1e6,
            }
        )
    return {"longest_outside_restarts_ms": gaps[0][0] / 1e6 if gaps else None, "restarts": restarts, "longest": longest}


def header_to_pose_s(rec: ChaosRecord) -> dict[str, list[float | None]]:
    """Per header sent, by why: s until the first pose of a frame whose lines all went out after it (None: none).

    A TE change sent before the first pose of its measurement (the fault fell on a new measurement's first
    frames, its pipeline still configuring) is ``te_change_at_start``: its pose waits for that configure.
    """
    poses = sorted(rec.poses, key=lambda r: r.received_ns)
    first_pose_ns: dict[str, int] = {}
    for r in poses:
        first_pose_ns.setdefault(r.message.measurement_uid, r.received_ns)
    out: dict[str, list[float | None]] = {}
    for h in rec.headers:
        first = next(
            (
                r.received_ns
                for r in poses
                if r.received_ns > h["time_ns"]
                and r.message.measurement_uid == h["uid"]
                and rec.last_sent_ns.get((h["uid"], r.message.plane, r.message.frame), 0) > h["time_ns"]
            ),
            None,
        )
        # A header of the last moments has no frame after it: not a figure.
        if first is None and h["time_ns"] > rec.ended_ns - 5e9:
            continue
        why = h["why"]
        if why == "te_change" and first_pose_ns.get(h["uid"], h["time_ns"]) >= h["time_ns"]:
            why = "te_change_at_start"
        out.setdefault(why, []).append(None if first is None else (first - h["time_ns"]) / 1e9)
    return out


def pose_latency(rec: ChaosRecord) -> dict[str, float]:
    e2e = [
        (r.received_ns - rec.last_sent_ns[k]) / 1e6
        for r in rec.poses
        if (k := (r.message.measurement_uid, r.message.plane, r.message.frame)) in rec.last_sent_ns
    ]
    return rpt.latency_summary(np.asarray(e2e, dtype=np.float64))


def rss_over_time(rec: ChaosRecord) -> dict[str, Any]:
    per: dict[int, list[tuple[float, int]]] = {}
    for t, pid, kb in rec.rss:
        per.setdefault(pid, []).append((t, kb))
    procs = [
        {
            "pid": pid,
            "from_s": s[0][0],
            "to_s": s[-1][0],
            "start_mib": s[0][1] / 1024,
            "end_mib": s[-1][1] / 1024,
            "max_mib": max(kb for _, kb in s) / 1024,
        }
        for pid, s in per.items()
    ]
    return {
        "max_mib": max((kb for *_, kb in rec.rss), default=0) / 1024,
        "per_server_process": procs,
        "samples": len(rec.rss),
    }


def analyze_chaos(rec: ChaosRecord) -> dict[str, Any]:
    """The report of a chaos run (JSON-like); ``goals`` says which of the three zero-goals were met."""
    lines = line_accounting(rec)
    integrity = tracking_integrity(rec)
    gaps = pose_gaps(rec)
    frames_sent = len(rec.last_sent_ns)
    posed = {(r.message.measurement_uid, r.message.plane, r.message.frame) for r in rec.poses}
    events: dict[str, int] = {}
    for r in rec.events:
        events[f"{r.message.level}:{r.message.code}"] = events.get(f"{r.message.level}:{r.message.code}", 0) + 1
    report = {
        "settings": dataclasses.asdict(rec.plan),
        "source": {
            "name": rec.source.name,
            "matrix": list(rec.source.header.matrix),
            "frames_per_pass": len(frames_of(rec.source)),
            "n_devices": rec.source.n_devices,
        },
        "duration_s": (rec.ended_ns - rec.started_ns) / 1e9,
        "lines": lines,
        "server_line_accounts": server_line_accounts(rec),
        "frames": {
            "sent": frames_sent,
            "posed": len(posed & set(rec.last_sent_ns)),
            "poses_received": len(rec.poses),
            "measurements": sum(1 for h in rec.headers if h["why"] == "new_measurement"),
        },
        "integrity": integrity,
        "pose_gaps": gaps,
        "header_to_pose_s": header_to_pose_s(rec),
        "latency_end_to_end_ms": pose_latency(rec),
        "server_rss": rss_over_time(rec),
        "faults": _fault_counts(rec.faults),
        "events": events,
    }
    report["goals"] = {
        "lines_lost_silently==0": lines["lost_silently"] == 0,
        "tracking_off_2mm==0": integrity["tracking_off_2mm"] == 0,
        "silent_identity_changes==0": integrity["identity_changes_silent"] == 0,
    }
    return report


def _fault_counts(faults: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for f in faults:
        if f["kind"] != "end":
            name = f["kind"] + (f"_{f['variant']}" if "variant" in f else "")
            out[name] = out.get(name, 0) + 1
    return out


def format_chaos(report: dict[str, Any]) -> str:
    ln, it, gaps, lat, rss = (
        report["lines"],
        report["integrity"],
        report["pose_gaps"],
        report["latency_end_to_end_ms"],
        report["server_rss"],
    )

    rs, sa = ln["during_restarts"], report["server_line_accounts"]

    def f(v, fmt=".1f"):
        return "-" if v is None else format(v, fmt)

    out = [
        f"chaos soak: {report['source']['name']}, {report['duration_s']:.0f} s, faults "
        + ", ".join(f"{k} {v}" for k, v in report["faults"].items()),
        f"lines: sent {ln['sent']} (generated {ln['generated']}, dropped on purpose {ln['dropped_on_purpose']}, "
        f"duplicated {ln['duplicated']}, {ln['reordered_frames']} frames reordered); sent while a server was up "
        f"{ln['sent_while_server_up']}, counted by the server {ln['counted_by_server']}, during restarts "
        f"{ln['sent_during_restarts']}" + ("" if ln["exact"] else " (a reading raced lines in flight: not exact)"),
        "during restarts: "
        + (
            f"{rs['unmatched']} put with no subscriber matching (dropped by Zenoh), {rs['to_next_server']} counted "
            f"by the next server before its first reading, {rs['to_killed_server']} routed to the killed server"
            + ("" if rs["explained"] else " (do not add up)")
        ),
        f"lines lost while a server was up: {ln['lost_in_epochs']}, of them {ln['unmatched_while_up']} put with no "
        f"subscriber matching; lost silently: {ln['lost_silently']} (each reading waited until the server's line "
        f"count stopped growing: at most {f(ln.get('count_settled_max_s'), '.1f')} s)",
        f"server's measurement_lines: {sa['measurements']} measurements, {sa['lines_missing']} of "
        f"{sa['lines_expected']} lines missing ({sa['lines_missing_in_frames']} in frames that arrived, "
        f"{sa['frames_unseen']} frames of which no line arrived)",
        f"frames: {report['frames']['posed']}/{report['frames']['sent']} posed, "
        f"{report['frames']['measurements']} measurements",
        f"tracking reports > {TRACKING_OFF_MM:g} mm from a true device: {it['tracking_off_2mm']} of "
        f"{it['tracking_reports']} (the worst {it['tracking_max_mm']:.2f} mm)",
        f"identity changes without identity_reset: {it['identity_changes_silent']} in "
        f"{it['frames_with_silent_identity_changes']} frames (of {it['identity_changes']}; "
        f"{it['identity_reset_events']} identity_reset events)",
        f"longest pose gap outside restarts: {f(gaps['longest_outside_restarts_ms'])} ms; "
        + "; ".join(
            f"{g['gap_ms']:.0f} ms at {g['at_s']:.0f} s ({', '.join(g['during']) or 'no fault'}; {_gap_cause(g)})"
            for g in gaps["longest"][:3]
        ),
        "restarts: kill -> first pose " + ", ".join(f"{r['kill_to_pose_s']:.1f} s" for r in gaps["restarts"]),
        "header -> first pose of a frame after it: "
        + "; ".join(
            f"{why} median {f(_median(v), '.2f')} s, max {f(_max(v), '.2f')} s ({len(v)}"
            + (f", {v.count(None)} never" if None in v else "")
            + ")"
            for why, v in report["header_to_pose_s"].items()
        ),
        f"pose latency end to end: p50 {f(lat.get('p50'))} ms, p99 {f(lat.get('p99'))} ms, "
        f"max {f(lat.get('max'))} ms (n {lat.get('n', 0)})",
        f"server RSS: max {rss['max_mib']:.0f} MiB; per process "
        + ", ".join(
            f"{p['start_mib']:.0f}->{p['end_mib']:.0f} (max {p['max_mib']:.0f})" for p in rss["per_server_process"]
        )
        + " MiB",
        "goals: " + ", ".join(f"{k} {'ok' if v else 'MISSED'}" for k, v in report["goals"].items()),
    ]
    return "\n".join(out) + "\n"


def _gap_cause(g: dict[str, Any]) -> str:
    """Where a pose gap's time went, in words (from :func:`pose_gaps`)."""

    def ms(v) -> str:
        return "-" if v is None else f"{v:.0f}"

    skipped = g.get("frames_between")
    return (
        f"{'-' if skipped is None else skipped} frames between, lines {ms(g.get('lines_sent_gap_ms'))} ms apart "
        f"at the scanner, server wait {ms(g.get('server_wait_ms'))} + processing {ms(g.get('processing_ms'))} ms, "
        f"delivery {ms(g.get('delivery_ms'))} ms"
    )


def _median(v: list[float | None]) -> float | None:
    got = [x for x in v if x is not None]
    return float(np.median(got)) if got else None


def _max(v: list[float | None]) -> float | None:
    got = [x for x in v if x is not None]
    return max(got) if got else None


def write_chaos(report: dict[str, Any], rec: ChaosRecord, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "report.json", out / "report.txt", out / "faults.jsonl", out / "server_rss.csv"]
    paths[0].write_text(json.dumps(report, indent=2, default=str))
    paths[1].write_text(format_chaos(report))
    paths[2].write_text("".join(json.dumps(f, default=str) + "\n" for f in rec.faults))
    paths[3].write_text("t_s,pid,rss_kb\n" + "".join(f"{t:.1f},{pid},{kb}\n" for t, pid, kb in rec.rss))
    if rec.rss:
        try:
            paths.append(rpt.plot_rss([(t, kb) for t, _, kb in rec.rss], out / "server_rss.png", 0.0))
        except ImportError as exc:  # the figure is extra: the numbers are in report.json and server_rss.csv
            print(f"smart-client chaos-soak: no server_rss.png ({exc})", file=sys.stderr)
    return paths


def run(args: argparse.Namespace) -> int:
    plan = ChaosPlan(
        duration_s=args.duration_s,
        seed=args.seed,
        kill_every_s=args.kill_every_s,
        stall_every_s=args.stall_every_s,
        stall_s=args.stall_s,
        te_change_every_s=args.te_change_every_s,
        flood_every_s=args.flood_every_s,
        flood_queries=args.flood_queries,
        burst_every_s=args.burst_every_s,
        burst_s=args.burst_s,
        burst_rate=args.burst_rate,
        p_drop=args.p_drop,
        p_duplicate=args.p_duplicate,
        p_reorder=args.p_reorder,
    )
    stop = stop_on_signals()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"simulating scenario {args.scenario} ({args.frames} frames per pass) ...", file=sys.stderr)
    source = scenario_source(
        args.scenario, n_frames=args.frames, seed=args.seed, small=args.small, cache_dir=args.streams_dir
    )
    # This process is scanner and navigation client: a full collection scanning the imports and the stream
    # in memory would hold back both the lines and the poses' receive times (smarttrack.server.memory).
    freeze_long_lived()
    print(f"chaos soak for {plan.duration_s:.0f} s through smart-router; logs in {out}", file=sys.stderr)
    try:
        rec = run_chaos(args, source, plan, out, stop)
    except RuntimeError as exc:
        print(f"smart-client chaos-soak: {exc}", file=sys.stderr)
        return 1
    report = analyze_chaos(rec)
    paths = write_chaos(report, rec, out)
    print(format_chaos(report), end="")
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "chaos-soak",
        help="real-time stream through smart-router with random faults",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--duration-s", type=float, default=1800.0, help="wall time to stream (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--config", default="spheres", metavar="CHAIN", help="chain of the server (default: %(default)s)")
    p.add_argument(
        "--scenario", default="spheres-linear", help="scenario, one pass per measurement (default: %(default)s)"
    )
    p.add_argument("--frames", type=int, default=128, help="frames per plane in one pass (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seeds the scenario and the fault schedule")
    p.add_argument("--small", action="store_true", help="the small 64 x 64 protocol instead of the paper's")
    p.add_argument(
        "--streams-dir",
        default="out/streams",
        metavar="DIR",
        help="reuse simulated streams kept there as MRD files (default: %(default)s)",
    )
    p.add_argument("--cache-dir", default=None, metavar="DIR", help="cache directory of the server")
    p.add_argument(
        "--server-args",
        default="",
        metavar="ARGS",
        help="more smart-server arguments, one string (e.g. '--max-queued-frames 4')",
    )
    p.add_argument("--prefix", default=keyspace.DEFAULT_PREFIX)
    p.add_argument("--scanner", default="chaos", help="scanner id to stream as (default: %(default)s)")
    p.add_argument(
        "--configure-timeout-s",
        type=float,
        default=300.0,
        help="how long the server may take to configure the first measurement",
    )
    d = ChaosPlan()
    f = p.add_argument_group("faults (every ...: mean interval in s of wall time; 0 turns a fault off)")
    f.add_argument("--kill-every-s", type=float, default=d.kill_every_s, help="SIGKILL and restart the server")
    f.add_argument("--stall-every-s", type=float, default=d.stall_every_s, help="attach a stalled subscriber")
    f.add_argument("--stall-s", type=float, default=d.stall_s, help="how long it stays attached")
    f.add_argument(
        "--te-change-every-s", type=float, default=d.te_change_every_s, help=f"same uid, every TE +{TE_CHANGE_MS} ms"
    )
    f.add_argument("--flood-every-s", type=float, default=d.flood_every_s, help="a flood of status queries")
    f.add_argument("--flood-queries", type=int, default=d.flood_queries)
    f.add_argument("--burst-every-s", type=float, default=d.burst_every_s, help="stream faster than real time")
    f.add_argument("--burst-s", type=float, default=d.burst_s)
    f.add_argument("--burst-rate", type=float, default=d.burst_rate)
    f.add_argument("--p-drop", type=float, default=d.p_drop, help="per frame: drop 1-3 lines on purpose")
    f.add_argument("--p-duplicate", type=float, default=d.p_duplicate, help="per frame: send 1-3 lines twice")
    f.add_argument("--p-reorder", type=float, default=d.p_reorder, help="per frame: shuffle its lines")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
