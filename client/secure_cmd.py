"""``smart-client secure-site``: certificates, passwords, ACL and Zenoh files of a secure deployment.

    smart-client secure-site --out DIR [--scanner ID ...] [--navigation NAME ...] [--host NAME ...]
                             [--port 7447] [--prefix smart] [--days 365] [--install-dir DIR]

Writes the site directory that :mod:`smarttrack.transport.secure` describes. Written again into the same DIR
(a principal added), it keeps the CA and the passwords already there, so the files the other principals
hold stay valid. Then::

    smart-server --config spheres --zenoh-config DIR/router.json5
    smart-client stream --scanner scanner-1 --zenoh-config DIR/scanner-1.json5 ...
    smart-client watch --zenoh-config DIR/navigation-1.json5

Exit codes: 0 written, 2 a bad name or openssl missing or failing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from smarttrack.transport.secure import SecureSiteError, SitePlan, write_site


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "secure-site",
        help="write certificates, passwords, ACL and Zenoh files of a secure site",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="site directory to write")
    p.add_argument(
        "--scanner",
        action="append",
        default=None,
        metavar="ID",
        help="scanner principal = scanner id, repeatable (default: scanner-1)",
    )
    p.add_argument(
        "--navigation",
        action="append",
        default=None,
        metavar="NAME",
        help="read-only principal, repeatable (default: navigation-1)",
    )
    p.add_argument(
        "--server", default="server", metavar="NAME", help="the tracking server's principal (default: %(default)s)"
    )
    p.add_argument(
        "--host",
        action="append",
        default=None,
        metavar="NAME",
        help="router DNS name or IP in its certificate, repeatable; clients connect to the first "
        "(default: localhost, 127.0.0.1)",
    )
    p.add_argument("--port", type=int, default=7447, help="router TLS port (default: %(default)s)")
    p.add_argument("--prefix", default="smart", help="key prefix (default: %(default)s)")
    p.add_argument(
        "--install-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where DIR will be on the machines using it (e.g. /site in a container); the Zenoh "
        "files name their certificates there (default: DIR, absolute)",
    )
    p.add_argument("--days", type=int, default=365, help="certificate validity; the CA's is 10x (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        plan = SitePlan(
            scanners=tuple(args.scanner or ("scanner-1",)),
            navigation=tuple(args.navigation or ("navigation-1",)),
            hosts=tuple(args.host or ("localhost", "127.0.0.1")),
            port=args.port,
            prefix=args.prefix,
            server=args.server,
            days=args.days,
        )
        files = write_site(plan, args.out, args.install_dir)
    except (SecureSiteError, OSError) as exc:
        print(f"smart-client secure-site: {exc}", file=sys.stderr)
        return 2
    print(f"secure site written to {args.out} (keep ca.key offline; give each principal only its own files)")
    for name, path in files.items():
        print(f"  {name:<16} --zenoh-config {path}")
    return 0
