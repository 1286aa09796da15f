"""``make attack``: a real ``smart-server`` under resource attacks; RSS, liveness and events (prints, no asserts).

    python -m smarttrack.client.attack_bench [--only headerless,scanners,limits,measurements]
                                             [--config spheres] [--cache-dir DIR] [--measurements 30]
                                             [--frames 20] [--rate 1] [--healthy] [--content devices|noise]
                                             [--json FILE] [-- SERVER ARGS ...]

Each attack gets a fresh server (a child process on a free loopback port) so the figures do not mix:

- headerless: 100 valid lines of 16 MiB (128 channels x 16384 samples) for a scanner that never sends a header;
- scanners: the paper protocol's header for 15 new scanner ids;
- limits: one valid header at the protocol's limits (matrix 2048, 65536 profiles);
- measurements: ``--measurements`` measurements of ``--frames`` frames back to back, distinct uids, at
  ``--rate`` times real time (default 1, a scanner's own pace); RSS is also printed after the 5th and the last.

With ``--content devices`` (the default) the measurements and the healthy scanner below stream simulated
spheres in the phantom, so that each frame costs the server what a procedure's does; ``noise`` streams noise
alone (cheaper frames once the chain tests its candidates against the noise).

For each: RSS of the server before, after (once it settled) and at peak (sampled every 50 ms), whether it is
still alive and answers a status query, and the events it published (code: count). With ``--healthy`` a
scanner of its own process and Zenoh session streams the paper protocol in real time through the attack (five
spheres at rest), and the longest gap between its poses is printed. Figures from a loaded machine are indicative.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ATTACKS = ("headerless", "scanners", "limits", "measurements")
BASELINE = "baseline"  # no attack: 10 s of the server as it is (with --healthy: the pose gaps of a quiet server)


def rss_mib(pid: int) -> float:
    """Resident set size of process ``pid`` in MiB (0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class RssSampler:
    """The peak RSS of a process, sampled on a thread."""

    def __init__(self, pid: int, interval_s: float = 0.05):
        self.pid = pid
        self.peak_mib = rss_mib(pid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval_s,), daemon=True)
        self._thread.start()

    def _run(self, interval_s: float) -> None:
        while not self._stop.wait(interval_s):
            self.peak_mib = max(self.peak_mib, rss_mib(self.pid))

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.peak_mib


