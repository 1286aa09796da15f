"""``smart-client stream``: play a simulated scenario or an MRD file to the server, like a scanner would.

smart-client stream --scenario spheres-linear [--frames N] [--realtime | --fast] [--rate X] [--loop]
smart-client stream --mrd FILE.h5 [--scanner ID]
smart-client stream --scenario needle-insertion --follow [--follow-latency-frames 1] [--truth FILE]
"""

from __future__ import annotations

import argparse
import logging
import sys

from smarttrack.protocol import keys
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import add_zenoh_arguments

from .connect import open_client_session
from .streamer import LineSource, Streamer, StreamStats, limit_frames, looped, mrd_source, scenario_source

log = logging.getLogger(__name__)


def add_source_arguments(p: argparse.ArgumentParser, required: bool = True) -> None:
    src = p.add_mutually_exclusive_group(required=required)
    src.add_argument("--scenario", metavar="NAME", help="simulated scenario (smarttrack.simulation.scenarios)")
    src.add_argument("--mrd", metavar="FILE", help="an MRD (ISMRMRD HDF5) file, ours or another tool's")
    p.add_argument("--frames", type=int, default=None, help="frames per plane to stream (default: all)")
    p.add_argument("--seed", type=int, default=0, help="scenario random seed (default: %(default)s)")
    p.add_argument("--small", action="store_true", help="the small 64 x 64 protocol instead of the paper's")
    p.add_argument(
        "--streams-dir",
        default=None,
        metavar="DIR",
        help="keep simulated streams there as MRD files and reuse them (simulation is slow)",
    )


def add_stream_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    p.add_argument("--scanner", default=keys.DEFAULT_SCANNER, help="scanner id (default: %(default)s)")
    p.add_argument(
        "--congestion",
        choices=("block", "drop"),
        default="block",
        help="congestion control of the lines (default: %(default)s; drop loses lines under bursts)",
    )
    p.add_argument(
        "--wait-server-s",
        type=float,
        default=10.0,
        help="wait this long for a server's liveliness token before streaming (0: do not wait)",
    )
    p.add_argument(
        "--wait-configured-s",
        type=float,
        default=0.0,
        help="after the header, wait until the server reports the session streaming (0: do not wait)",
    )


def load_source(args: argparse.Namespace) -> LineSource:
    if args.scenario:
        source = scenario_source(
            args.scenario, n_frames=args.frames, seed=args.seed, small=args.small, cache_dir=args.streams_dir
        )
    else:
        source = mrd_source(args.mrd)
    if args.frames is not None:
        source = limit_frames(source, args.frames)
    return source


def prepare(streamer: Streamer, source: LineSource, wait_server_s: float, wait_configured_s: float) -> None:
    """Find the server, warm the transport up, publish the header and optionally wait for configuration."""
    if wait_server_s > 0:
        if streamer.wait_for_server(wait_server_s):
            streamer.warm_up()
        else:
            log.warning(
                "no server serving %s/%s after %.0f s; streaming anyway",
                streamer.keys.prefix,
                streamer.keys.scanner,
                wait_server_s,
            )
    streamer.publish_header(source.header)
    if wait_configured_s > 0 and not streamer.wait_configured(source.header.measurement_uid, wait_configured_s):
        log.warning(
            "server did not report measurement %s as streaming within %.0f s",
            source.header.measurement_uid,
            wait_configured_s,
        )


def run(args: argparse.Namespace) -> int:
    if args.follow:
        return run_following(args)
    try:
        source = load_source(args)
        scanner_keys = keys.ScannerKeys(args.prefix, args.scanner)
    except (ValueError, OSError) as exc:
        print(f"smart-client stream: {exc}", file=sys.stderr)
        return 2
    from .watch_cmd import format_event

    for e in source.events:  # what the MRD reader inferred or tolerated, before anything is sent
        print(format_event(source.name, e))
    rate = None if args.fast else args.rate
    stop = stop_on_signals()
    session = open_client_session(args, "stream")
    if session is None:
        return 1
    with session, Streamer(session, scanner_keys, args.congestion) as streamer:
        prepare(streamer, source, args.wait_server_s, args.wait_configured_s)
        lines = looped(source, None) if args.loop else source.lines
        stats = streamer.stream(lines, rate, stop=stop)
    print(summary(source, stats, rate))
    return 0


