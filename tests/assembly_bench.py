"""Tracking accuracy of a stream whose lines arrive shuffled within each frame, against the same stream in order.

    .venv/bin/python tests/assembly_bench.py [--frames 128] [--scenario spheres-linear] [--small]

Simulates the scenario once (the paper's protocol, or the small one with ``--small``), assembles its lines in
acquisition order and shuffled within each frame (the ACQ_*_IN_REPETITION flags stay on their original
lines), runs both through the shipped chain and prints frames posed, the assembler's counters and the
accuracy of each. The tests (tests/test_pipelines_scenarios.py, tests/test_server_assembly_live.py) check the
same on short streams of the small protocol.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.chain import Pipeline, load_chain
from smarttrack.pipelines.evaluation import evaluate_poses
from smarttrack.pipelines.replay import pose_record
from smarttrack.pipelines.result import pose_frame
from smarttrack.protocol.errors import ProtocolError
from smarttrack.simulation.scenarios import SCENARIOS, make_scenario
from smarttrack.simulation.sequence import paper_header, small_header

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
CHAINS = {"dualplane-needle": "needle-dualplane", "needle-45": "needle-45"}


def shuffled_within_frames(lines, per_frame: int, seed: int = 0) -> list:
    """Each frame's lines (``per_frame`` consecutive lines: the simulator sends frames whole) in a random order."""
    rng = np.random.default_rng(seed)
    return [ln for f in range(0, len(lines), per_frame) for ln in (lines[f + i] for i in rng.permutation(per_frame))]


def run(chain, cache: Path, sc, lines, assembler=FrameAssembler) -> dict:
    """Assemble ``lines``, pose every frame through ``chain``; frames, counters and accuracy."""
    asm = assembler(sc.header)
    frames = []
    for line in lines:
        try:
            frames += asm.add(line, time.time_ns())
        except ProtocolError:
            pass  # counted by the assembler
    frames += asm.flush()
    pipe = Pipeline(chain, cache_dir=cache)
    pipe.configure(sc.header)
    poses = [pose_record(pose_frame(f, pipe.process(dataclasses.replace(f, outputs={})))) for f in frames]
    ev = evaluate_poses(sc.truth, poses)
    return {
        "frames": len(frames),
        "whole": sum(f.complete for f in frames),
        "counters": dict(asm.counters),
        "evaluation": ev,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=128, help="frames in all (planes together)")
    p.add_argument("--scenario", default="spheres-linear")
    p.add_argument("--small", action="store_true", help="the small protocol instead of the paper's")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    planes = SCENARIOS[args.scenario].planes
    header = (small_header if args.small else paper_header)("assembly-bench", planes=planes)
    t0 = time.perf_counter()
    sc = make_scenario(args.scenario, header=header, n_frames=args.frames, seed=1)
    ordered = [ln for _, ln in sc.lines()]
    print(
        f"simulated {args.scenario} ({args.frames} frames, {len(ordered)} lines) in {time.perf_counter() - t0:.0f} s",
        flush=True,
    )
    chain = load_chain(CONFIGS / f"{CHAINS.get(args.scenario, args.scenario.split('-')[0])}.toml")
    shuffled = shuffled_within_frames(ordered, sc.header.profiles_per_frame * sc.header.n_echoes, args.seed)
    with tempfile.TemporaryDirectory(prefix="smarttrack-assembly-") as tmp:
        for name, lines in (("ordered", ordered), ("shuffled", shuffled)):
            r = run(chain, Path(tmp) / "cache", sc, lines)
            ev = r["evaluation"]
            print(
                f"{name:9s} frames {r['frames']}/{args.frames} (whole {r['whole']})  counters {r['counters']}\n"
                f"          {ev.text().replace(chr(10), chr(10) + ' ' * 10)}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