@dataclass
class AttackResult:
    name: str
    rss_before_mib: float
    rss_after_mib: float = 0.0
    rss_peak_mib: float = 0.0
    alive: bool = False
    answers_status: bool = False
    events: dict[str, int] = field(default_factory=dict)
    notes: dict[str, Any] = field(default_factory=dict)

    def text(self) -> str:
        ok = "yes" if self.alive and self.answers_status else ("alive, no status" if self.alive else "NO")
        ev = ", ".join(f"{k} {v}" for k, v in sorted(self.events.items())) or "none"
        notes = "".join(f"\n    {k}: {v}" for k, v in self.notes.items())
        return (
            f"{self.name}: RSS {self.rss_before_mib:.0f} -> {self.rss_after_mib:.0f} MiB (peak "
            f"{self.rss_peak_mib:.0f}), server alive: {ok}\n    events: {ev}{notes}"
        )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``smart-server`` as a child process on a free loopback port."""

    def __init__(self, config: str, cache_dir: str | None, extra: list[str], log_dir: Path, name: str):
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log_path = log_dir / f"server-{name}.log"
        cmd = [
            sys.executable,
            "-m",
            "smarttrack.server.main",
            "--config",
            config,
            "-l",
            self.endpoint,
            *(["--cache-dir", cache_dir] if cache_dir else []),
            *extra,
        ]
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            cmd, stdout=self._log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1")
        )

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if "smart-server ready" in self.log_path.read_text():
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"smart-server exited with {self.proc.returncode}; see {self.log_path}")
            time.sleep(0.1)
        raise RuntimeError(f"smart-server not ready within {timeout_s} s; see {self.log_path}")

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


class Client:
    """A Zenoh client session to one server: streamers per scanner id and every event the server publishes."""

    def __init__(self, endpoint: str, prefix: str = "smart"):
        import zenoh

        from smarttrack.protocol.codec import decode
        from smarttrack.protocol.messages import Event

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("timestamping/enabled", "true")
        self.session = zenoh.open(conf)
        self.prefix = prefix
        self.events: Counter[str] = Counter()
        self.event_log: list[tuple[str, Any]] = []
        self._lock = threading.Lock()

        def on_event(sample) -> None:
            try:
                ev = decode(sample.payload.to_bytes(), Event)
            except ValueError:
                return
            with self._lock:
                self.events[ev.code] += 1
                self.event_log.append((str(sample.key_expr), ev))

        self._sub = self.session.declare_subscriber(f"{prefix}/*/events", on_event)
        self._streamers: dict[str, Any] = {}

    def streamer(self, scanner: str):
        from smarttrack.client.streamer import Streamer
        from smarttrack.protocol.keys import ScannerKeys

        if scanner not in self._streamers:
            self._streamers[scanner] = Streamer(self.session, ScannerKeys(self.prefix, scanner))
        return self._streamers[scanner]

    def answers_status(self) -> bool:
        replies = list(self.session.get(f"{self.prefix}/server/status", timeout=5.0))
        return any(r.ok is not None for r in replies)

    def close(self) -> None:
        for s in self._streamers.values():
            s.close()
        self._sub.undeclare()
        self.session.close()


def _settle(pid: int, seconds: float = 3.0) -> float:
    """RSS once the server had ``seconds`` to finish what it was doing."""
    time.sleep(seconds)
    return rss_mib(pid)


def attack_headerless(client: Client, server: Server, n_lines: int = 100) -> dict[str, Any]:
    from smarttrack.protocol.limits import MAX_CHANNELS, MAX_SAMPLES
    from smarttrack.protocol.messages import EncodingIdx, ReadoutLine

    data = np.ones((MAX_CHANNELS, MAX_SAMPLES), np.complex64)  # 16 MiB
    st = client.streamer("ghost")
    for i in range(n_lines):
        st.publish_line(
            ReadoutLine(
                measurement_uid="never-a-header",
                scan_counter=i,
                acquisition_time_stamp=i,
                sent_ns=0,
                flags=0,
                idx=EncodingIdx(i, 0, 0, 0),
                data=data,
                center_sample=MAX_SAMPLES // 2,
            )
        )
    return {"lines_sent": n_lines, "mib_sent": n_lines * data.nbytes / 2**20}


def attack_scanners(client: Client, server: Server, n_ids: int = 15) -> dict[str, Any]:
    from smarttrack.simulation.sequence import paper_header

    for i in range(n_ids):
        client.streamer(f"intruder{i:02d}").publish_header(paper_header(f"intruder-{i:02d}"))
    time.sleep(8.0)  # let whatever was accepted configure
    return {"scanner_ids": n_ids}


def limits_header(measurement_uid: str = "at-the-limits"):
    """A valid header at the protocol's limits: matrix 2048 (4096 samples, oversampling 2), 65536 profiles,
    4 echoes (the paper's protocol stretched so that its readouts fit: 1 us dwell, TE 2.5-16 ms, TR 20 ms)."""
    from smarttrack.protocol.limits import MAX_MATRIX, MAX_PROFILES
    from smarttrack.simulation.sequence import paper_header

    return paper_header(
        measurement_uid,
        matrix=(MAX_MATRIX, MAX_MATRIX),
        n_samples=2 * MAX_MATRIX,
        n_profiles=MAX_PROFILES,
        acceleration=16,
        sample_time_us=1.0,
        te_ms=(2.5, 7.0, 11.5, 16.0),
        tr_ms=20.0,
    )


def attack_limits(client: Client, server: Server) -> dict[str, Any]:
    from smarttrack.protocol.limits import MAX_MATRIX, MAX_PROFILES

    header = limits_header()
    client.streamer("limits").publish_header(header)
    time.sleep(10.0)
    return {"matrix": MAX_MATRIX, "n_profiles": MAX_PROFILES}


def _wait_state(streamer, uid: str, states: tuple[str, ...], timeout_s: float) -> bool:
    """Until the server's status shows the session of ``uid`` in one of ``states``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for status in streamer.query_status(timeout_s=1.0):
            if any(s.get("measurement_uid") == uid and s.get("state") in states for s in status.sessions):
                return True
        time.sleep(0.05)
    return False


CONTENTS = ("devices", "noise")
# What the streams hold with ``--content devices``: the healthy scanner's five spheres at rest, the attacking
# measurements' five spheres moving, both in the phantom (simulated); every frame then costs the server what
# a procedure's does (peaks, ML fits, tracks). A stream of noise alone has no device to track, and once the
# chain tests its candidates against the noise its frames cost less: its gaps flatter the server.
HEALTHY_SCENARIO = "spheres-stationary"
ATTACK_SCENARIO = "spheres-linear"


def content_lines(header, n_frames: int, content: str, scenario: str) -> list[tuple[float, Any]]:
    """``(acquisition time s, line)`` of ``n_frames`` frames of ``header`` whose last line ends the measurement:
    the simulated ``scenario`` (``content`` "devices") or noise alone ("noise")."""
    from smarttrack.simulation.noise_stream import noise_lines
    from smarttrack.simulation.scenarios import make_scenario

    if content == "noise":
        return noise_lines(header, n_frames, last_in_measurement=True)
    if content != "devices":
        raise ValueError(f"content must be one of {CONTENTS}, got {content!r}")
    return list(make_scenario(scenario, n_frames=n_frames, header=header).lines())


def attack_measurements(
    client: Client,
    server: Server,
    n_measurements: int = 30,
    n_frames: int = 20,
    rate: float = 1.0,
    content: str = "devices",
) -> dict[str, Any]:
    from smarttrack.simulation.sequence import paper_header

    base = paper_header("m-base")
    template = content_lines(base, n_frames, content, ATTACK_SCENARIO)  # (acquisition time s, line)
    st = client.streamer("scanner0")
    rss_at: dict[int, float] = {}
    ended = 0
    for m in range(n_measurements):
        uid = f"m-{m:03d}"
        header = dataclasses.replace(base, measurement_uid=uid)
        st.publish_header(header)
        if not st.wait_configured(uid, 60.0):
            return {"failed_at": m, "rss_at": rss_at}
        st.stream(
            ((t_s, dataclasses.replace(ln, measurement_uid=uid)) for t_s, ln in template),
            rate=rate,
        )
        if _wait_state(st, uid, ("ended",), 30.0):
            ended += 1
        if m + 1 in (5, n_measurements):
            rss_at[m + 1] = _settle(server.proc.pid, 2.0)
        elif (m + 1) % 5 == 0:
            rss_at[m + 1] = rss_mib(server.proc.pid)
    first, last = rss_at.get(5), rss_at.get(n_measurements)
    growth = None if not first or not last else round(100 * (last - first) / first, 1)
    return {
        "measurements_ended": ended,
        "rss_after_5_mib": round(first or 0),
        f"rss_after_{n_measurements}_mib": round(last or 0),
        "growth_pct": growth,
        "rss_every_5_mib": " ".join(f"{k}:{v:.0f}" for k, v in sorted(rss_at.items())),
    }


def max_gap_ms(arrivals: list[float], t0: float, t1: float) -> float:
    """The longest time without a pose between ``t0`` and ``t1`` (monotonic s), edges included."""
    start, end = longest_gap(arrivals, t0, t1)
    return (end - start) * 1e3


def longest_gap(arrivals: list[float], t0: float, t1: float) -> tuple[float, float]:
    """(start, end) monotonic s of the longest time without a pose between ``t0`` and ``t1``."""
    times = [t0] + [t for t in arrivals if t0 <= t <= t1] + [t1]
    return max(zip(times, times[1:], strict=False), key=lambda ab: ab[1] - ab[0])


def gap_frames(metrics: list, gap: tuple[float, float]) -> str:
    """What the healthy scanner's FrameMetrics say of the frames that ended a gap: ``frame: last line ->
    publish ms (processing ms, its dearest stage and its ms)``, and how many frames its session dropped within it."""
    start, end = gap
    inside = [m for m in metrics if start - 1e-3 <= m[0] <= end + 0.2]
    if not inside:
        return "no metrics"
    before = [m for m in metrics if m[0] < start - 1e-3]
    dropped = inside[-1][4] - (before[-1][4] if before else inside[0][4])
    shown = ", ".join(f"{int(m[1])}: {m[2]:.0f} ({m[3]:.0f}, {m[5]} {m[6]:.0f})" for m in inside[:4])
    return f"{shown}; frames dropped {dropped}"


class HealthyScanner:
    """A scanner of its own Zenoh session streaming the paper protocol in real time through an attack, and the
    arrival times of its poses (the longest gap between two is what a navigation client would see)."""

    def __init__(self, endpoint: str, scanner: str = "healthy", content: str = "devices"):
        from smarttrack.client.streamer import LineSource
        from smarttrack.simulation.sequence import paper_header

        # A uid of its own: a server of an earlier attack checkpointed the tracks of another run's uid, and the
        # next server would resume them (tracking_resumed, identity_reset) rather than start afresh.
        header = paper_header(f"healthy-{os.getpid()}")
        lines = [ln for _, ln in content_lines(header, 64, content, HEALTHY_SCENARIO)]  # looped: one measurement
        self.client = Client(endpoint)
        self.streamer = self.client.streamer(scanner)
        tr_s = header.tr_ms * 1e-3
        self.source = LineSource(
            header, [(i // header.n_echoes * tr_s, ln) for i, ln in enumerate(lines)], name="healthy"
        )
        self.arrivals: list[float] = []
        # Each frame's FrameMetrics as it arrives: (monotonic s, frame, last line -> publish ms, processing ms,
        # frames dropped so far, the dearest stage, its ms), to say where the longest gap between poses went.
        self.metrics: list[tuple[float, int, float, float, int, str, float]] = []
        self._sub = self.client.session.declare_subscriber(
            f"{self.client.prefix}/{scanner}/poses", lambda sample: self.arrivals.append(time.monotonic())
        )
        self._metrics_sub = self.client.session.declare_subscriber(
            f"{self.client.prefix}/{scanner}/metrics", self._on_metrics
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._stream, daemon=True)

    def start(self, timeout_s: float = 60.0) -> bool:
        """Send the header, wait until it is served, then stream in real time on a thread."""
        self.streamer.publish_header(self.source.header)
        ok = self.streamer.wait_configured(self.source.header.measurement_uid, timeout_s)
        self._thread.start()
        time.sleep(1.0)  # a second of poses before the attack
        return ok

    def _stream(self) -> None:
        from smarttrack.client.streamer import looped

        self.streamer.stream(looped(self.source, None), rate=1.0, stop=self._stop)

    def _on_metrics(self, sample) -> None:
        from smarttrack.protocol.codec import decode
        from smarttrack.protocol.messages import FrameMetrics

        m = decode(bytes(sample.payload), FrameMetrics)
        latency_ms = (m.published_ns - m.last_line_ns) / 1e6
        top = max(m.stage_ms, key=m.stage_ms.__getitem__) if m.stage_ms else ""
        self.metrics.append(
            (
                time.monotonic(),
                m.frame,
                latency_ms,
                sum(m.stage_ms.values()),
                m.frames_dropped,
                top,
                m.stage_ms.get(top, 0.0),
            )
        )

    def max_gap_ms(self, t0: float, t1: float) -> float:
        return max_gap_ms(self.arrivals, t0, t1)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)
        self._sub.undeclare()
        self._metrics_sub.undeclare()
        self.client.close()


class HealthyProcess:
    """:class:`HealthyScanner` in a process of its own (``python -m smarttrack.client.attack_bench --healthy-child
    ENDPOINT``), so that the attacker's work in this process (encoding a 590 KB header, building 16 MiB lines,
    streaming at 4x) does not hold up the healthy scanner's sends and receipts through the GIL: the gaps are
    then the server's. Arrival times are ``time.monotonic()``, one clock for every process of the host."""

    def __init__(self, endpoint: str, content: str = "devices"):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "smarttrack.client.attack_bench", "--healthy-child", endpoint, content],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.arrivals: list[float] = []
        self.metrics: list = []

    def start(self, timeout_s: float = 90.0) -> bool:
        """True once the child's scanner is served and streaming (its first line on stdout)."""
        assert self.proc.stdout is not None
        ready: list[str] = []
        stdout = self.proc.stdout
        reader = threading.Thread(target=lambda: ready.append(stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout_s)
        return bool(ready) and ready[0].strip() == "ready"

    def stop(self) -> list[float]:
        """Stop the child's stream (stdin closed) and read its poses' arrival times."""
        out, _ = self.proc.communicate(input="", timeout=30.0)  # closes its stdin
        got = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        self.arrivals, self.metrics = got.get("arrivals", []), got.get("metrics", [])
        return self.arrivals

    def max_gap_ms(self, t0: float, t1: float) -> float:
        return max_gap_ms(self.arrivals, t0, t1)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.stop()
            except subprocess.TimeoutExpired:
                self.proc.kill()


def healthy_child(endpoint: str, content: str) -> int:
    """The child of :class:`HealthyProcess`: stream until stdin closes, then print the arrival times (JSON)."""
    healthy = HealthyScanner(endpoint, content=content)
    ok = healthy.start()
    print("ready" if ok else "not served", flush=True)
    sys.stdin.read()  # until the parent closes it
    healthy.close()
    print(json.dumps({"arrivals": healthy.arrivals, "metrics": healthy.metrics}), flush=True)
    return 0 if ok else 1


def scanner_events(client: Client, scanner: str) -> str:
    """``code: count`` of the events published for ``scanner``, those the server's rate limit held back
    included (each published event says how many it stood for)."""
    from smarttrack.protocol.keys import ScannerKeys

    events_key = ScannerKeys(client.prefix, scanner).events
    counts: Counter[str] = Counter()
    for key, ev in client.event_log:
        if key == events_key:
            counts[ev.code] += 1 + int(ev.context.get("suppressed_since_last", 0))
    return ", ".join(f"{code} {n}" for code, n in sorted(counts.items())) or "none"


def run_attack(name: str, args: argparse.Namespace, log_dir: Path) -> AttackResult:
    server = Server(args.config, args.cache_dir, list(args.server_args), log_dir, name)
    client: Client | None = None
    healthy: HealthyProcess | None = None
    try:
        server.wait_ready()
        client = Client(server.endpoint)
        time.sleep(0.5)
        if args.healthy:
            healthy = HealthyProcess(server.endpoint, args.content)
            if not healthy.start():
                raise RuntimeError("the healthy scanner's session did not start")
        result = AttackResult(name, rss_before_mib=rss_mib(server.proc.pid))
        sampler = RssSampler(server.proc.pid)
        t0 = time.monotonic()
        if name == BASELINE:
            time.sleep(10.0)
        elif name == "headerless":
            result.notes = attack_headerless(client, server)
        elif name == "scanners":
            result.notes = attack_scanners(client, server)
        elif name == "limits":
            result.notes = attack_limits(client, server)
        else:
            result.notes = attack_measurements(client, server, args.measurements, args.frames, args.rate, args.content)
        if healthy is not None:
            t1 = time.monotonic()
            healthy.stop()
            result.notes["healthy_poses"] = len([t for t in healthy.arrivals if t0 <= t <= t1])
            result.notes["healthy_max_pose_gap_ms"] = round(healthy.max_gap_ms(t0, t1))
            result.notes["healthy_gap_frames_ms"] = gap_frames(healthy.metrics, longest_gap(healthy.arrivals, t0, t1))
            result.notes["healthy_events"] = scanner_events(client, "healthy")
        result.rss_after_mib = _settle(server.proc.pid)
        result.rss_peak_mib = sampler.stop()
        result.alive = server.alive
        result.answers_status = result.alive and client.answers_status()
        result.events = dict(client.events)
        return result
    finally:
        if healthy is not None:
            healthy.close()
        if client is not None:
            client.close()
        server.stop()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="attack_bench", description=__doc__.splitlines()[0])
    p.add_argument(
        "--only",
        default=",".join(ATTACKS),
        help=f"comma-separated attacks (default: all; {BASELINE!r}: none, 10 s of a quiet server)",
    )
    p.add_argument("--config", default="spheres", help="the server's chain (default: %(default)s)")
    p.add_argument("--cache-dir", default=None, help="the server's cache (default: its default cache)")
    p.add_argument("--measurements", type=int, default=30)
    p.add_argument("--frames", type=int, default=20, help="frames per measurement (default: %(default)s)")
    p.add_argument(
        "--rate",
        type=float,
        default=1.0,
        help="measurements: their lines at this multiple of real time (default: %(default)s, a scanner's pace)",
    )
    p.add_argument(
        "--content",
        choices=CONTENTS,
        default="devices",
        help=f"what the healthy scanner and the measurements stream: simulated spheres ({HEALTHY_SCENARIO}, "
        f"{ATTACK_SCENARIO}) or noise alone (default: %(default)s)",
    )
    p.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON")
    p.add_argument(
        "--healthy",
        action="store_true",
        help="stream a healthy scanner in real time through each attack and report the longest gap between its poses",
    )
    p.add_argument("server_args", nargs="*", help="extra smart-server arguments (after --)")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--healthy-child"] and len(argv) == 3:
        return healthy_child(argv[1], argv[2])
    args = build_parser().parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = sorted(set(names) - {*ATTACKS, BASELINE})
    if unknown:
        print(f"attack_bench: unknown attacks {unknown}; known: {', '.join(ATTACKS)}", file=sys.stderr)
        return 2
    results = []
    with tempfile.TemporaryDirectory(prefix="smarttrack-attack-") as tmp:
        for name in names:
            result = run_attack(name, args, Path(tmp))
            print(result.text(), flush=True)
            results.append(result)
    if args.json:
        Path(args.json).write_text(json.dumps([dataclasses.asdict(r) for r in results], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
