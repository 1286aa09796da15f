"""Tracking accuracy on foreign MRD files against our own stream, at the paper's protocol.

    .venv/bin/python tests/foreign_bench.py [--frames 64] [--scenario spheres-linear] [--cases vendor,golden]

Each case simulates one scenario once, replays its lines in our own conventions, writes the same lines as an
MRD file in a foreign convention (:mod:`foreign_mrd`, the ismrmrd library directly), reads that back with
``smarttrack.protocol.mrd.read_mrd`` and replays it through the same chain, then prints both accuracies. The
tests (tests/test_foreign_mrd.py) check the same on the small protocol; this prints the figures the README
quotes.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from foreign_mrd import ACCURACY_CASES, CONVENTIONS, accuracy_header, write_foreign_mrd

from smarttrack.pipelines.chain import Pipeline, load_chain
from smarttrack.pipelines.evaluation import evaluate_poses
from smarttrack.pipelines.replay import pose_record, replay_lines
from smarttrack.pipelines.result import pose_frame
from smarttrack.protocol.mrd import read_mrd
from smarttrack.simulation.scenarios import make_scenario
from smarttrack.simulation.sequence import paper_header

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "spheres.toml"


def _evaluate(chain, cache: Path, header, lines, truth):
    results = list(replay_lines(Pipeline(chain, cache_dir=cache), header, lines))
    return evaluate_poses(truth, [pose_record(pose_frame(f, r)) for f, r in results])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--scenario", default="spheres-linear")
    p.add_argument("--cases", default=",".join(ACCURACY_CASES))
    args = p.parse_args(argv)
    chain = load_chain(CONFIG)
    simulated: dict[str, tuple] = {}
    rows = []
    with tempfile.TemporaryDirectory(prefix="smarttrack-foreign-") as tmp:
        tmp_path = Path(tmp)
        for case in args.cases.split(","):
            convention, kind = ACCURACY_CASES[case]
            if kind not in simulated:
                t0 = time.perf_counter()
                header = accuracy_header(kind, paper_header(f"foreign-{kind}"), args.frames)
                sc = make_scenario(args.scenario, header=header, n_frames=args.frames, seed=1)
                simulated[kind] = (sc, list(sc.lines()))
                print(f"simulated {kind} ({args.frames} frames) in {time.perf_counter() - t0:.0f} s", flush=True)
            sc, lines = simulated[kind]
            ours = _evaluate(chain, tmp_path / "cache", sc.header, (ln for _, ln in lines), sc.truth)
            ff = write_foreign_mrd(tmp_path / f"{case}.h5", sc.header, lines, CONVENTIONS[convention])
            header, file_lines = read_mrd(ff.path)
            with file_lines:
                foreign = _evaluate(chain, tmp_path / "cache", header, file_lines, sc.truth)
            rows.append((case, kind, ours, foreign, header.tick_us))
            print(f"{case}: ours {ours.mean_mm:.3f} mm, foreign {foreign.mean_mm:.3f} mm", flush=True)
    print(f"\n{args.scenario}, paper protocol, {args.frames} frames, {CONFIG.name}\n")
    print(
        "| file convention | protocol | ours: mean mm (swaps) | foreign file: mean mm (swaps) | difference mm "
        "| tick inferred |"
    )
    print("|---|---|---|---|---|---|")
    for case, kind, ours, foreign, tick in rows:
        print(
            f"| {case} | {kind} | {ours.mean_mm:.3f} ({ours.identity_swaps}) | {foreign.mean_mm:.3f} "
            f"({foreign.identity_swaps}) | {foreign.mean_mm - ours.mean_mm:+.3f} | {tick:.1f} us |"
        )
    worst = max(abs(f.mean_mm - o.mean_mm) for _, _, o, f, _ in rows)
    swaps = sum(f.identity_swaps for _, _, _, f, _ in rows)
    return 0 if worst <= 0.02 and swaps == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