def run_following(args: argparse.Namespace) -> int:
    """A simulated scanner that honours plane requests (client/follow_stream.py): simulated as it streams."""
    from smarttrack.simulation.scenarios import SCENARIOS, make_scenario
    from smarttrack.simulation.sequence import small_header

    from .follow_stream import PlaneRequestInbox, following_lines
    from .streamer import LineSource

    if not args.scenario or args.loop or args.follow_latency_frames < 0:
        print("smart-client stream: --follow needs --scenario, no --loop, a latency >= 0", file=sys.stderr)
        return 2
    if args.scenario not in SCENARIOS:
        print(f"smart-client stream: unknown scenario {args.scenario!r}", file=sys.stderr)
        return 2
    planes = SCENARIOS[args.scenario].planes
    header = small_header(f"sim-{args.scenario}-{args.seed}-small", planes=planes) if args.small else None
    total = None if args.frames is None else args.frames * len(planes)
    sc = make_scenario(args.scenario, n_frames=total, seed=args.seed, header=header)
    scanner_keys = keys.ScannerKeys(args.prefix, args.scanner)
    inbox = PlaneRequestInbox(sc.header.measurement_uid)
    rate = None if args.fast else args.rate
    stop = stop_on_signals()
    session = open_client_session(args, "stream")
    if session is None:
        return 1
    with session, Streamer(session, scanner_keys, args.congestion) as streamer:
        sub = session.declare_subscriber(scanner_keys.plane_request, inbox.on_sample)
        try:
            prepare(
                streamer,
                LineSource(sc.header, [], sc.truth, args.scenario, sc.n_devices),
                args.wait_server_s,
                args.wait_configured_s,
            )
            stats = streamer.stream(following_lines(sc, inbox, args.follow_latency_frames), rate, stop=stop)
        finally:
            sub.undeclare()
    c = inbox.counts
    print(
        f"streamed {stats.lines_sent} lines of {args.scenario} [{sc.header.measurement_uid}] following plane "
        f"requests: {c.received} received, {c.applied} applied, {c.refused} refused, {c.foreign} for another "
        f"measurement, {c.malformed} malformed" + (" (interrupted)" if stats.interrupted else "")
    )
    if args.truth:
        print(f"truth with the plane of every frame: {sc.truth.save(args.truth)}")
    return 0


def summary(source: LineSource, stats: StreamStats, rate: float | None) -> str:
    pace = "as fast as possible" if rate is None else f"{rate:g}x real time"
    mb = stats.bytes_sent / 1e6
    return (
        f"streamed {stats.lines_sent} lines ({mb:.1f} MB of samples, {len(stats.last_sent_ns)} frames) of "
        f"{source.name} [{source.header.measurement_uid}] in {stats.duration_s:.2f} s, {pace}; "
        f"worst lag {stats.max_lag_ms:.1f} ms, slowest put {stats.put_ms_max:.1f} ms"
        + (" (interrupted)" if stats.interrupted else "")
    )


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "stream", help="stream a scenario or MRD file as a scanner would", description=__doc__.splitlines()[0]
    )
    add_source_arguments(p)
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--realtime", action="store_true", default=True, help="each line at its acquisition time (default)"
    )
    pace.add_argument("--fast", action="store_true", help="as fast as the transport takes them")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor of --realtime (default: %(default)s)")
    p.add_argument("--loop", action="store_true", help="repeat the source forever as one continuing measurement")
    p.add_argument(
        "--follow",
        action="store_true",
        help="honour plane requests (<prefix>/<scanner>/plane_request) as a scanner would; --scenario only",
    )
    p.add_argument(
        "--follow-latency-frames",
        type=int,
        default=1,
        help="with --follow: frames after the next one before a request applies (default: %(default)s)",
    )
    p.add_argument("--truth", default=None, metavar="FILE", help="with --follow: write the truth (JSON lines) there")
    add_stream_arguments(p)
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
