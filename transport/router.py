"""``smart-router``: a standalone Zenoh router with the project's Zenoh options, for the production topology.

    smart-router [-l tcp/127.0.0.1:7447 ...] [--zenoh-config FILE] [--cfg KEY:VALUE ...] [--log-level INFO]

The tracking server embeds a router by default, which is right for a demo on one machine, but then killing
or restarting the server also drops the scanner's and the navigation clients' connection. In production the
router runs on its own, next to the scanner network; the server joins it with ``--mode peer --connect`` (or
``--mode client``), the scanner adapter and the navigation clients connect to it, and a server restart leaves
their sessions open. The router is a Zenoh session in router mode opened through the same options helper as
server and clients, so ``--zenoh-config`` can apply a secure profile (TLS, authentication, ACL) to it, as to
them. ``zenohd`` started with the same listen endpoints does the same job.

Logs ``smart-router ready`` with its Zenoh id and endpoints, serves until SIGINT or SIGTERM, exits 0; an
endpoint it cannot listen on exits 1.

A subscriber that stops reading behind this router fills the router's socket to it, not the server's: the
server's link to the router drains as usual (the router drops DROP outputs for the full transport only), so
the server's consumer monitor cannot see it. The router watches its own links the same way
(``smarttrack.server.consumers``, ``--slow-consumer-kib``; 0 turns it off) and publishes ``slow_consumer``
/ ``slow_consumer_cleared`` on ``<prefix>/_router/events``, naming the subscriber's Zenoh id and address.
To say what it missed, the router subscribes to every scanner's outputs (poses, images, metrics, events under
``<prefix>``) and counts them as they pass: the outputs that passed while a link was full were dropped for
it, and ``slow_consumer_cleared`` gives their number per kind (``missed_poses``, ...), as the server's own
monitor does for the subscribers connected to it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading

from .signals import stop_on_signals
from .zenoh_config import add_zenoh_arguments, config_from_args

log = logging.getLogger("smarttrack.router")


def build_parser(prog: str = "smart-router") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="standalone Zenoh router for smart-server and its clients")
    add_router_arguments(p)
    return p


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    """The router's options: the shared Zenoh ones with the server's defaults (router on tcp/127.0.0.1:7447)."""
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ERROR (default: %(default)s)")
    p.add_argument("--prefix", default="smart", help="key prefix of the router's events (default: %(default)s)")
    p.add_argument(
        "--slow-consumer-kib",
        type=int,
        default=256,
        help="a link whose send queue holds more than this for 3 polls is a slow consumer (0: do not watch)",
    )
    # The "server" role's defaults are a router's: mode router, listening on the default endpoint.
    add_zenoh_arguments(p, "server")


def serve(args: argparse.Namespace, stop: threading.Event) -> int:
    """Open the router session the options describe and hold it until ``stop`` is set; the exit code."""
    import zenoh

    try:
        conf = config_from_args(args)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    mode = json.loads(conf.get_json("mode"))
    if mode != "router":
        log.error("smart-router runs a Zenoh router, but the options ask for mode %r", mode)
        return 2
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError: port in use, bad endpoint
        log.error("cannot open the Zenoh router: %s", exc)
        return 1
    with session:
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        log.info("smart-router ready: zenoh id %s, listening on %s", session.info.zid(), endpoints)
        if args.slow_consumer_kib > 0:
            watch_consumers(session, args.prefix, args.slow_consumer_kib, stop)
        else:
            stop.wait()
        log.info("shutting down")
    log.info("stopped")
    return 0


ROUTER_NAMESPACE = "_router"  # <prefix>/_router/events: the router's own events


def watch_consumers(session, prefix: str, send_queue_kib: int, stop: threading.Event, interval_s: float = 0.5) -> None:
    """Until ``stop``: name subscribers whose link from this router does not drain, on the router's events key."""
    import zenoh

    from smarttrack.protocol.codec import encode
    from smarttrack.protocol.keys import ENCODING
    from smarttrack.server.consumers import ConsumerMonitor
    from smarttrack.server.events import EventLog
    from smarttrack.server.metrics import Counters

    events, counters = EventLog(), Counters()
    counting = count_outputs(session, prefix, counters)
    monitor = ConsumerMonitor(
        session,
        counters,
        events,
        lambda: [ROUTER_NAMESPACE],
        interval_s=interval_s,
        send_queue_kib=send_queue_kib,
    )
    pub = session.declare_publisher(
        f"{prefix}/{ROUTER_NAMESPACE}/events",
        encoding=ENCODING,
        congestion_control=zenoh.CongestionControl.DROP,
        express=True,
    )
    monitor.start()
    try:
        while not stop.wait(interval_s):
            for _, event in events.drain():
                pub.put(encode(event))
    finally:
        monitor.close()
        pub.undeclare()
        for sub in counting:
            sub.undeclare()


def count_outputs(session, prefix: str, counters) -> list:
    """Subscribers that count every scanner's outputs passing this router in ``output_puts.<kind>`` (the
    counters a server's publishers keep), leaving out the router's own events; undeclare them when done."""
    from smarttrack.protocol.keys import parse, selector
    from smarttrack.server.publish import OUTPUT_KINDS

    def counter(kind: str):
        name = f"output_puts.{kind}"

        def on_sample(sample) -> None:
            if kind == "events" and parse(str(sample.key_expr), prefix)[0] == ROUTER_NAMESPACE:
                return
            counters.add(name)

        return on_sample

    return [session.declare_subscriber(selector(kind, prefix), counter(kind)) for kind in OUTPUT_KINDS]


def main(argv: list[str] | None = None) -> int:
    stop = stop_on_signals()
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return serve(args, stop)


if __name__ == "__main__":
    sys.exit(main())
