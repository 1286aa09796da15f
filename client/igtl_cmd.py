"""``smart-client igtl``: serve tracked devices, images and events over OpenIGTLink (3D Slicer, SlicerIGT).

    smart-client igtl [--port 18944] [--host 127.0.0.1] [--scanner ID] [--image-rate-hz 5] [--pc]

TRANSFORM ``Device<id>ToRAS`` per tracked device per frame (RAS mm), IMAGE ``Anatomical`` (and ``PC`` with
``--pc``) at most ``--image-rate-hz``, STATUS for lost devices and for server warnings and errors; a client's
TRANSFORM ``PLANE_<n>`` is published as a plane request. client/README.md lists every message.
"""

from __future__ import annotations

import argparse
import sys

from smarttrack.protocol import keys
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import add_zenoh_arguments

from .connect import open_client_session
from .igtl import DEFAULT_PORT, IgtlBridge


def run(args: argparse.Namespace) -> int:
    stop = stop_on_signals()
    session = open_client_session(args, "igtl")
    if session is None:
        return 1
    with session:
        try:
            bridge = IgtlBridge(
                session, args.prefix, args.scanner, args.host, args.port, args.image_rate_hz, args.pc, args.queue_size
            )
        except OSError as exc:
            print(f"smart-client igtl: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 1
        with bridge:
            print(
                f"serving OpenIGTLink on {bridge.host}:{bridge.port} for {args.prefix}/{args.scanner} (Ctrl-C to stop)",
                file=sys.stderr,
                flush=True,
            )
            stop.wait(args.duration_s)
        counts = bridge.counters.as_dict()
    print("igtl: " + ", ".join(f"{k} {v}" for k, v in counts.items()), file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "igtl",
        help="OpenIGTLink server for 3D Slicer (poses, images, events, planes)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port (default: %(default)s)")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default: %(default)s; 0.0.0.0 for every interface)"
    )
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    p.add_argument("--scanner", default=keys.DEFAULT_SCANNER, help="scanner id (default: %(default)s)")
    p.add_argument(
        "--image-rate-hz",
        type=float,
        default=5.0,
        help="at most this many IMAGE messages per second per image; 0: none (default: %(default)s)",
    )
    p.add_argument("--pc", action="store_true", help="also send the phase-correlation image as IMAGE 'PC'")
    p.add_argument(
        "--queue-size",
        type=int,
        default=64,
        help="messages queued per client before the oldest is dropped (default: %(default)s)",
    )
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
