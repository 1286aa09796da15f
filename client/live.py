"""A live run against a server: stream a source, collect what comes back, measure, report.

Shared by ``smart-client soak`` and the demo. :class:`SpawnedServer` starts ``smart-server`` as a child
process and always stops it (SIGTERM, then SIGKILL after a grace period), also on errors and Ctrl-C.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import DeviceState, SequenceHeader, Status

from . import report as rpt
from .outputs import OutputCollector, Received
from .plotting import PLOTS_EXTRA, have_matplotlib
from .streamer import LineSource, Streamer, StreamStats, looped

log = logging.getLogger(__name__)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SpawnedServer:
    """``smart-server --config CONFIG -l ENDPOINT`` as a child process; a context manager that stops it.

    Parameters
    ----------
    config : path
        Chain TOML.
    endpoint : str
        Where its embedded router listens (``tcp/127.0.0.1:7447``).
    log_path : path
        Its stdout and stderr.
    extra : sequence of str
        More ``smart-server`` arguments.
    connect : bool
        Join a router at ``endpoint`` as a Zenoh peer (``--mode peer -e ENDPOINT``) instead of embedding one.
    """

    ready_text = "smart-server ready"

    def __init__(
        self, config: str | Path, endpoint: str, log_path: Path, extra: tuple[str, ...] = (), connect: bool = False
    ):
        where = ["--mode", "peer", "-e", endpoint] if connect else ["-l", endpoint]
        self.cmd = [
            sys.executable,
            "-m",
            "smarttrack.server.main",
            "--config",
            str(config),
            *where,
            "--log-level",
            "INFO",
            *extra,
        ]
        self.log_path = Path(log_path)
        self.proc: subprocess.Popen | None = None
        self.returncode: int | None = None
        self.n_starts = 0

    def __enter__(self) -> SpawnedServer:
        """Start the process (again, after :meth:`kill` or :meth:`stop`: a restart appends to the same log)."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("a" if self.n_starts else "w")
        self.n_starts += 1
        self.proc = subprocess.Popen(
            self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1")
        )
        self._log_offset = self.log_path.stat().st_size
        return self

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def wait_ready(self, timeout_s: float) -> None:
        """Until it logs ``smart-server ready``; RuntimeError (with its log) if it exits or times out."""
        deadline = time.monotonic() + timeout_s
        name = self.ready_text.split()[0]
        while time.monotonic() < deadline:
            with self.log_path.open() as f:
                f.seek(self._log_offset)
                if self.ready_text in f.read():
                    return
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"{name} exited with {self.proc.returncode}; its log "
                    f"{self.log_path}:\n{self.log_path.read_text()[-2000:]}"
                )
            time.sleep(0.05)
        raise RuntimeError(f"{name} not ready after {timeout_s:.0f} s; see {self.log_path}")

    def kill(self) -> None:
        """SIGKILL, as a crash would end it: no clean-up, no goodbye on Zenoh."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.returncode = None if self.proc is None else self.proc.returncode
        self._log.close()

    def stop(self, grace_s: float = 15.0) -> int:
        if self.proc is None:
            return 0
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                log.error("%s did not stop within %.0f s of SIGTERM; killing it", self.cmd[2], grace_s)
                self.proc.kill()
                self.proc.wait()
        self.returncode = self.proc.returncode
        self._log.close()
        return self.returncode

    def __exit__(self, *exc) -> None:
        self.stop()


class SpawnedRouter(SpawnedServer):
    """``smart-router -l ENDPOINT`` as a child process (the production topology's router); stops like the server."""

    ready_text = "smart-router ready"

    def __init__(self, endpoint: str, log_path: Path, extra: tuple[str, ...] = ()):
        self.cmd = [sys.executable, "-m", "smarttrack.transport.router", "-l", endpoint, "--log-level", "INFO", *extra]
        self.endpoint = endpoint
        self.log_path = Path(log_path)
        self.proc = None
        self.returncode = None
        self.n_starts = 0


class RssSampler:
    """Samples the resident memory of a process once per ``interval_s`` on a thread: ``samples`` (t_s, KiB)."""

    def __init__(self, pid: int | None, interval_s: float = 1.0):
        self.pid = pid
        self.interval_s = interval_s
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss", daemon=True)
        self._t0 = time.monotonic()

    def __enter__(self) -> RssSampler:
        if self.pid is not None:
            self._thread.start()
        return self

    def _run(self) -> None:
        while True:
            kb = rpt.read_rss_kb(self.pid)
            if kb is not None:
                self.samples.append((time.monotonic() - self._t0, kb))
            if self._stop.wait(self.interval_s):
                return

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)


