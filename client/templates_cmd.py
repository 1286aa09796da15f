"""``smart-client templates``: simulate the FORECAST template tables of a device for a sequence into the cache.

Run it before a procedure so the server finds the templates of the protocol cached (keyed by the device,
the header hash and the settings) and configures in well under a second. ``--config CHAIN.toml`` takes the
device and the settings from the chain's ``[template]``, so the tables are exactly the ones that chain looks
for. ``--bench`` measures the provider instead (build time, ``spokes()`` cost, interpolation accuracy).
"""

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


def _device_and_settings(args: argparse.Namespace):
    """(device name, params, TableSettings) from ``--config`` or from the command line."""
    from smarttrack.forward.provider import TableSettings
    from smarttrack.forward.spins import SimulationGrid

    if args.config:
        from smarttrack.pipelines.chain import load_chain

        chain = load_chain(args.config)
        if chain.template is None:
            raise ValueError(f"{args.config} has no [template] section")
        if args.device or args.param:
            raise ValueError("--device / --param come from the chain's [template] with --config")
        return chain.template.device, dict(chain.template.params), chain.template.settings
    if not args.device:
        raise ValueError("give --device (sphere, needle or file) or --config CHAIN.toml")
    grid = SimulationGrid(spacing_mm=args.spacing_mm, box_mm=(args.box_mm, args.box_mm))
    return (
        args.device,
        parse_params(args.param or []),
        TableSettings(grid=grid, t2star_ms=args.t2star_ms, eps=args.eps, n_theta=args.n_theta),
    )


def _bench(device, header, quick: bool) -> int:
    from smarttrack.forward.bench import bench_accuracy, bench_build, bench_spokes, format_report
    from smarttrack.forward.provider import TemplateProvider

    build = bench_build(device, header, repeats=3)
    spokes = bench_spokes(TemplateProvider.build(device, header))
    accuracy = None if quick else bench_accuracy(device, header)
    print("\n".join(format_report(build, spokes, accuracy)))
    return 0


def run(args: argparse.Namespace) -> int:
    from smarttrack.forward.devices import make_device
    from smarttrack.forward.provider import load_or_build, template_path
    from smarttrack.pipelines.cache import cache_subdir

    try:
        name, params, settings = _device_and_settings(args)
        header = load_header(args.header, args.planes, args.small)
        device = make_device(name, **params)
    except (OSError, ValueError, TypeError, KeyError) as exc:
        print(f"templates: {exc}", file=sys.stderr)
        return 2
    if args.bench:
        return _bench(device, header, args.quick)
    cache = cache_subdir(args.cache_dir, "templates")
    for plane in range(len(header.planes)):
        path = template_path(cache, device.name, device.params, header, plane, settings)
        mtime = path.stat().st_mtime_ns if path.exists() else None
        t = load_or_build(cache, device, header, plane, settings, progress=not args.quiet)
        how = "cached" if mtime == path.stat().st_mtime_ns else "built"
        print(
            f"plane {plane}: {t.device} {json.dumps(t.device_params)} {t.n_theta} angles x "
            f"{t.samples.shape[0]} tables ({how}; build {t.build_s:.1f} s) hash {t.header_hash} -> {path}"
        )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "templates", help="simulate FORECAST device templates for a sequence into the cache", description=__doc__
    )
    p.add_argument("--device", help="device model: sphere, needle or file")
    p.add_argument(
        "--param",
        action="append",
        metavar="K=V",
        help="device parameter, e.g. radius_mm=0.25 or direction=[0,0,1] (repeatable)",
    )
    p.add_argument("--config", metavar="CHAIN.toml", help="take the device and settings from a chain's [template]")
    p.add_argument("--header", metavar="JSON", help="SequenceHeader JSON (default: the paper's protocol)")
    p.add_argument("--planes", help="comma list of coronal,sagittal (with the default header)")
    p.add_argument("--small", action="store_true", help="the small 64 x 64 test protocol")
    p.add_argument("--spacing-mm", type=float, default=0.15, help="spin spacing (default %(default)s)")
    p.add_argument("--box-mm", type=float, default=25.0, help="in-plane simulation box (default %(default)s)")
    p.add_argument("--t2star-ms", type=float, default=30.0, help="background T2* (default %(default)s)")
    p.add_argument("--eps", type=float, default=1e-6, help="finufft tolerance (default %(default)s)")
    p.add_argument("--n-theta", type=int, default=None, help="table angles (default: from the header and the box)")
    p.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="cache root, tables go to DIR/templates (default $SMARTTRACK_CACHE_DIR, else the XDG cache)",
    )
    p.add_argument("--bench", action="store_true", help="measure build time, spokes() cost and accuracy instead")
    p.add_argument("--quick", action="store_true", help="with --bench: skip the accuracy measurement")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
