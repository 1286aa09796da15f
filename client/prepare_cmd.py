"""``smart-client prepare``: fill the cache for a protocol before a procedure.

    smart-client prepare --header PROTOCOL.json | --mrd FILE.h5 [--config CHAIN.toml] [--cache-dir DIR]
                         [--json]

Configures the chain's pipeline for the header the way a server does for a new measurement: FORECAST
templates simulated (or found) in ``DIR/templates``, density weights and NUFFT plans computed. Prints what
it built, how long configuring took cold and how long it takes again in a process that has prepared (what
``smart-server --prepare`` gives the first session). A header file is the protocol's dict form
(``smart-client simulate`` writes one beside its MRD file, ``smarttrack.protocol.codec.header_to_dict``).
Exit 2 for a file or chain it cannot use, 1 when the chain cannot serve the header.
"""

from __future__ import annotations

import argparse
import json
import sys


def run(args: argparse.Namespace) -> int:
    from smarttrack.pipelines.chain import ChainConfigError, ConfigureError, load_chain
    from smarttrack.server.configure import PipelineFactory, prepare, read_header_file

    path = args.header or args.mrd
    try:
        chain = load_chain(args.config)
    except ChainConfigError as exc:
        print(f"prepare: {exc}", file=sys.stderr)
        return 2
    if args.header and not path.lower().endswith(".json"):
        print(f"prepare: --header {path}: expected a .json header (use --mrd for an MRD file)", file=sys.stderr)
        return 2
    try:
        header = read_header_file(path)
    except (OSError, ValueError) as exc:
        print(f"prepare: cannot read a header from {path}: {exc}", file=sys.stderr)
        return 2
    factory = PipelineFactory(chain, args.cache_dir)
    print(
        f"configuring chain {chain.name} for {header.measurement_uid} (cache {factory.cache_dir}) ...", file=sys.stderr
    )
    try:
        report = prepare(factory, header)
    except ConfigureError as exc:
        print(f"prepare: the chain cannot serve this header: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(report.as_dict(), indent=1) if args.json else report.text())
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "prepare", help="fill the cache (templates, weights, plans) for a protocol", description=__doc__.splitlines()[0]
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--header", metavar="FILE.json", help="SequenceHeader in its dict form (JSON)")
    src.add_argument("--mrd", metavar="FILE", help="an MRD file whose header to prepare for")
    p.add_argument(
        "--config", default="spheres", metavar="CHAIN", help="the chain the server runs (default: %(default)s)"
    )
    p.add_argument(
        "--cache-dir",
        default=None,
        metavar="DIR",
        help="cache directory (default: $SMARTTRACK_CACHE_DIR, else $XDG_CACHE_HOME/smarttrack, "
        "else ~/.cache/smarttrack); give the server the same",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)
