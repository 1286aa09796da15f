"""Tracking with frames cut short: how few profiles a frame may have before it misleads the tracker.

    .venv/bin/python tests/sparse_frames_bench.py [--small] [--frames 40]

Simulates spheres-linear, keeps only the first ``k`` profiles of every third frame after the second, and runs
the stream through the shipped chain for each ``k``: frames whose tracker stage failed, ``tracking`` reports
> 2 mm off, their p99 error, silent swaps, identity resets and divergences. The server's default minimum
(``SessionSettings.min_frame_profiles_fraction``) comes from it; tests/test_server_session.py checks the
rule itself.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.chain import Pipeline, load_chain
from smarttrack.pipelines.evaluation import evaluate_integrity
from smarttrack.pipelines.replay import pose_record
from smarttrack.pipelines.result import pose_frame
from smarttrack.simulation.scenarios import SCENARIOS, make_scenario
from smarttrack.simulation.sequence import paper_header, small_header

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def cut(lines: list, keep: int, every: int = 3) -> list:
    """``lines`` with every ``every``-th frame after the second reduced to its first ``keep`` profiles."""
    kept: dict[int, list[int]] = {}
    out = []
    for line in lines:
        rep = line.idx.repetition
        if rep > 2 and rep % every == 0:
            profiles = kept.setdefault(rep, [])
            p = line.idx.kspace_encode_step_1
            if p not in profiles:
                if len(profiles) >= keep:
                    continue
                profiles.append(p)
        out.append(line)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="the small protocol instead of the paper's")
    ap.add_argument("--frames", type=int, default=40)
    args = ap.parse_args()
    make_header = small_header if args.small else paper_header
    sc = make_scenario(
        "spheres-linear",
        n_frames=args.frames,
        seed=1,
        header=make_header("sparse-bench", planes=SCENARIOS["spheres-linear"].planes),
    )
    header = sc.header
    per = header.profiles_per_frame
    lines = [line for _, line in sc.lines()]
    chain = load_chain(str(CONFIGS / "spheres.toml"))
    print(f"{per} profiles per frame", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for keep in sorted({1, 2, 3, 4, per // 3, per // 2, per} - {0}):
            asm = FrameAssembler(header)
            frames = []
            for line in cut(lines, keep):
                frames += asm.add(line, time.time_ns())
            frames += asm.flush()
            pipe = Pipeline(chain, cache_dir=Path(tmp))
            pipe.configure(header)
            records, codes = [], []
            for f in frames:
                r = pipe.process(f)
                records.append(pose_record(pose_frame(f, r)))
                codes += [e.code for e in r.events]
            ig = evaluate_integrity(sc.truth, records, codes)
            print(
                f"keep {keep}/{per} of every third frame: stage_failed {codes.count('stage_failed')}  "
                f"tracking > 2 mm {ig.tracking_off}  p99 {ig.tracking_p99_mm:.3f} mm  max {ig.tracking_max_mm:.3f} mm"
                f"  silent swaps {ig.silent_swaps}  resets {ig.identity_resets}  diverged {ig.diverged}",
                flush=True,
            )


if __name__ == "__main__":
    main()
