"""``smart-client templates``: simulate (or refresh) the FORECAST templates of a device for a sequence."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from smarttrack.protocol.messages import CORONAL, SAGITTAL

PLANES = {"coronal": CORONAL, "sagittal": SAGITTAL}


def parse_params(items: list[str]) -> dict:
    """``k=v`` pairs; values parsed as JSON where they can be (numbers, lists), else kept as strings."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--param {item!r} is not key=value")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
        if isinstance(out[key], list):
            out[key] = tuple(out[key])
    return out


def load_header(path: str | None, planes: str | None, small: bool):
    """A SequenceHeader from a JSON file (``smarttrack.protocol.codec``) or the paper's defaults."""
    from smarttrack.simulation.sequence import paper_header, small_header

    if path:
        from smarttrack.protocol.codec import header_from_dict

        header = header_from_dict(json.loads(Path(path).read_text()))
        if planes:
            raise ValueError("--planes cannot change the planes of a --header file")
        return header
    chosen = (CORONAL,)
    if planes:
        names = [p.strip().lower() for p in planes.split(",") if p.strip()]
        bad = [n for n in names if n not in PLANES]
        if bad or not names:
            raise ValueError(f"--planes {planes!r}: use a comma list of {sorted(PLANES)}")
        chosen = tuple(PLANES[n] for n in names)
    return small_header(planes=chosen) if small else paper_header(planes=chosen)


def run(args: argparse.Namespace) -> int:
    from smarttrack.forward.devices import make_device
    from smarttrack.forward.spins import SimulationGrid
    from smarttrack.forward.templates import build_library, load_or_build, needle_directions

    try:
        params = parse_params(args.param or [])
        header = load_header(args.header, args.planes, args.small)
        device = make_device(args.device, **params)
        grid = SimulationGrid(spacing_mm=args.spacing_mm, box_mm=(args.box_mm, args.box_mm))
    except (OSError, ValueError, TypeError) as exc:
        print(f"templates: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    for plane in range(len(header.planes)):
        if args.library_deg:
            if args.device != "needle":
                print("templates: --library-deg needs --device needle", file=sys.stderr)
                return 2
            dirs = needle_directions(device.params["direction"], args.library_deg, args.library_rings)
            devices = [make_device("needle", **{**device.params, "direction": tuple(d), "bevel_dir": None})
                       for d in dirs]
            tpls = build_library(devices, header, plane, cache_dir=out, grid=grid, progress=not args.quiet)
        else:
            tpls = [load_or_build(out, device, header, plane, grid=grid, progress=not args.quiet)]
        for t in tpls:
            print(f"plane {plane}: {t.device} {json.dumps(t.device_params)} ({t.build_s:.1f} s) "
                  f"hash {t.header_hash}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("templates", help="simulate FORECAST device templates for a sequence",
                              description=__doc__)
    p.add_argument("--device", required=True, help="device model: sphere, needle or file")
    p.add_argument("--param", action="append", metavar="K=V",
                   help="device parameter, e.g. radius_mm=0.25 or direction=[0,0,1] (repeatable)")
    p.add_argument("--header", metavar="JSON", help="SequenceHeader JSON (default: the paper's protocol)")
    p.add_argument("--planes", help="comma list of coronal,sagittal (with the default header)")
    p.add_argument("--small", action="store_true", help="the small 64 x 64 test protocol")
    p.add_argument("--spacing-mm", type=float, default=0.15, help="spin spacing (default %(default)s)")
    p.add_argument("--box-mm", type=float, default=25.0, help="in-plane simulation box (default %(default)s)")
    p.add_argument("--library-deg", type=float, default=0.0,
                   help="needle only: also directions on cones up to this angle around --param direction")
    p.add_argument("--library-rings", type=int, default=1, help="cones of the library (default %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR", help="template cache directory")
    p.set_defaults(func=run)
