"""``smart-client bench-fanout``: does a stalled consumer keep a healthy one from getting its poses?

    smart-client bench-fanout [--variants none,callback,fifo,sigstop,deadlink] [--duration-s 60]
                              [--scenario spheres-linear --config configs/spheres.toml] [--small]
                              [--status-flood N] [--out out/fanout]

Starts a real ``smart-server`` on a free loopback port, streams a simulated scenario to it in real time
(one continuing measurement, looped), and keeps a *healthy* subscriber on ``poses`` and ``events`` for the
whole run. For each variant in turn it attaches a second, misbehaving subscriber on every output of the
scanner (``poses``, ``images/**``, ``metrics``, ``events``) for ``--duration-s``, then removes it and lets
the server settle for ``--settle-s``:

- ``none``: no second subscriber (the reference on this machine);
- ``callback``: its callback blocks the Zenoh receive thread forever from the first sample on;
- ``fifo``: a FifoChannel handler that is never drained;
- ``sigstop``: a well-behaved subscriber process, stopped with SIGSTOP (SIGCONT at the end);
- ``deadlink``: a well-behaved subscriber behind a TCP relay that stops forwarding both ways (the link
  is dead, no FIN, no RST: what a pulled cable looks like);
- ``flood``: ``--status-flood`` status queries sent at once, again and again, by a second client.

For each window it prints the frames whose last line was sent inside it (``expected``), how many of their
poses the healthy subscriber got (``received``), the longest gap between two poses it received, the pose
latency p50/p99 (last line of the frame sent -> pose received, one host clock) and the server events seen.
The goal is every pose and a longest gap <= 200 ms. The misbehaving subscribers run as child processes
of this command (``--child MODE``), so that a blocked or stopped one is a separate Zenoh client as a real
navigation client would be.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from smarttrack.protocol import keys as pkeys
from smarttrack.protocol.codec import decode
from smarttrack.protocol.messages import Event, PoseFrame
from smarttrack.transport.signals import stop_on_signals

from .live import SpawnedServer, free_port
from .streamer import LineSource, Streamer, looped

log = logging.getLogger(__name__)

VARIANTS = ("none", "callback", "fifo", "sigstop", "deadlink", "flood")
CHILD_MODES = ("callback", "fifo", "drain")
GOAL_GAP_MS = 200.0
OUTPUT_TOPICS = ("poses", "images/**", "metrics", "events")


def client_config(endpoint: str) -> zenoh.Config:
    """A Zenoh client of ``endpoint`` with multicast scouting off and shared memory off.

    Without shared memory a loopback client behaves as one on another host: every output crosses its TCP
    link. (With it, payloads over 3 KiB go through a 16 MiB pool and only their descriptors through TCP,
    so a stalled client takes that much longer to fill its link.)
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "10000")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("timestamping/enabled", "true")
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return conf


# ------------------------------------------------------------------------------------------- the stallers
def run_child(mode: str, endpoint: str, prefix: str, scanner: str) -> int:
    """The misbehaving subscriber (a child process): subscribe to every output, then misbehave.

    Prints ``ready <zid>`` once subscribed, then never returns on its own (the parent kills it).
    """
    if mode not in CHILD_MODES:
        raise ValueError(f"child mode must be one of {CHILD_MODES}, got {mode!r}")
    session = zenoh.open(client_config(endpoint))
    block = threading.Event()  # never set: the blocking callback waits on it forever
    n = [0]

    def blocking(_sample: zenoh.Sample) -> None:
        block.wait()

    def draining(_sample: zenoh.Sample) -> None:
        n[0] += 1

    subs = []
    for topic in OUTPUT_TOPICS:
        key = f"{prefix}/{scanner}/{topic}"
        if mode == "fifo":
            handler: Any = zenoh.handlers.FifoChannel(16)
        elif mode == "callback":
            # On Zenoh's own receive thread (indirect=False): it blocks that thread at once, where the default
            # indirect callback first fills a ~256-sample channel of its own.
            handler = zenoh.handlers.Callback(blocking, indirect=False)
        else:
            handler = draining
        subs.append(session.declare_subscriber(key, handler))
    print(f"ready {session.zid()}", flush=True)
    while True:
        time.sleep(3600)


