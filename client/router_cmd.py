"""``smart-client router``: the standalone Zenoh router (the same as ``smart-router``), for the production topology.

    smart-client router [-l tcp/127.0.0.1:7447 ...] [--zenoh-config FILE]

See :mod:`smarttrack.transport.router`.
"""

from __future__ import annotations

import argparse

from smarttrack.transport.router import add_router_arguments, serve
from smarttrack.transport.signals import stop_on_signals


def run(args: argparse.Namespace) -> int:
    return serve(args, stop_on_signals())


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "router",
        help="standalone Zenoh router (server restarts keep clients connected)",
        description=__doc__.splitlines()[0],
    )
    add_router_arguments(p)
    p.set_defaults(func=run)
