"""``smart-client watch``: a live table of tracked devices (position, state, latency) and server events.

    smart-client watch [--scanner ID] [--jsonl FILE] [--duration-s S]

Each PoseFrame prints one row per device; the latency column is the server's (last line received -> pose
published) and, where the frame's metrics arrived, its processing time. ``--jsonl`` writes every pose,
metrics and event message as one JSON object per line (the protocol map plus ``received_ns``).
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import TextIO

from smarttrack.protocol import keys
from smarttrack.protocol.codec import to_dict
from smarttrack.protocol.messages import Event, FrameMetrics, PoseFrame
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import add_zenoh_arguments

from .connect import open_client_session
from .outputs import OutputCollector, Received

HEADER = (
    f"{'scanner':<10} {'frame':>6} {'pl':>2} {'dev':>3} {'x mm':>8} {'y mm':>8} {'z mm':>8} "
    f"{'state':<10} {'lat ms':>7} {'proc ms':>7}"
)


def format_pose_rows(scanner: str, pose: PoseFrame) -> list[str]:
    """Table rows of one PoseFrame (one per device; a dash row when nothing is tracked)."""
    lat = pose.latency
    lat_ms = (lat.published_ns - lat.last_line_received_ns) / 1e6
    if not pose.devices:
        return [
            f"{scanner:<10} {pose.frame:>6} {pose.plane:>2} {'-':>3} {'':>8} {'':>8} {'':>8} {'-':<10} "
            f"{lat_ms:>7.1f} {lat.processing_ms:>7.1f}"
        ]
    return [
        f"{scanner:<10} {pose.frame:>6} {pose.plane:>2} {d.id:>3} {d.position_mm[0]:>8.2f} "
        f"{d.position_mm[1]:>8.2f} {d.position_mm[2]:>8.2f} {d.state:<10} {lat_ms:>7.1f} "
        f"{lat.processing_ms:>7.1f}"
        for d in pose.devices
    ]


def format_event(scanner: str, event: Event) -> str:
    return f"[{scanner}] {event.level.upper()} {event.code}: {event.message}"


def jsonl_record(r: Received) -> str:
    d = to_dict(r.message)
    d["scanner"] = r.scanner
    d["received_ns"] = r.received_ns
    return json.dumps(d)


def watch(
    collector: OutputCollector,
    out: TextIO,
    stop: threading.Event,
    duration_s: float | None,
    jsonl: TextIO | None = None,
    quiet: bool = False,
) -> dict[str, int]:
    """Print rows as outputs arrive until ``stop`` or ``duration_s``; return message counts."""
    t_end = None if duration_s is None else time.monotonic() + duration_s
    counts = {"poses": 0, "metrics": 0, "events": 0}
    if not quiet:
        print(HEADER, file=out, flush=True)
    while True:
        finished = stop.is_set() or (t_end is not None and time.monotonic() >= t_end)
        for r in collector.take():  # once more after the end: what arrived meanwhile is kept too
            counts[r.topic] = counts.get(r.topic, 0) + 1
            if jsonl is not None:
                jsonl.write(jsonl_record(r) + "\n")
            if not quiet:
                _print(r, out)
        out.flush()
        if jsonl is not None:
            jsonl.flush()
        if finished:
            return counts
        stop.wait(0.05)


def _print(r: Received, out: TextIO) -> None:
    if isinstance(r.message, PoseFrame):
        for row in format_pose_rows(r.scanner, r.message):
            print(row, file=out)
    elif isinstance(r.message, Event):
        print(format_event(r.scanner, r.message), file=out)
    elif isinstance(r.message, FrameMetrics) and r.message.lines_missing:
        m = r.message
        print(f"[{r.scanner}] frame {m.frame} plane {m.plane}: {m.lines_missing} lines missing", file=out)


def run(args: argparse.Namespace) -> int:
    stop = stop_on_signals()
    session = open_client_session(args, "watch")
    if session is None:
        return 1
    jsonl = Path(args.jsonl).open("w") if args.jsonl else None
    try:
        with session:
            collector = OutputCollector(session, args.prefix, args.scanner, topics=("poses", "metrics", "events"))
            print(f"watching {args.prefix}/{args.scanner} (Ctrl-C to stop)", file=sys.stderr, flush=True)
            try:
                counts = watch(collector, sys.stdout, stop, args.duration_s, jsonl, quiet=args.quiet)
            finally:
                collector.close()
    finally:
        if jsonl is not None:
            jsonl.close()
    print(
        f"received {counts.get('poses', 0)} pose frames, {counts.get('metrics', 0)} metrics, "
        f"{counts.get('events', 0)} events",
        file=sys.stderr,
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "watch", help="live table of tracked devices and latency", description=__doc__.splitlines()[0]
    )
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    p.add_argument("--scanner", default="*", help="scanner id, or '*' for all (default: %(default)s)")
    p.add_argument("--jsonl", metavar="FILE", help="also record every message as JSON lines")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--quiet", action="store_true", help="no table (with --jsonl: record only)")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