@dataclass
class LiveResult:
    """Everything a live run collected."""

    source: LineSource
    stats: StreamStats
    poses: list[Received] = field(default_factory=list)
    metrics: list[Received] = field(default_factory=list)
    events: list[Received] = field(default_factory=list)
    images: list[Received] = field(default_factory=list)
    status_before: Status | None = None
    status_after: Status | None = None
    rss: list[tuple[float, int]] = field(default_factory=list)
    configured: bool = False
    settle_s: float = 0.0  # how long the server's line count took to stop growing after the stream


def _still_preparing(events: list[Received]) -> bool:
    """True while the last session event says the server is configuring or catching up (poses will follow)."""
    for r in reversed(events):
        code = getattr(r.message, "code", "")
        if code in ("session_configuring", "session_catching_up", "session_started"):
            return True
        if code in ("session_streaming", "session_ended", "configure_failed", "session_refused"):
            return False
    return False


def run_live(
    session,
    keys: ScannerKeys,
    source: LineSource,
    rate: float | None,
    duration_s: float | None,
    stop: threading.Event,
    server_pid: int | None = None,
    congestion: str = "block",
    keep_images: bool = False,
    configure_timeout_s: float = 300.0,
    loop: bool = True,
    on_progress=None,
    wait_configured: bool = True,
) -> LiveResult:
    """Stream ``source`` to the server and collect its outputs.

    With ``duration_s`` and ``loop`` the source is looped, every loop a measurement of its own
    (:func:`~smarttrack.client.streamer.looped` with ``new_measurements``): its header, then its lines once
    the server has configured it (with ``wait_configured``). Without, it is streamed once.

    Parameters
    ----------
    rate : float or None
        Speed factor against real time (None: as fast as possible).
    duration_s : float or None
        Wall time to stream; None streams the source once.
    stop : threading.Event
        Set (Ctrl-C) to end early; what was collected is still returned.
    on_progress : callable (list of Received) -> None, optional
        Called about every 0.2 s with what arrived (the demo prints a table from it).
    wait_configured : bool
        Wait until the server's pipeline is configured before the first line; False sends the header and
        then the lines at once, as a scanner does (what a cold start has to cope with).
    """
    topics = ("poses", "metrics", "events") + (("images",) if keep_images else ())
    collector = OutputCollector(session, keys.prefix, keys.scanner, topics=topics, keep_images=keep_images)
    result = LiveResult(source=source, stats=StreamStats())

    def absorb(items: list[Received]) -> None:
        for r in items:
            getattr(result, r.topic).append(r)
        if on_progress is not None and items:
            on_progress(items)

    try:
        with Streamer(session, keys, congestion) as streamer:
            if not streamer.wait_for_server(30.0):
                raise RuntimeError(f"no smart-server serves {keys.prefix}/{keys.scanner} (no liveliness token)")
            streamer.warm_up()
            before = streamer.query_status()
            result.status_before = before[0] if before else None
            streamer.publish_header(source.header)
            result.configured = not wait_configured or streamer.wait_configured(
                source.header.measurement_uid, configure_timeout_s
            )
            if not result.configured:
                raise RuntimeError(
                    f"the server did not configure measurement {source.header.measurement_uid} "
                    f"within {configure_timeout_s:.0f} s (see its events/log)"
                )
            looping = loop and duration_s is not None
            lines = looped(source, None, new_measurements=True) if looping else source.lines
            done = threading.Event()
            box: dict[str, Any] = {}

            previous = [source.header.measurement_uid]

            def next_measurement(header: SequenceHeader) -> None:
                """A loop's measurement starts after the previous one ended, and (like the first) its lines
                once the server has configured it."""
                if not streamer.wait_ended(previous[0], 10.0):
                    log.warning("measurement %s still running at the next header", previous[0])
                previous[0] = header.measurement_uid
                streamer.publish_header(header)
                if wait_configured and not streamer.wait_configured(header.measurement_uid, configure_timeout_s):
                    log.warning(
                        "measurement %s not configured by the server; streaming it anyway", header.measurement_uid
                    )

            def stream() -> None:
                try:
                    box["stats"] = streamer.stream(
                        lines, rate, stop=stop, duration_s=duration_s, on_header=next_measurement
                    )
                except BaseException as exc:  # re-raised on the caller's thread
                    box["error"] = exc
                finally:
                    done.set()

            with RssSampler(server_pid) as rss:
                th = threading.Thread(target=stream, name="stream", daemon=True)
                th.start()
                while not done.wait(0.2):
                    absorb(collector.take())
                th.join()
                if "error" in box:
                    raise box["error"]
                result.stats = box["stats"]
                # The last frames are still in flight: wait until their poses came back. Bounded: 5 s after
                # the last sign of progress (a pose, or the server still configuring or catching up; a cold
                # configure on a busy machine outlasts a short stream), at most configure_timeout_s.
                n_frames = len(result.stats.last_sent_ns)
                t_end = time.monotonic()
                last_progress, seen = t_end, len(result.poses)
                while len(result.poses) < n_frames and not stop.is_set():
                    now = time.monotonic()
                    if now - last_progress > 5.0 or now - t_end > configure_timeout_s:
                        break
                    absorb(collector.take())
                    if len(result.poses) > seen or _still_preparing(result.events):
                        last_progress, seen = now, len(result.poses)
                    time.sleep(0.05)
                absorb(collector.take())
                result.rss = list(rss.samples)
            result.status_after, result.settle_s = streamer.settled_status()
    finally:
        collector.close()
    return result


