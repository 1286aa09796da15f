"""``smart-server``: the tracking daemon's command line.

    smart-server --config spheres [--cache-dir DIR] [--prepare FILE ...] [--prefix smart]
                 [--scanner '*'] [--log-level INFO] [--metrics-port 9464 [--metrics-host 127.0.0.1]]
                 [bounds: --max-sessions 4 --max-scanners 16 --memory-budget-mib M --idle-timeout-s 120 ...]

Loads the chain (a bad file exits 2 with the file, stage and key named), prepares the pipeline for every
``--prepare`` header (a ``.json`` header or an MRD file: templates simulated or loaded into the cache, FFTs
planned in this process; a file it cannot use exits 2), opens the Zenoh session (an embedded router on
tcp/127.0.0.1:7447 unless told otherwise; with ``--connect`` it exits 1 if no router or peer answers),
serves until SIGINT or SIGTERM, then shuts down cleanly and exits 0. With ``--metrics-port`` it serves its
Prometheus metrics over HTTP (a port it cannot bind exits 1).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading

from smarttrack.forward.openmp import prefer_passive_wait
from smarttrack.protocol import keys
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import ZenohConnectError, add_zenoh_arguments, open_session

log = logging.getLogger("smarttrack.server")

# glibc malloc arenas of the server process: few threads allocate much (the dispatcher, one worker per running
# session), and each extra arena keeps memory that cannot be given back.
MALLOC_ARENAS = 4


def build_parser() -> argparse.ArgumentParser:
    from .ingest import DEFAULT_CAPACITY_MIB
    from .session import SessionSettings  # here, not at import: main() sets OMP_WAIT_POLICY first

    p = argparse.ArgumentParser(prog="smart-server", description="SMART tracking server over Zenoh")
    p.add_argument(
        "--config",
        required=True,
        metavar="CHAIN",
        help="tracking chain: a shipped chain's name (spheres, needle, needle-45, needle-dualplane) "
        "or a CHAIN.toml path",
    )
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    p.add_argument("--scanner", default="*", help="scanner id to serve, or '*' for all (default: %(default)s)")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR (default: %(default)s)")
    p.add_argument(
        "--cache-dir",
        default=None,
        metavar="DIR",
        help="templates, density weights and configure times (default: $SMARTTRACK_CACHE_DIR, else "
        "$XDG_CACHE_HOME/smarttrack, else ~/.cache/smarttrack)",
    )
    p.add_argument(
        "--prepare",
        nargs="+",
        default=[],
        metavar="FILE",
        help="configure for these headers (.json, or MRD files) before serving",
    )
    s = p.add_argument_group("bounds")
    s.add_argument(
        "--max-queued-frames",
        type=int,
        default=2,
        help="frames waiting for the pipeline before the oldest is dropped (default: %(default)s)",
    )
    s.add_argument(
        "--max-buffered-lines",
        type=int,
        default=SessionSettings.max_buffered_lines,
        help="lines held while a pipeline is configured or a header is missing (default: %(default)s)",
    )
    s.add_argument(
        "--max-buffered-mib",
        type=float,
        default=SessionSettings.max_buffered_mib,
        help="the same, in MiB of line data (default: %(default)s)",
    )
    s.add_argument(
        "--ingest-capacity",
        type=int,
        default=8192,
        help="messages between the Zenoh callbacks and the dispatcher (default: %(default)s)",
    )
    s.add_argument(
        "--ingest-capacity-mib",
        type=float,
        default=DEFAULT_CAPACITY_MIB,
        help="the same, in MiB of payload (default: %(default)s)",
    )
    s.add_argument(
        "--slow-consumer-kib",
        type=int,
        default=256,
        help="a subscriber whose link holds more than this unsent for 1.5 s is reported as a slow "
        "consumer (default: %(default)s)",
    )
    s.add_argument(
        "--idle-flush-s",
        type=float,
        default=1.0,
        help="complete an open frame after this long without lines (default: %(default)s)",
    )
    d = SessionSettings()
    s.add_argument(
        "--max-sessions",
        type=int,
        default=d.max_sessions,
        help="sessions configuring or running at once; a header beyond is refused (default: %(default)s)",
    )
    s.add_argument(
        "--max-scanners",
        type=int,
        default=d.max_scanners,
        help="scanner ids with a session or held lines at once (default: %(default)s)",
    )
    s.add_argument(
        "--max-waiting-mib",
        type=float,
        default=d.max_waiting_mib,
        help="MiB of lines held for headers not seen yet, over every scanner (default: %(default)s)",
    )
    s.add_argument(
        "--idle-timeout-s",
        type=float,
        default=d.idle_timeout_s,
        help="end a session that gets no line for this long, and discard lines held this long "
        "for a header that never came (default: %(default)s)",
    )
    s.add_argument(
        "--memory-budget-mib",
        type=float,
        default=None,
        help="estimated MiB all pipelines together may hold; a header beyond is refused (default: "
        f"a quarter of this machine's memory, at most 4096: {d.memory_budget_mib:.0f})",
    )
    s.add_argument(
        "--max-compute-ratio",
        type=float,
        default=d.max_compute_ratio,
        help="refuse a header whose frames would take longer than this many frame times to "
        "process (default: %(default)s)",
    )
    s.add_argument(
        "--min-frame-profiles-fraction",
        type=float,
        default=d.min_frame_profiles_fraction,
        help="a frame with fewer profiles than this fraction of a frame's (at least 2) is not "
        "processed, counted as frames_too_sparse (default: %(default)s)",
    )
    s.add_argument(
        "--max-shared-speed",
        type=float,
        default=d.max_shared_speed,
        metavar="X",
        help="while another scanner is streaming, a session processes at most X times its real-time frame rate "
        "(a faster stream drops its own frames, latest wins; 0: off; default: %(default)s)",
    )
    s.add_argument(
        "--no-bridge",
        dest="bridge_header_changes",
        action="store_false",
        help="a changed header under the same uid waits for its own pipeline, even when the running "
        "one could serve it meanwhile",
    )
    m = p.add_argument_group("metrics")
    m.add_argument(
        "--metrics-port",
        type=_port,
        default=0,
        metavar="PORT",
        help="serve Prometheus metrics on http://HOST:PORT/metrics (Prometheus' usual port for an "
        "exporter like this is 9464; default 0: off)",
    )
    m.add_argument(
        "--metrics-host",
        default="127.0.0.1",
        metavar="HOST",
        help="address the metrics endpoint binds (default: %(default)s; 0.0.0.0 in a container)",
    )
    add_zenoh_arguments(p, "server")
    return p


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0-65535, got {port}")
    return port


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    """Serve until ``stop`` is set; return the exit code."""
    from smarttrack.pipelines import fftw_wisdom
    from smarttrack.pipelines.chain import ChainConfigError, load_chain

    from .configure import PipelineFactory, prepare, read_header_file
    from .memory import freeze_long_lived
    from .node import ServerNode
    from .prometheus import MetricsServer, ServerMetrics
    from .session import SessionSettings
    from .status import chain_config

    try:
        chain = load_chain(args.config)
        settings = SessionSettings(
            max_queued_frames=args.max_queued_frames,
            max_buffered_lines=args.max_buffered_lines,
            max_buffered_mib=args.max_buffered_mib,
            idle_flush_s=args.idle_flush_s,
            max_sessions=args.max_sessions,
            max_scanners=args.max_scanners,
            max_waiting_mib=args.max_waiting_mib,
            idle_timeout_s=args.idle_timeout_s,
            max_compute_ratio=args.max_compute_ratio,
            min_frame_profiles_fraction=args.min_frame_profiles_fraction,
            bridge_header_changes=args.bridge_header_changes,
            max_shared_speed=args.max_shared_speed,
            **({} if args.memory_budget_mib is None else {"memory_budget_mib": args.memory_budget_mib}),
        )
        if args.scanner != "*":
            keys.check_chunk(args.scanner, "--scanner")
        for chunk in args.prefix.split("/"):
            keys.check_chunk(chunk, "--prefix chunk")
    except (ChainConfigError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    factory = PipelineFactory(chain, args.cache_dir)
    log.info("cache directory %s", factory.cache_dir)
    for path in args.prepare:
        if stop.is_set():
            return 0
        try:
            report = prepare(factory, read_header_file(path))
        except (OSError, ValueError) as exc:  # ConfigureError and ProtocolError are ValueErrors
            log.error("--prepare %s: %s", path, exc)
            return 2
        for line in report.text().splitlines():
            log.info("%s", line)
    try:
        session = open_session(args)
    except ZenohConnectError as exc:
        log.error("%s", exc)
        return 1
    except Exception as exc:  # zenoh.ZError: bad endpoint, port in use, unreachable router in client mode
        log.error("cannot open the Zenoh session: %s", exc)
        return 1
    metrics = ServerMetrics()
    exporter = None
    if args.metrics_port:
        try:
            exporter = MetricsServer(metrics.registry, args.metrics_host, args.metrics_port)
        except OSError as exc:  # port in use, unknown host
            log.error("cannot serve metrics on %s:%d: %s", args.metrics_host, args.metrics_port, exc)
            session.close()
            return 1
        log.info("metrics on %s", exporter.url)
    with session:
        config = {
            "chain": chain_config(chain),
            "cache_dir": str(factory.cache_dir),
            "fftw_wisdom": fftw_wisdom.probe().reason,
            "prepared": list(args.prepare),
        }
        node = ServerNode(
            session,
            factory,
            prefix=args.prefix,
            scanner=args.scanner,
            config=config,
            settings=settings,
            ingest_capacity=args.ingest_capacity,
            ingest_capacity_mib=args.ingest_capacity_mib,
            metrics=metrics,
            slow_consumer_kib=args.slow_consumer_kib,
        )
        node.start()
        # What start-up built lives as long as the process: out of the collector's way (server.memory).
        frozen, ms = freeze_long_lived()
        log.info("froze %d long-lived objects for the garbage collector in %.0f ms", frozen, ms)
        log.info(
            "smart-server ready: chain %s, serving %s/%s, zenoh id %s",
            chain.name,
            args.prefix,
            args.scanner,
            session.info.zid(),
        )
        try:
            stop.wait()
        finally:
            log.info("shutting down")
            node.close()
            if exporter is not None:
                exporter.close()
    log.info("stopped")
    return 0


def main(argv: list[str] | None = None) -> int:
    # First, so that a SIGTERM during start-up (loading the chain, opening Zenoh) still shuts down cleanly.
    stop = stop_on_signals()
    prefer_passive_wait()  # before the pipeline import in run(): libgomp reads it when it loads
    args = build_parser().parse_args(argv)
    if "MALLOC_ARENA_MAX" not in os.environ:  # before Zenoh's and the workers' threads; see server.memory
        from .memory import limit_malloc_arenas

        limit_malloc_arenas(MALLOC_ARENAS)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return run(args, stop)


if __name__ == "__main__":
    sys.exit(main())
