"""``smart-client soak``: hold a server under a simulated line stream and report latency, losses and memory.

    smart-client soak --scenario spheres-linear --duration-s 1800 --rate 1 --out out/soak
                      [--server-pid PID | --spawn-server --config configs/spheres.toml]

Streams the scenario in a loop (one continuing measurement) at ``--rate`` times real time and reports:
end-to-end latency p50/p99/max (scanner-side ``sent_ns`` of a frame's last line -> its PoseFrame received
here, one host clock), lost lines (sent minus what the server's status counted), dropped frames
(latest-frame-wins in the server), server RSS over time (``/proc/<pid>/status`` VmRSS) and tracking accuracy
against the scenario's ground truth. Writes ``report.txt``, ``report.json``, ``latency_histogram.png``,
``server_rss.png`` and ``position_error.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from pathlib import Path

from smarttrack.protocol import keys
from smarttrack.server.signals import stop_on_signals
from smarttrack.server.zenoh_config import ZenohConnectError, add_zenoh_arguments, open_session

from .live import SpawnedServer, analyze, free_port, run_live, write_report
from .report import format_report
from .streamer import scenario_source

log = logging.getLogger(__name__)


def soak(args: argparse.Namespace, stop: threading.Event) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"simulating scenario {args.scenario} ({args.frames} frames per loop) ...", file=sys.stderr)
    source = scenario_source(args.scenario, n_frames=args.frames, seed=args.seed, small=args.small,
                             cache_dir=args.cache_dir)
    scanner_keys = keys.ScannerKeys(args.prefix, args.scanner)
    spawned = None
    try:
        if args.spawn_server:
            if not args.connect:  # a free port, so a server already on 7447 is neither hit nor in the way
                args.connect = [f"tcp/127.0.0.1:{free_port()}"]
            endpoint = args.connect[0]
            spawned = SpawnedServer(args.config, endpoint, out / "server.log").__enter__()
            spawned.wait_ready(120.0)
            server_pid = spawned.pid
        else:
            server_pid = args.server_pid
        with open_session(args) as session:
            rate = None if args.rate <= 0 else args.rate
            print(f"streaming for {args.duration_s:.0f} s at {args.rate:g}x real time ...", file=sys.stderr)
            result = run_live(session, scanner_keys, source, rate, args.duration_s, stop, server_pid=server_pid,
                              congestion=args.congestion, configure_timeout_s=args.configure_timeout_s)
    finally:
        if spawned is not None:
            rc = spawned.stop()
            if rc != 0:
                print(f"smart-server exited with {rc}; see {out / 'server.log'}", file=sys.stderr)
    warmup_s = min(args.warmup_s, 0.5 * args.duration_s)
    report = analyze(result, scanner_keys, warmup_s)
    report["settings"] = {"rate": args.rate, "duration_s": args.duration_s, "congestion": args.congestion,
                          "frames_per_loop": args.frames, "warmup_s": warmup_s, "server_pid": server_pid,
                          "spawned_server": bool(args.spawn_server)}
    title = f"soak: {args.scenario} at {args.rate:g}x for {args.duration_s:.0f} s ({args.congestion})"
    paths = write_report(report, result, out, title, warmup_s)
    print(format_report(report))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def run(args: argparse.Namespace) -> int:
    if args.spawn_server and not args.config:
        print("smart-client soak: --spawn-server needs --config CHAIN.toml", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    try:
        return soak(args, stop)
    except ZenohConnectError as exc:
        print(f"smart-client soak: {exc}", file=sys.stderr)
        return 1
    except RuntimeError as exc:
        print(f"smart-client soak: {exc}", file=sys.stderr)
        return 1


def register(subparsers) -> None:
    p = subparsers.add_parser("soak", help="latency/loss/memory soak test against a server",
                              description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="spheres-linear", help="scenario to loop (default: %(default)s)")
    p.add_argument("--frames", type=int, default=200, help="frames per plane in one loop (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="the small 64 x 64 protocol instead of the paper's")
    p.add_argument("--cache-dir", default="out/streams", metavar="DIR",
                   help="reuse simulated streams kept there as MRD files (default: %(default)s)")
    p.add_argument("--duration-s", type=float, required=True, help="wall time to stream")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor vs real time; 0 = as fast as possible")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX)
    p.add_argument("--scanner", default="soak", help="scanner id to stream as (default: %(default)s)")
    p.add_argument("--congestion", choices=("block", "drop"), default="block",
                   help="congestion control of the lines (drop: to measure what it loses)")
    p.add_argument("--warmup-s", type=float, default=300.0,
                   help="RSS growth is measured after this much of the run, at most half of it (default: "
                        "%(default)s; the server's RSS levels off after about 250 s of the paper protocol)")
    p.add_argument("--configure-timeout-s", type=float, default=300.0,
                   help="how long the server may take to configure (template generation)")
    srv = p.add_mutually_exclusive_group()
    srv.add_argument("--server-pid", type=int, default=None, help="PID of a running smart-server (for its RSS)")
    srv.add_argument("--spawn-server", action="store_true", help="start smart-server for the soak, stop it after")
    p.add_argument("--config", default=None, metavar="CHAIN.toml", help="chain of the spawned server")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
