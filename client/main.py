"""``smart-client``: one command-line entry, one module per sub-command.

Each command module exposes ``register(subparsers)``, which adds its sub-parser and sets ``func`` to a
callable taking the parsed ``argparse.Namespace`` and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from smarttrack.forward.openmp import prefer_passive_wait

# Sub-command modules inside smarttrack.client, in the order `--help` lists them.
COMMAND_MODULES: tuple[str, ...] = (
    "stream_cmd",
    "watch_cmd",
    "igtl_cmd",
    "record_cmd",
    "soak_cmd",
    "fanout_bench",
    "chaos_cmd",
    "router_cmd",
    "replay_cmd",
    "evaluate_cmd",
    "prepare_cmd",
    "templates_cmd",
    "simulate_cmd",
    "figures_cmd",
    "secure_cmd",
    "demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="smart-client", description=__doc__.splitlines()[0])
    parser.add_argument("--log-level", default="WARNING", help="logging level (DEBUG, INFO, WARNING, ...)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"smarttrack.client.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    prefer_passive_wait()  # before the commands' modules load finufft (replay, prepare, soak run pipelines here)
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
