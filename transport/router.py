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
        stop.wait()
        log.info("shutting down")
    log.info("stopped")
    return 0


def main(argv: list[str] | None = None) -> int:
    stop = stop_on_signals()
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return serve(args, stop)


if __name__ == "__main__":
    sys.exit(main())