def _session_of(status: Status | None, scanner: str, uid: str) -> dict[str, Any]:
    """The status summary of ``uid``'s session, with the frame counts summed over the sessions of its loops
    (each loop a measurement, :func:`~smarttrack.client.streamer.loop_uid`) that the status still lists."""
    if status is None:
        return {}
    mine = [s for s in status.sessions if s.get("scanner") == scanner]
    found = [s for s in mine if s.get("measurement_uid") == uid]
    if not found:
        return {}
    out = dict(found[-1])
    loops = [s for s in mine if str(s.get("measurement_uid", "")).startswith(f"{uid}-loop")]
    for key in ("frames_dropped", "frames_failed", "lines_shed_behind"):
        if out.get(key) is not None:
            out[key] += sum(int(s.get(key) or 0) for s in loops)
    counters = dict(out.get("counters") or {})
    for key in ("frames_incremental", "frames_whole_frame"):
        counters[key] = sum(int((s.get("counters") or {}).get(key, 0)) for s in [found[-1], *loops])
    out["counters"] = counters
    out["loop_sessions_listed"] = len(loops)
    return out


def analyze(result: LiveResult, keys: ScannerKeys, warmup_s: float) -> dict[str, Any]:
    """The report of a live run (JSON-like)."""
    src = result.source
    stats = result.stats
    e2e = rpt.end_to_end_latency_ms(result.poses, stats.last_sent_ns)
    server = rpt.server_latency_ms(result.poses)

    def delta(name: str) -> int | None:
        key = f"{keys.scanner}.{name}"
        if result.status_after is None:
            return None
        before = result.status_before.counters.get(key, 0) if result.status_before else 0
        return result.status_after.counters.get(key, 0) - before

    received = delta("lines_received")
    sess = _session_of(result.status_after, keys.scanner, src.header.measurement_uid)
    missing = sum(r.message.lines_missing for r in result.metrics)
    frames_sent = len(stats.last_sent_ns)
    pose_frames = {(r.message.plane, r.message.frame) for r in result.poses}
    report: dict[str, Any] = {
        "source": {
            "name": src.name,
            "measurement_uid": src.header.measurement_uid,
            "matrix": list(src.header.matrix),
            "n_planes": len(src.header.planes),
            "n_coils": src.header.n_coils,
            "n_echoes": src.header.n_echoes,
            "lines_per_frame": src.header.profiles_per_frame * src.header.n_echoes,
        },
        "stream": {
            "duration_s": stats.duration_s,
            "lines_sent": stats.lines_sent,
            "frames_sent": frames_sent,
            "mb_sent": stats.bytes_sent / 1e6,
            "max_lag_ms": stats.max_lag_ms,
            "slowest_put_ms": stats.put_ms_max,
            "interrupted": stats.interrupted,
            "measurements": 1 + stats.headers_sent,  # a looped source: every loop a measurement
        },
        "lines": {
            "received_by_server": received,
            "lost": None if received is None else stats.lines_sent - received,
            "count_settled_s": round(result.settle_s, 2),
            # of them, put while no subscriber matched the lines key (Zenoh drops those, by design)
            "put_with_no_subscriber": stats.lines_unmatched,
            # what the server's measurement_lines events (one per measurement that ended) found missing
            "missing_by_measurement_accounts": sum(
                int(r.message.context.get("lines_missing", 0))
                for r in result.events
                if r.message.code == "measurement_lines"
            ),
            "frames_unseen_by_server": sum(
                int(r.message.context.get("frames_unseen", 0))
                for r in result.events
                if r.message.code == "measurement_lines"
            ),
            "discarded_by_server_fifo": delta("inbound_overflow"),
            "malformed": delta("lines_malformed"),
            "missing_in_frames": missing,
        },
        "frames": {
            "poses_received": len(result.poses),
            "metrics_received": len(result.metrics),
            "without_pose": len(set(stats.last_sent_ns) - pose_frames),
            "dropped_by_server": sess.get("frames_dropped"),
            "failed_in_pipeline": sess.get("frames_failed"),
            # which reconstruction served the frames published: lines gridded as they came, or the whole frame
            # (a line missing from the grid, or line work shed while the worker was a frame behind)
            "incremental": sess.get("counters", {}).get("frames_incremental"),
            "whole_frame": sess.get("counters", {}).get("frames_whole_frame"),
            "line_work_shed_lines": sess.get("lines_shed_behind"),
        },
        "latency_end_to_end_ms": rpt.latency_summary(e2e),
        "latency_server_ms": rpt.latency_summary(server),
        "stage_ms_p50_p99": _stage_summary(result.metrics),
        "events": _event_counts(result.events),
    }
    if result.rss:
        report["server_rss"] = rpt.rss_growth(result.rss, warmup_s)
    first = track_accuracy(result, first_pass=True)
    if first is not None:
        report["accuracy"] = first[0]
    integrity = live_integrity(result)
    if integrity is not None:
        report["integrity"] = integrity
    looped_acc = track_accuracy(result)
    if looped_acc is not None and first is not None and looped_acc[0]["n_frames"] > first[0]["n_frames"]:
        # Every loop restarts the motion: the jump back costs a re-acquisition, which this includes.
        report["accuracy_all_loops"] = looped_acc[0]
    return report


