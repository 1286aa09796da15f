"""The one command-line -> ``zenoh.Config`` helper, shared by ``smart-server`` and every ``smart-client`` command.

Options follow zenoh-python's examples (``--mode``, ``-e/--connect``, ``-l/--listen``, ``--cfg KEY:VALUE``),
except that a Zenoh configuration *file* is ``--zenoh-config``: ``--config`` is the tracking-chain TOML of
the server (and of ``soak --spawn-server``), so it cannot also name a Zenoh file.

Defaults: the server is an embedded Zenoh *router* listening on ``tcp/127.0.0.1:7447`` (one process is a
whole installation on one machine); clients are Zenoh *clients* connecting there. Multicast scouting is off
unless ``--multicast-scouting`` is given, so nothing on the LAN is joined by accident. Timestamping is on
(the AdvancedPublisher of the header needs it) unless a ``--zenoh-config`` file decides.
"""

from __future__ import annotations

import argparse
import json
import time

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("router", "peer", "client")


class ZenohConnectError(RuntimeError):
    """The session opened but reached none of the endpoints it was told to connect to."""


def add_zenoh_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    """Add the shared Zenoh options to ``parser``.

    Parameters
    ----------
    role : {"server", "client"}
        Picks the defaults: the server is a router listening on :data:`DEFAULT_ENDPOINT`, a client
        connects to it.
    """
    if role not in ("server", "client"):
        raise ValueError(f"role must be 'server' or 'client', got {role!r}")
    g = parser.add_argument_group("zenoh")
    default_mode = "router" if role == "server" else "client"
    g.add_argument("--mode", choices=MODES, default=None, help=f"Zenoh session mode (default: {default_mode})")
    g.add_argument(
        "-e",
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"endpoint to connect to, repeatable (client default: {DEFAULT_ENDPOINT})",
    )
    g.add_argument(
        "-l",
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help=f"endpoint to listen on, repeatable (server default: {DEFAULT_ENDPOINT})",
    )
    g.add_argument("--zenoh-config", metavar="FILE", default=None, help="a Zenoh JSON5 configuration file")
    g.add_argument(
        "--cfg",
        metavar="KEY:VALUE",
        action="append",
        default=[],
        help="set one Zenoh config key to a JSON5 value, e.g. --cfg 'transport/unicast/max_links:2'",
    )
    g.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument(
        "--connect-timeout-s",
        type=float,
        default=5.0,
        help="with --connect, how long to wait for a router or peer before giving up",
    )
    parser.set_defaults(zenoh_role=role)


def config_from_args(args: argparse.Namespace) -> zenoh.Config:
    """Build the ``zenoh.Config`` the parsed options describe.

    Precedence: the ``--zenoh-config`` file, then role defaults for anything the file and the flags leave
    unset, then ``--mode``/``--connect``/``--listen``, then each ``--cfg`` in order.

    Raises
    ------
    ValueError
        A ``--cfg`` that is not ``KEY:VALUE`` or that Zenoh rejects, naming it.
    """
    conf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    role = getattr(args, "zenoh_role", "client")
    from_file = bool(args.zenoh_config)
    mode = args.mode or (None if from_file else ("router" if role == "server" else "client"))
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    connect = args.connect
    listen = args.listen
    if role == "server" and listen is None and connect is None and not from_file:
        listen = [DEFAULT_ENDPOINT]
    if role == "client" and connect is None and listen is None and not from_file:
        connect = [DEFAULT_ENDPOINT]
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        if not from_file:
            # Let open() retry for the timeout: a client started together with its router (docker compose,
            # a test) waits for it instead of failing on the first refused connection.
            conf.insert_json5("connect/timeout_ms", json.dumps(int(args.connect_timeout_s * 1000)))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if not args.multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if not from_file:
        # The scanner's header goes out through a zenoh.ext AdvancedPublisher, which needs timestamps.
        conf.insert_json5("timestamping/enabled", "true")
    for item in args.cfg:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise ValueError(f"--cfg {item!r}: expected KEY:VALUE, e.g. 'transport/unicast/max_links:2'")
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh raises ZError; say which option it was
            raise ValueError(f"--cfg {item!r}: {exc}") from None
    return conf


def connect_endpoints(conf: zenoh.Config) -> list[str]:
    """The ``connect/endpoints`` of ``conf`` (empty when it connects nowhere)."""
    raw = conf.get_json("connect/endpoints")
    value = json.loads(raw) if isinstance(raw, str) else raw
    if isinstance(value, dict):  # per-mode form {"router": [...], "peer": [...], ...}
        return [e for v in value.values() for e in (v or [])]
    return list(value or [])


def open_session(args: argparse.Namespace) -> zenoh.Session:
    """Open the session the options describe; with connect endpoints, fail loudly if none was reached.

    Raises
    ------
    ZenohConnectError
        Connect endpoints were given (or defaulted) but no router or peer answered within
        ``--connect-timeout-s``. The half-open session is closed first.
    """
    conf = config_from_args(args)
    endpoints = connect_endpoints(conf)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:  # client mode fails here when no router answers
        if endpoints:
            raise ZenohConnectError(
                f"cannot reach a Zenoh router at {', '.join(endpoints)}: {exc} "
                f"(is smart-server or zenohd running there?)"
            ) from None
        raise
    if endpoints:
        try:
            wait_connected(session, args.connect_timeout_s, endpoints)
        except ZenohConnectError:
            session.close()
            raise
    return session


def wait_connected(session: zenoh.Session, timeout_s: float, endpoints: list[str] | None = None) -> None:
    """Wait until ``session`` sees at least one router or peer; ZenohConnectError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        info = session.info
        if info.routers_zid() or info.peers_zid():
            return
        if time.monotonic() >= deadline:
            where = ", ".join(endpoints or []) or "the configured endpoints"
            raise ZenohConnectError(
                f"no Zenoh router or peer reached at {where} within {timeout_s:g} s "
                f"(is smart-server or zenohd running there?)"
            )
        time.sleep(0.02)
