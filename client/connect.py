"""Opening the Zenoh session of a ``smart-client`` command, the same way for every command.

A command that cannot reach a router says so on stderr, prefixed with its name, and exits 1; every other
Zenoh error propagates (a bad endpoint or ``--cfg`` is a bug in the command line, not an absent server).
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from smarttrack.transport.zenoh_config import ZenohConnectError, open_session

__all__ = ["open_client_session"]


def open_client_session(args: argparse.Namespace, command: str) -> zenoh.Session | None:
    """Open the session the parsed Zenoh options describe, or report why not.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed options of a parser that :func:`~smarttrack.transport.zenoh_config.add_zenoh_arguments` set up.
    command : str
        The sub-command's name, for the message (``smart-client COMMAND: ...``).

    Returns
    -------
    zenoh.Session or None
        The open session (the caller closes it, e.g. ``with session:``); None when no router or peer
        answered, after the reason was printed to stderr. The caller then returns exit code 1.
    """
    try:
        return open_session(args)
    except ZenohConnectError as exc:
        print(f"smart-client {command}: {exc}", file=sys.stderr)
        return None