def _stage_summary(metrics: list[Received]) -> dict[str, str]:
    per: dict[str, list[float]] = {}
    for r in metrics:
        for k, v in r.message.stage_ms.items():
            per.setdefault(k, []).append(v)
    return {k: f"{np.percentile(v, 50):.2f} / {np.percentile(v, 99):.2f}" for k, v in per.items()}


def _event_counts(events: list[Received]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in events:
        key = f"{r.message.level}:{r.message.code}"
        out[key] = out.get(key, 0) + 1
    return out


def truth_arrays(result: LiveResult, first_pass: bool = False) -> tuple[np.ndarray, ...] | None:
    """``(times_s, truth, estimate, states)`` over the frames that have a true position, from the first frame
    on which the tracker reports every device (it initializes over one fully sampled frame first).

    Positions are in-plane ``(u, v)`` mm for one plane and scanner xyz mm for dual-plane 3D tracking. A
    track's slot is its place in the PoseFrame's device list. A track missing from a later frame keeps its
    last position and counts as lost.
    Frame ``r`` of a looped stream is frame ``r % loop_period`` of the source; the devices jump back to their
    start at every loop, so ``first_pass`` keeps only the first time through the source.
    """
    from .streamer import loop_period_repetitions

    src = result.source
    if src.truth is None or not result.poses or src.n_devices < 1:
        return None
    header = src.header
    planar = len(header.planes) == 1
    period = loop_period_repetitions(src)
    n_dev = src.n_devices
    times, truth, est, states = [], [], [], []
    last: np.ndarray | None = None
    for r in sorted(result.poses, key=lambda r: (r.message.acquisition_time_s, r.message.plane)):
        p = r.message
        if first_pass and p.frame >= period:
            continue
        # The server lists devices in slot order; an id is not a slot (after an identity_reset the tracker
        # gives new ids, never reusing one), so the slot is the place in the list.
        slots = dict(enumerate(p.devices[:n_dev]))
        if last is None and len(slots) < n_dev:
            continue  # still initializing
        true_mm = src.truth_positions(p.plane, p.frame % period)
        if true_mm is None:
            continue
        t_dev = header.planes[p.plane].to_plane_mm(true_mm) if planar else true_mm
        e = np.empty((n_dev, t_dev.shape[-1])) if last is None else last.copy()
        s = np.full(n_dev, DeviceState.LOST, dtype=object)
        for k, dev in slots.items():
            e[k] = dev.plane_mm if planar else dev.position_mm
            s[k] = dev.state
        last = e
        times.append(p.acquisition_time_s)
        truth.append(t_dev[:n_dev])
        est.append(e)
        states.append(s)
    if not times:
        return None
    return np.asarray(times), np.asarray(truth), np.asarray(est), np.asarray(states)


def live_integrity(result: LiveResult, off_mm: float = 2.0) -> dict[str, Any] | None:
    """What navigation was told, against the truth, over every pose received (all loops):
    :func:`~smarttrack.pipelines.evaluation.integrity_counts` (``tracking`` reports off, silent swaps, and
    where: ``frame/frame in the loop``), identity resets, divergences and ``stale`` poses."""
    from smarttrack.pipelines.evaluation import integrity_counts

    from .streamer import loop_period_repetitions

    src = result.source
    if src.truth is None or not result.poses or src.n_devices < 1:
        return None
    planar = len(src.header.planes) == 1
    period = loop_period_repetitions(src)

    def rows():
        for r in sorted(result.poses, key=lambda r: (r.message.acquisition_time_s, r.message.plane)):
            p = r.message
            true_mm = src.truth_positions(p.plane, p.frame % period)
            if true_mm is None:
                continue
            true = src.header.planes[p.plane].to_plane_mm(true_mm) if planar else np.asarray(true_mm)
            yield (
                true,
                [d.plane_mm if planar else d.position_mm for d in p.devices],
                [d.state for d in p.devices],
                # An id names a device within its measurement: a loop's new measurement starts a new tracker.
                [(p.measurement_uid, d.id) for d in p.devices],
                f"{p.frame}/{p.frame % period}",
            )

    counts = integrity_counts(rows(), off_mm)
    codes = [r.message.code for r in result.events]
    counts["where"] = ", ".join(counts["where"][:20])
    return {
        **counts,
        "identity_resets": codes.count("identity_reset"),
        "diverged": codes.count("track_diverged"),
        "stale_poses": sum(bool(getattr(r.message, "stale", False)) for r in result.poses),
    }


def track_accuracy(result: LiveResult, first_pass: bool = False) -> tuple[dict[str, Any], tuple] | None:
    """Accuracy against ground truth with :func:`smarttrack.pipelines.evaluation.evaluate_tracks`."""
    from smarttrack.pipelines.evaluation import evaluate_tracks

    arrays = truth_arrays(result, first_pass)
    if arrays is None:
        return None
    times, truth, est, states = arrays
    if truth.shape != est.shape:
        return None
    ev = evaluate_tracks(truth, est, states, times)
    return ev.as_dict(), arrays


def write_report(report: dict[str, Any], result: LiveResult, out: Path, title: str, warmup_s: float) -> dict[str, Path]:
    """report.txt, report.json, latency_histogram.png (+ server_rss.png, position_error.png when known; the
    figures only with matplotlib, the ``plots`` extra)."""
    import json

    out.mkdir(parents=True, exist_ok=True)
    paths = {"text": out / "report.txt", "json": out / "report.json"}
    paths["text"].write_text(f"{title}\n\n" + rpt.format_report(report))
    paths["json"].write_text(json.dumps(report, indent=2, default=str))
    if result.rss:
        paths["server_rss_samples"] = out / "server_rss.csv"
        paths["server_rss_samples"].write_text("t_s,rss_kb\n" + "".join(f"{t:.1f},{kb}\n" for t, kb in result.rss))
    if not have_matplotlib():
        log.warning("no figures in %s: matplotlib is not installed (%s)", out, PLOTS_EXTRA)
        return paths
    e2e = rpt.end_to_end_latency_ms(result.poses, result.stats.last_sent_ns)
    paths["latency_histogram"] = rpt.plot_latency_histogram(
        e2e, rpt.server_latency_ms(result.poses), out / "latency_histogram.png", title
    )
    if result.rss:
        paths["server_rss"] = rpt.plot_rss(result.rss, out / "server_rss.png", warmup_s)
    acc = track_accuracy(result, first_pass=True)
    if acc is not None:
        times, truth, est, _ = acc[1]
        matched = _match_tracks(truth, est)
        names = ("u", "v") if truth.shape[-1] == 2 else ("x", "y", "z")
        paths["position_error"] = rpt.plot_position_error(times, truth, matched, out / "position_error.png", names)
    return paths


def _match_tracks(truth: np.ndarray, est: np.ndarray) -> np.ndarray:
    """Tracks reordered to the devices they were paired with on the first frame (as evaluate_tracks does)."""
    from smarttrack.pipelines.evaluation import track_identity

    return est[:, np.argsort(track_identity(truth[0], est[0]))]
