"""``smart-client stream``: play a simulated scenario or an MRD file to the server, like a scanner would.

smart-client stream --scenario spheres-linear [--frames N] [--realtime | --fast] [--rate X] [--loop]
smart-client stream --mrd FILE.h5 [--scanner ID]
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
    add_stream_arguments(p)
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
