"""``smart-client soak``: hold a server under a simulated line stream and report latency, losses and memory.

    smart-client soak --scenario spheres-linear --duration-s 1800 --rate 1 --out out/soak
                      [--server-pid PID | --spawn-server --config configs/spheres.toml [--cache-dir DIR]]
    smart-client soak --cold-start --config configs/spheres.toml --out out/coldstart [--starts cold,warm]

Streams the scenario in a loop (one continuing measurement) at ``--rate`` times real time and reports:
end-to-end latency p50/p99/max (scanner-side ``sent_ns`` of a frame's last line -> its PoseFrame received
here, one host clock), lost lines (sent minus what the server's status counted), dropped frames
(latest-frame-wins in the server), server RSS over time (``/proc/<pid>/status`` VmRSS) and tracking accuracy
against the scenario's ground truth. Writes ``report.txt``, ``report.json``, ``latency_histogram.png``,
``server_rss.png`` and ``position_error.png`` into ``--out``.

``--cold-start`` measures how a fresh server process copes with a protocol it meets: for each of
``--starts`` (``cold``: an empty cache directory; ``warm``: the cache filled and the server started with
``--prepare`` for the header; ``disk``: the cache filled, no ``--prepare``) it spawns a server, sends the
header and then the scenario's lines at once in real time (``--frames``, once, no loop), and reports frames
posed, the first pose after the first frame's last line, identity swaps, how long configuring and catching
up took, when latency was steady again, and the end-to-end p99 from 3 s after the first pose. Each start's
files go to ``--out/<start>/``, the summary to ``--out/coldstart.json`` and stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from smarttrack.protocol import keys
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import add_zenoh_arguments

from .connect import open_client_session
from .live import SpawnedServer, analyze, free_port, run_live, write_report
from .report import format_report
from .streamer import scenario_source

log = logging.getLogger(__name__)


def soak(args: argparse.Namespace, stop: threading.Event) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"simulating scenario {args.scenario} ({args.frames} frames per loop) ...", file=sys.stderr)
    source = scenario_source(
        args.scenario, n_frames=args.frames, seed=args.seed, small=args.small, cache_dir=args.streams_dir
    )
    scanner_keys = keys.ScannerKeys(args.prefix, args.scanner)
    spawned = None
    try:
        if args.spawn_server:
            if not args.connect:  # a free port, so a server already on 7447 is neither hit nor in the way
                args.connect = [f"tcp/127.0.0.1:{free_port()}"]
            endpoint = args.connect[0]
            extra = ("--cache-dir", args.cache_dir) if args.cache_dir else ()
            spawned = SpawnedServer(args.config, endpoint, out / "server.log", extra).__enter__()
            spawned.wait_ready(120.0)
            server_pid = spawned.pid
        else:
            server_pid = args.server_pid
        session = open_client_session(args, "soak")
        if session is None:
            return 1
        with session:
            rate = None if args.rate <= 0 else args.rate
            print(f"streaming for {args.duration_s:.0f} s at {args.rate:g}x real time ...", file=sys.stderr)
            result = run_live(
                session,
                scanner_keys,
                source,
                rate,
                args.duration_s,
                stop,
                server_pid=server_pid,
                congestion=args.congestion,
                configure_timeout_s=args.configure_timeout_s,
            )
    finally:
        if spawned is not None:
            rc = spawned.stop()
            if rc != 0:
                print(f"smart-server exited with {rc}; see {out / 'server.log'}", file=sys.stderr)
    warmup_s = min(args.warmup_s, 0.5 * args.duration_s)
    report = analyze(result, scanner_keys, warmup_s)
    report["settings"] = {
        "rate": args.rate,
        "duration_s": args.duration_s,
        "congestion": args.congestion,
        "frames_per_loop": args.frames,
        "warmup_s": warmup_s,
        "server_pid": server_pid,
        "spawned_server": bool(args.spawn_server),
    }
    title = f"soak: {args.scenario} at {args.rate:g}x for {args.duration_s:.0f} s ({args.congestion})"
    paths = write_report(report, result, out, title, warmup_s)
    print(format_report(report))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


# What a cold start must achieve (issue: real scanner streams, cold start without loss).
GOAL_FIRST_POSE_S = 0.3
GOAL_POSED = 0.95
GOAL_STEADY_S = 1.0
GOAL_P99_MS = 25.0
STEADY_MS = 100.0  # a pose later than this end to end is still part of the catch-up
P99_FROM_S = 3.0  # the p99 counts poses from this long after the first pose


def _events_of(result, code: str) -> list:
    return [r for r in result.events if r.message.code == code]


def cold_start_numbers(result, n_devices: int) -> dict[str, Any]:
    """The cold-start figures of one live run (a LiveResult; times on this host's clock).

    ``configured_s``: header sent -> pipeline configured (the server's event), ``first_pose_s``: the first
    pose with every device received -> last line of the first frame sent, ``steady_after_s``: configured ->
    the last pose later than ``STEADY_MS`` end to end, ``p99_ms``: end-to-end p99 from ``P99_FROM_S`` after
    the first pose.
    """
    from . import report as rpt
    from .live import track_accuracy

    stats = result.stats
    sent = stats.last_sent_ns
    first_key = min(sent, key=sent.get) if sent else None
    full = [r for r in result.poses if len(r.message.devices) >= max(1, n_devices)]
    posed = {(r.message.plane, r.message.frame) for r in full}
    e2e = np.array(
        [
            (r.received_ns - sent[(r.message.plane, r.message.frame)]) / 1e6
            for r in result.poses
            if (r.message.plane, r.message.frame) in sent
        ]
    )
    received = np.array([r.received_ns for r in result.poses if (r.message.plane, r.message.frame) in sent])
    out: dict[str, Any] = {
        "frames_sent": len(sent),
        "frames_posed": len(posed & set(sent)),
        "posed_fraction": len(posed & set(sent)) / max(1, len(sent)),
    }
    started = _events_of(result, "session_started")
    configuring = _events_of(result, "session_configuring")
    ready = _events_of(result, "session_catching_up") or _events_of(result, "session_streaming")
    streaming = _events_of(result, "session_streaming")
    if configuring:
        out["estimate_s"] = configuring[0].message.context.get("estimate_s")
        out["templates"] = configuring[0].message.context.get("templates")
    configured_ns = None
    if ready:
        configured_ns = ready[0].message.time_ns
        out["configure_s"] = ready[0].message.context.get("configure_s")
        out["catch_up_frames"] = ready[0].message.context.get("frames", 0)
        out["backlog_lines"] = ready[0].message.context.get("lines", 0)
    if streaming:
        out["catch_up_s"] = streaming[0].message.context.get("catch_up_s", 0.0)
    if started and configured_ns is not None:
        out["header_to_configured_s"] = (configured_ns - started[0].message.time_ns) / 1e9
    if full and first_key is not None:
        first_ns = min(r.received_ns for r in full)
        out["first_pose_s"] = (first_ns - sent[first_key]) / 1e9
        late = received >= first_ns + P99_FROM_S * 1e9
        out["p99_ms"] = float(np.percentile(e2e[late], 99)) if late.any() else None
        out["p50_ms"] = float(np.percentile(e2e[late], 50)) if late.any() else None
    if configured_ns is not None and len(e2e):
        slow = received[e2e > STEADY_MS]
        out["steady_after_s"] = max(0.0, (slow.max() - configured_ns) / 1e9) if len(slow) else 0.0
    out["latency_end_to_end_ms"] = rpt.latency_summary(e2e)
    acc = track_accuracy(result, first_pass=True)
    if acc is not None:
        ev = acc[0]
        out["identity_swaps"] = ev["identity_swaps"]
        out["mean_error_mm"] = ev["mean_mm"]
        out["frames_lost"] = ev["frames_lost"]
    out["frames_dropped"] = sum(1 for r in result.events if r.message.code == "frame_dropped")
    return out


def _goals(start: str, n: dict[str, Any]) -> dict[str, bool | None]:
    def le(key: str, limit: float) -> bool | None:
        return None if n.get(key) is None else bool(n[key] <= limit)

    goals = {"p99_ms<=25": le("p99_ms", GOAL_P99_MS)}
    if start == "cold":
        goals["posed>=95%"] = n["posed_fraction"] >= GOAL_POSED
        goals["no_swap"] = None if n.get("identity_swaps") is None else n["identity_swaps"] == 0
        goals["steady<=1s"] = le("steady_after_s", GOAL_STEADY_S)
    else:
        goals["first_pose<=0.3s"] = le("first_pose_s", GOAL_FIRST_POSE_S)
    return goals


def _summary_line(start: str, n: dict[str, Any]) -> str:
    def f(key: str, fmt: str) -> str:
        v = n.get(key)
        return "-" if v is None else format(v, fmt)

    return (
        f"{start:5s} posed {n['frames_posed']}/{n['frames_sent']} ({100 * n['posed_fraction']:.1f} %), "
        f"swaps {f('identity_swaps', 'd')}, error {f('mean_error_mm', '.3f')} mm, "
        f"configure {f('configure_s', '.2f')} s (estimate {f('estimate_s', '.2f')} s, templates "
        f"{n.get('templates', '-')}), catch-up {f('catch_up_frames', 'd')} frames in {f('catch_up_s', '.2f')} s, "
        f"steady {f('steady_after_s', '.2f')} s after configured, first pose {f('first_pose_s', '.3f')} s "
        f"after frame 0, e2e p50/p99 {f('p50_ms', '.1f')}/{f('p99_ms', '.1f')} ms from {P99_FROM_S:g} s on, "
        f"frames dropped {n['frames_dropped']}"
    )


def cold_start(args: argparse.Namespace, stop: threading.Event) -> int:
    from smarttrack.pipelines.chain import load_chain
    from smarttrack.protocol.codec import header_to_dict
    from smarttrack.server.configure import PipelineFactory, prepare, templates_cached

    from .live import run_live

    starts = [s.strip() for s in args.starts.split(",") if s.strip()]
    bad = [s for s in starts if s not in ("cold", "warm", "disk")]
    if bad or not starts:
        print(f"smart-client soak: --starts {args.starts!r}: use a comma list of cold, warm, disk", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache_dir) if args.cache_dir else out / "cache"
    print(f"simulating scenario {args.scenario} ({args.frames} frames) ...", file=sys.stderr)
    source = scenario_source(
        args.scenario, n_frames=args.frames, seed=args.seed, small=args.small, cache_dir=args.streams_dir
    )
    header_path = out / "header.json"
    header_path.write_text(json.dumps(header_to_dict(source.header), indent=1))
    chain = load_chain(args.config)
    summary: dict[str, Any] = {
        "scenario": args.scenario,
        "frames": args.frames,
        "config": str(args.config),
        "cache_dir": str(cache),
        "starts": {},
    }
    for start in starts:
        if stop.is_set():
            break
        if start == "cold":
            shutil.rmtree(cache, ignore_errors=True)
        elif not templates_cached(chain, source.header, cache):
            print(f"[{start}] preparing the cache {cache} ...", file=sys.stderr)
            print(prepare(PipelineFactory(chain, cache), source.header, measure_warm=False).text(), file=sys.stderr)
        run_dir = out / start
        extra = ["--cache-dir", str(cache), "--scanner", args.scanner]
        if start == "warm":
            extra += ["--prepare", str(header_path)]
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        args.connect = [endpoint]
        print(
            f"[{start}] fresh smart-server, header then {len(source.lines)} lines at once, real time ...",
            file=sys.stderr,
        )
        with SpawnedServer(args.config, endpoint, run_dir / "server.log", tuple(extra)) as spawned:
            spawned.wait_ready(300.0)
            session = open_client_session(args, "soak")
            if session is None:
                return 1
            with session:
                result = run_live(
                    session,
                    keys.ScannerKeys(args.prefix, args.scanner),
                    source,
                    1.0,
                    None,
                    stop,
                    server_pid=spawned.pid,
                    congestion=args.congestion,
                    loop=False,
                    wait_configured=False,
                )
        numbers = cold_start_numbers(result, source.n_devices)
        numbers["goals"] = _goals(start, numbers)
        summary["starts"][start] = numbers
        write_report(
            analyze(result, keys.ScannerKeys(args.prefix, args.scanner), 0.0),
            result,
            run_dir,
            f"cold start ({start}): {args.scenario}, {args.frames} frames",
            0.0,
        )
        print(_summary_line(start, numbers))
        print(
            "       goals: "
            + ", ".join(f"{k} {'ok' if v else ('-' if v is None else 'MISSED')}" for k, v in numbers["goals"].items())
        )
    (out / "coldstart.json").write_text(json.dumps(summary, indent=2, default=str))
    print(f"wrote {out / 'coldstart.json'}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.cold_start:
        if not args.config:
            print("smart-client soak: --cold-start needs --config CHAIN.toml", file=sys.stderr)
            return 2
    elif args.duration_s is None:
        print("smart-client soak: --duration-s is required (except with --cold-start)", file=sys.stderr)
        return 2
    if args.spawn_server and not args.config:
        print("smart-client soak: --spawn-server needs --config CHAIN.toml", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    try:
        if args.cold_start:
            return cold_start(args, stop)
        return soak(args, stop)
    except RuntimeError as exc:
        print(f"smart-client soak: {exc}", file=sys.stderr)
        return 1


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "soak", help="latency/loss/memory soak test against a server", description=__doc__.splitlines()[0]
    )
    p.add_argument("--scenario", default="spheres-linear", help="scenario to loop (default: %(default)s)")
    p.add_argument("--frames", type=int, default=200, help="frames per plane in one loop (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="the small 64 x 64 protocol instead of the paper's")
    p.add_argument(
        "--streams-dir",
        default="out/streams",
        metavar="DIR",
        help="reuse simulated streams kept there as MRD files (default: %(default)s)",
    )
    p.add_argument(
        "--cache-dir",
        default=None,
        metavar="DIR",
        help="cache directory of the spawned server (default: the server's; with --cold-start: "
        "OUT/cache, emptied for the cold start)",
    )
    p.add_argument("--duration-s", type=float, default=None, help="wall time to stream")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor vs real time; 0 = as fast as possible")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX)
    p.add_argument("--scanner", default="soak", help="scanner id to stream as (default: %(default)s)")
    p.add_argument(
        "--congestion",
        choices=("block", "drop"),
        default="block",
        help="congestion control of the lines (drop: to measure what it loses)",
    )
    p.add_argument(
        "--warmup-s",
        type=float,
        default=300.0,
        help="RSS growth is measured after this much of the run, at most half of it (default: "
        "%(default)s; the server's RSS levels off after about 250 s of the paper protocol)",
    )
    p.add_argument(
        "--configure-timeout-s",
        type=float,
        default=300.0,
        help="how long the server may take to configure (template generation)",
    )
    p.add_argument(
        "--cold-start",
        action="store_true",
        help="measure fresh servers meeting the protocol (see --starts) instead of a soak",
    )
    p.add_argument(
        "--starts",
        default="cold,warm",
        metavar="LIST",
        help="with --cold-start: cold (empty cache), warm (cache + --prepare), disk (cache only) "
        "(default: %(default)s)",
    )
    srv = p.add_mutually_exclusive_group()
    srv.add_argument("--server-pid", type=int, default=None, help="PID of a running smart-server (for its RSS)")
    srv.add_argument("--spawn-server", action="store_true", help="start smart-server for the soak, stop it after")
    p.add_argument("--config", default=None, metavar="CHAIN.toml", help="chain of the spawned server")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
