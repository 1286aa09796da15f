"""``smart-client simulate``: write a simulated scenario as an MRD file plus its ground truth."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def run(args: argparse.Namespace) -> int:
    from smarttrack.protocol.codec import header_to_dict
    from smarttrack.simulation.scenarios import SCENARIOS, make_scenario, write_mrd
    from smarttrack.simulation.sequence import small_header

    if args.scenario not in SCENARIOS:
        print(f"simulate: unknown scenario {args.scenario!r}; known: {', '.join(sorted(SCENARIOS))}", file=sys.stderr)
        return 2
    planes = SCENARIOS[args.scenario].planes
    header = small_header(f"sim-{args.scenario}-{args.seed}-small", planes=planes) if args.small else None
    try:
        sc = make_scenario(args.scenario, n_frames=args.frames, seed=args.seed, header=header, snr=args.snr)
    except ValueError as exc:
        print(f"simulate: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = out / args.scenario
    t0 = time.perf_counter()
    n = write_mrd(sc, stem.with_suffix(".h5"), truth_path=stem.with_suffix(".truth.jsonl"))
    wall = time.perf_counter() - t0
    stem.with_suffix(".header.json").write_text(json.dumps(header_to_dict(sc.header), indent=1))
    print(
        f"{args.scenario}: {n} lines, {sc.n_frames} frames, {sc.duration_s:.1f} s of scan in {wall:.1f} s "
        f"({sc.duration_s / wall:.1f}x real time, {sc.simulator.state_seconds:.1f} s of it device "
        f"neighbourhoods) -> {stem.with_suffix('.h5')}, {stem.with_suffix('.truth.jsonl')}"
    )
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="simulate a scenario to an MRD file and a ground-truth file", description=__doc__
    )
    p.add_argument("--scenario", required=True, help="scenario name (smarttrack.simulation.scenarios)")
    p.add_argument("--frames", type=int, default=None, help="undersampled frames in all planes (default per scenario)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--snr", type=float, default=None, help="fully sampled echo-1 image SNR (default 40)")
    p.add_argument("--small", action="store_true", help="the small 64 x 64 test protocol")
    p.add_argument("--out", required=True, metavar="DIR")
    p.set_defaults(func=run)