class Relay:
    """A TCP relay on 127.0.0.1 to ``target_port``; :meth:`freeze` makes it stop forwarding both ways."""

    def __init__(self, target_port: int):
        self.target_port = target_port
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._frozen = threading.Event()
        self._closed = threading.Event()
        self._sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, name="relay-accept", daemon=True).start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                a, _ = self._listener.accept()
            except OSError:
                return
            b = socket.create_connection(("127.0.0.1", self.target_port))
            self._sockets += [a, b]
            for src, dst in ((a, b), (b, a)):
                threading.Thread(target=self._pump, args=(src, dst), name="relay-pump", daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while not self._closed.is_set():
            if self._frozen.is_set():
                self._closed.wait(0.05)
                continue
            try:
                data = src.recv(65536)
                if not data:
                    return
                dst.sendall(data)
            except OSError:
                return

    def freeze(self) -> None:
        self._frozen.set()

    def close(self) -> None:
        self._closed.set()
        for s in [self._listener, *self._sockets]:
            try:
                s.close()
            except OSError:
                pass


class Staller:
    """One misbehaving subscriber of a bench window (a child process, a relay, or a status flood)."""

    def __init__(self, variant: str, endpoint: str, port: int, prefix: str, scanner: str, flood_n: int = 1000):
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        self.variant = variant
        self.zid: str | None = None
        self.proc: subprocess.Popen | None = None
        self.relay: Relay | None = None
        self._flood_stop = threading.Event()
        self._flood_thread: threading.Thread | None = None
        self.n_queries = 0
        self.n_replies = 0
        if variant == "none":
            return
        if variant == "flood":
            self._flood_thread = threading.Thread(
                target=self._flood, args=(endpoint, prefix, scanner, flood_n), name="status-flood", daemon=True
            )
            self._flood_thread.start()
            return
        mode = {"callback": "callback", "fifo": "fifo"}.get(variant, "drain")
        ep = endpoint
        if variant == "deadlink":
            self.relay = Relay(port)
            ep = f"tcp/127.0.0.1:{self.relay.port}"
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "smarttrack.client.fanout_bench",
                "--child",
                mode,
                "-e",
                ep,
                "--prefix",
                prefix,
                "--scanner",
                scanner,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if not line.startswith("ready"):
            self.close()
            raise RuntimeError(f"the {variant} subscriber did not start (got {line!r})")
        self.zid = line.split()[1]
        time.sleep(0.5)  # its subscriptions reach the server's router
        if variant == "sigstop":
            self.proc.send_signal(signal.SIGSTOP)
        elif variant == "deadlink":
            self.relay.freeze()

    def _flood(self, endpoint: str, prefix: str, scanner: str, n: int) -> None:
        with zenoh.open(client_config(endpoint)) as session:
            self.zid = str(session.zid())
            key = f"{prefix}/{scanner}/status"
            while not self._flood_stop.is_set():
                handlers = [session.get(key, timeout=5.0) for _ in range(n)]
                self.n_queries += n
                for h in handlers:
                    self.n_replies += sum(1 for r in h if r.ok is not None)

    def close(self) -> None:
        self._flood_stop.set()
        if self._flood_thread is not None:
            self._flood_thread.join(30)
        if self.proc is not None:
            if self.variant == "sigstop":
                self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
            self.proc.wait(10)
            if self.proc.stdout is not None:
                self.proc.stdout.close()
        if self.relay is not None:
            self.relay.close()


# --------------------------------------------------------------------------------- the healthy subscriber
class HealthySubscriber:
    """Poses and events of one scanner, stamped on arrival (``time.time_ns()``), from its own session."""

    def __init__(self, session: zenoh.Session, prefix: str, scanner: str):
        self._lock = threading.Lock()
        self.poses: list[tuple[int, int, int]] = []  # (plane, frame, received_ns)
        self.server_ms: dict[tuple[int, int], float] = {}  # last line received -> pose published, server clock
        self.events: list[tuple[int, Event]] = []
        self._subs = [
            session.declare_subscriber(f"{prefix}/{scanner}/poses", self._on_pose),
            session.declare_subscriber(f"{prefix}/{scanner}/events", self._on_event),
        ]

    def _on_pose(self, sample: zenoh.Sample) -> None:
        t = time.time_ns()
        try:
            p = decode(sample.payload.to_bytes(), PoseFrame)
        except ValueError:
            return
        with self._lock:
            self.poses.append((p.plane, p.frame, t))
            self.server_ms[(p.plane, p.frame)] = (p.latency.published_ns - p.latency.last_line_received_ns) / 1e6

    def _on_event(self, sample: zenoh.Sample) -> None:
        t = time.time_ns()
        try:
            e = decode(sample.payload.to_bytes(), Event)
        except ValueError:
            return
        with self._lock:
            self.events.append((t, e))

    def snapshot(self) -> tuple[list[tuple[int, int, int]], list[tuple[int, Event]], dict[tuple[int, int], float]]:
        with self._lock:
            return list(self.poses), list(self.events), dict(self.server_ms)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


# ------------------------------------------------------------------------------------------- the windows
@dataclass
class Window:
    """What the healthy subscriber saw while one variant was attached."""

    variant: str
    start_ns: int
    end_ns: int
    staller_zid: str | None = None
    expected: int = 0
    received: int = 0
    longest_gap_ms: float = 0.0
    latency_p50_ms: float | None = None
    latency_p99_ms: float | None = None
    server_p99_ms: float | None = None
    events: dict[str, int] = field(default_factory=dict)
    status_queries: int = 0
    status_replies: int = 0

    @property
    def ok(self) -> bool:
        return self.received == self.expected and self.longest_gap_ms <= GOAL_GAP_MS

    def as_dict(self) -> dict[str, Any]:
        d = {
            k: getattr(self, k)
            for k in (
                "variant",
                "staller_zid",
                "expected",
                "received",
                "longest_gap_ms",
                "latency_p50_ms",
                "latency_p99_ms",
                "server_p99_ms",
                "events",
            )
        }
        if self.variant == "flood":
            d.update(status_queries=self.status_queries, status_replies=self.status_replies)
        d["goal_met"] = self.ok
        return d

    def line(self) -> str:
        p50 = "-" if self.latency_p50_ms is None else f"{self.latency_p50_ms:.1f}"
        p99 = "-" if self.latency_p99_ms is None else f"{self.latency_p99_ms:.1f}"
        ev = ", ".join(f"{k} x{v}" for k, v in sorted(self.events.items())) or "none"
        extra = f"  status {self.status_replies}/{self.status_queries} answered" if self.variant == "flood" else ""
        srv = "-" if self.server_p99_ms is None else f"{self.server_p99_ms:.1f}"
        return (
            f"{self.variant:9s} poses {self.received}/{self.expected}  longest gap {self.longest_gap_ms:.0f} ms  "
            f"latency p50 {p50} ms p99 {p99} ms (server p99 {srv} ms)  {'ok' if self.ok else 'MISSED'}  "
            f"events: {ev}{extra}"
        )


def measure_window(
    w: Window,
    sent: dict[tuple[int, int], int],
    poses: list[tuple[int, int, int]],
    events: list[tuple[int, Event]],
    server_ms: dict[tuple[int, int], float] | None = None,
) -> Window:
    """Fill ``w`` from the frames sent (``(plane, frame) -> last line sent_ns``) and what arrived.

    A frame counts if its last line was sent in the window; its pose may arrive after the window ends.
    ``server_ms`` (the poses' own last-line-in -> published time) tells a slow pipeline (a loaded host)
    from a slow delivery.
    The longest gap is between consecutive pose arrivals from the last one before the window to the first
    one after it, so a stall that starts or ends the window is seen whole.
    """
    frames = {k for k, t in sent.items() if w.start_ns <= t <= w.end_ns}
    got: dict[tuple[int, int], int] = {}
    for plane, frame, t in poses:
        got.setdefault((plane, frame), t)
    w.expected = len(frames)
    w.received = len(frames & set(got))
    lat = np.array([(got[k] - sent[k]) / 1e6 for k in frames & set(got)])
    if lat.size:
        w.latency_p50_ms = float(np.percentile(lat, 50))
        w.latency_p99_ms = float(np.percentile(lat, 99))
    srv = np.array([server_ms[k] for k in frames & set(got) if server_ms and k in server_ms])
    if srv.size:
        w.server_p99_ms = float(np.percentile(srv, 99))
    times = sorted(t for _, _, t in poses)
    before = [t for t in times if t < w.start_ns]
    after = [t for t in times if t > w.end_ns]
    inside = [t for t in times if w.start_ns <= t <= w.end_ns]
    span = ([before[-1]] if before else [w.start_ns]) + inside + ([after[0]] if after else [w.end_ns])
    w.longest_gap_ms = float(np.max(np.diff(span)) / 1e6) if len(span) > 1 else 0.0
    for t, e in events:
        if w.start_ns <= t <= w.end_ns + int(2e9):
            w.events[e.code] = w.events.get(e.code, 0) + 1
    return w


def run_fanout(
    endpoint: str,
    port: int,
    source: LineSource,
    variants: list[str],
    duration_s: float,
    settle_s: float,
    warmup_s: float,
    prefix: str = pkeys.DEFAULT_PREFIX,
    scanner: str = "scanner0",
    flood_n: int = 1000,
    stop: threading.Event | None = None,
    configure_timeout_s: float = 300.0,
    on_window=None,
) -> list[Window]:
    """Stream ``source`` in real time to the server at ``endpoint`` and measure each variant's window."""
    stop = stop or threading.Event()
    scanner_keys = pkeys.ScannerKeys(prefix, scanner)
    windows: list[Window] = []
    sent: dict[tuple[int, int], int] = {}
    sent_lock = threading.Lock()

    def on_sent(line, sent_ns: int) -> None:
        with sent_lock:
            sent[(line.idx.slice, line.idx.repetition)] = sent_ns

    with zenoh.open(client_config(endpoint)) as scanner_session, zenoh.open(client_config(endpoint)) as healthy_session:
        healthy = HealthySubscriber(healthy_session, prefix, scanner)
        streamer = Streamer(scanner_session, scanner_keys)
        stream_stop = threading.Event()
        try:
            if not streamer.wait_for_server(30.0):
                raise RuntimeError(f"no smart-server serves {prefix}/{scanner}")
            streamer.publish_header(source.header)
            if not streamer.wait_configured(source.header.measurement_uid, configure_timeout_s):
                raise RuntimeError(f"the server did not configure {source.header.measurement_uid}")
            th = threading.Thread(
                target=streamer.stream,
                args=(looped(source, None), 1.0),
                kwargs={"stop": stream_stop, "on_sent": on_sent},
                name="stream",
                daemon=True,
            )
            th.start()
            stop.wait(warmup_s)
            for variant in variants:
                if stop.is_set():
                    break
                staller = Staller(variant, endpoint, port, prefix, scanner, flood_n)
                w = Window(variant, time.time_ns(), 0, staller.zid)
                try:
                    stop.wait(duration_s)
                finally:
                    w.end_ns = time.time_ns()
                    staller.close()
                    w.status_queries, w.status_replies = staller.n_queries, staller.n_replies
                stop.wait(settle_s)
                poses, events, server_ms = healthy.snapshot()
                with sent_lock:
                    sent_now = dict(sent)
                windows.append(measure_window(w, sent_now, poses, events, server_ms))
                if on_window is not None:
                    on_window(windows[-1])
            stream_stop.set()
            th.join(10)
        finally:
            stream_stop.set()
            healthy.close()
            streamer.close()
    return windows


# ---------------------------------------------------------------------------------------------- the CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, from: " + ", ".join(VARIANTS))
    p.add_argument("--duration-s", type=float, default=60.0, help="how long each variant stays attached")
    p.add_argument("--settle-s", type=float, default=3.0, help="pause after each variant")
    p.add_argument("--warmup-s", type=float, default=3.0, help="streaming before the first variant")
    p.add_argument("--scenario", default="spheres-linear", help="simulated scenario to stream (looped)")
    p.add_argument("--frames", type=int, default=None, help="frames per loop of the scenario")
    p.add_argument("--small", action="store_true", help="the 64 x 64 test protocol instead of the paper's")
    p.add_argument("--config", default="configs/spheres.toml", help="the server's tracking chain")
    p.add_argument("--cache-dir", default=None, help="the server's cache (templates)")
    p.add_argument("--streams-dir", default="out/streams", help="cache of simulated streams")
    p.add_argument("--status-flood", type=int, default=1000, help="parallel status queries of the flood variant")
    p.add_argument("--out", default="out/fanout", help="report.json and server.log go here")


def bench(args: argparse.Namespace) -> int:
    from .streamer import scenario_source

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        print(f"bench-fanout: unknown variants {sorted(unknown)}; choose from {', '.join(VARIANTS)}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"simulating {args.scenario} ...", file=sys.stderr)
    source = scenario_source(args.scenario, n_frames=args.frames, seed=0, small=args.small, cache_dir=args.streams_dir)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    extra = ("--cache-dir", args.cache_dir) if args.cache_dir else ()
    load = os.getloadavg()
    with SpawnedServer(args.config, endpoint, out / "server.log", extra) as server:
        server.wait_ready(300.0)
        windows = run_fanout(
            endpoint,
            port,
            source,
            variants,
            args.duration_s,
            args.settle_s,
            args.warmup_s,
            flood_n=args.status_flood,
            stop=stop,
            on_window=lambda w: print(w.line(), flush=True),
        )
    report = {
        "scenario": args.scenario,
        "small": args.small,
        "duration_s": args.duration_s,
        "load_average_1_5_15": list(load),
        "cpus": os.cpu_count(),
        "goal_gap_ms": GOAL_GAP_MS,
        "windows": [w.as_dict() for w in windows],
    }
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(
        f"load average at start {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on {os.cpu_count()} CPUs; "
        f"wrote {out / 'report.json'}"
    )
    return 0 if all(w.ok for w in windows) else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench-fanout",
        help="does a stalled subscriber delay the poses of a healthy one?",
        description=__doc__.split("\n\n")[0],
    )
    add_arguments(p)
    p.set_defaults(func=bench)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m smarttrack.client.fanout_bench", description=__doc__.splitlines()[0])
    p.add_argument("--child", choices=CHILD_MODES, default=None, help=argparse.SUPPRESS)
    p.add_argument("-e", "--endpoint", default=None, help=argparse.SUPPRESS)
    p.add_argument("--prefix", default=pkeys.DEFAULT_PREFIX, help=argparse.SUPPRESS)
    p.add_argument("--scanner", default="scanner0", help=argparse.SUPPRESS)
    p.add_argument("--log-level", default="WARNING")
    add_arguments(p)
    args = p.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.child:
        return run_child(args.child, args.endpoint, args.prefix, args.scanner)
    return bench(args)


if __name__ == "__main__":
    sys.exit(main())
