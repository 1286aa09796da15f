"""``smart-client replay``: run a recorded (or simulated) stream through a pipeline in-process, no network.

    smart-client replay --mrd FILE.h5 --config configs/spheres.toml --out DIR [--images anatomical,pc]
    smart-client replay --scenario spheres-linear --frames 64 --config configs/spheres.toml --out DIR
                        [--cache-dir DIR]

Templates (and density weights) come from the cache directory a server uses (``--cache-dir``, default the
XDG cache), so a replay and a live server share what either built.

Writes ``DIR/poses.jsonl`` (one PoseFrame per frame, the message's field names), ``DIR/events.jsonl``,
``DIR/stage_ms.jsonl`` (per-frame stage timings), ``DIR/truth.jsonl`` when the source carries ground truth,
and with ``--images`` one ``DIR/<kind>.npz`` per image kind (``data``: (n, ny, nx) float32, ``frame``,
``plane``, ``time_s``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        help="run a recorded stream through a pipeline offline",
        description="Run a recorded or simulated stream through a pipeline in-process.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mrd", metavar="FILE", help="MRD (ISMRMRD HDF5) recording")
    src.add_argument("--scenario", metavar="NAME", help="simulated scenario instead of a file")
    p.add_argument("--config", required=True, metavar="TOML", help="pipeline chain (configs/*.toml)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--frames", type=int, default=None, help="only the first N frames of each plane")
    p.add_argument("--seed", type=int, default=0, help="scenario random seed (default: %(default)s)")
    p.add_argument(
        "--images",
        default="",
        metavar="KINDS",
        help="comma-separated image kinds to save: anatomical, pc (default: none)",
    )
    p.add_argument("--progress", action="store_true", help="show a progress bar")
    p.add_argument(
        "--cache-dir",
        default=None,
        metavar="DIR",
        help="cache directory (default: $SMARTTRACK_CACHE_DIR, else $XDG_CACHE_HOME/smarttrack, "
        "else ~/.cache/smarttrack)",
    )
    p.set_defaults(func=run)


def _save_truth(truth: object, path: Path) -> bool:
    """Write the source's ground truth as JSON lines: a scenario GroundTruth or the text an MRD file stored."""
    if truth is None:
        return False
    if isinstance(truth, str):
        path.write_text(truth)
    else:
        truth.save(path)
    return True


def run(args: argparse.Namespace) -> int:
    from smarttrack.pipelines.cache import default_cache_dir
    from smarttrack.pipelines.chain import ChainConfigError, ConfigureError, Pipeline, load_chain
    from smarttrack.pipelines.replay import pose_record, replay_lines
    from smarttrack.pipelines.result import pose_frame

    from .streamer import limit_frames, mrd_source, scenario_source

    kinds = {k.strip() for k in args.images.split(",") if k.strip()}
    unknown = kinds - {"anatomical", "pc"}
    if unknown:
        print(f"replay: unknown image kinds {sorted(unknown)} (anatomical, pc)", file=sys.stderr)
        return 2
    try:
        chain = load_chain(args.config)
    except ChainConfigError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    t_read = time.perf_counter()
    try:
        source = scenario_source(args.scenario, seed=args.seed) if args.scenario else mrd_source(args.mrd)
        if args.frames is not None:
            source = limit_frames(source, args.frames)
    except (OSError, ValueError) as exc:
        print(f"replay: cannot read the source: {exc}", file=sys.stderr)
        return 2
    read_s = time.perf_counter() - t_read  # the MRD file read and validated (or the scenario simulated)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _save_truth(source.truth, out / "truth.jsonl")
    from .watch_cmd import format_event

    for e in source.events:  # what reading the source inferred or tolerated (a tick, skipped scans, ...)
        print(format_event(source.name, e))

    pipeline = Pipeline(chain, cache_dir=args.cache_dir if args.cache_dir is not None else default_cache_dir())
    images: dict[str, dict[str, list]] = {k: {"data": [], "frame": [], "plane": [], "time_s": []} for k in kinds}
    lines = (line for _, line in source.lines)
    n_frames, t0 = 0, time.perf_counter()
    bar = None
    if args.progress:
        from smarttrack.forward.progress import progress_bar

        bar = progress_bar(len(source.lines), unit="line")
    try:
        with (
            open(out / "poses.jsonl", "w") as poses,
            open(out / "events.jsonl", "w") as events,
            open(out / "stage_ms.jsonl", "w") as timings,
        ):
            for e in source.events:
                events.write(json.dumps(dataclasses.asdict(e)) + "\n")
            for frame, result in replay_lines(pipeline, source.header, lines):
                n_frames += 1
                poses.write(json.dumps(pose_record(pose_frame(frame, result))) + "\n")
                timings.write(
                    json.dumps(
                        {
                            "frame": result.frame,
                            "plane": result.plane,
                            "processing_ms": result.processing_ms,
                            **result.stage_ms,
                        }
                    )
                    + "\n"
                )
                for e in result.events:
                    events.write(json.dumps(dataclasses.asdict(e)) + "\n")
                for img in result.images:
                    if img.kind in images:
                        rec = images[img.kind]
                        rec["data"].append(img.data)
                        rec["frame"].append(img.frame)
                        rec["plane"].append(img.plane)
                        rec["time_s"].append(result.time_s)
                if bar is not None:
                    bar.update(frame.lines_received)
    except ConfigureError as exc:
        print(f"replay: the pipeline cannot serve this stream: {exc}", file=sys.stderr)
        return 1
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    for kind, rec in images.items():
        if rec["data"]:
            np.savez_compressed(
                out / f"{kind}.npz",
                data=np.stack(rec["data"]),
                frame=np.array(rec["frame"]),
                pixel_mm=np.array(source.header.pixel_mm),
                plane=np.array(rec["plane"]),
                time_s=np.array(rec["time_s"]),
            )
    print(
        f"replayed {n_frames} frames of {source.name} in {elapsed:.2f} s "
        f"({n_frames / max(elapsed, 1e-9):.0f} frames/s, configure included; reading the source took "
        f"{read_s:.2f} s more: {n_frames / max(elapsed + read_s, 1e-9):.0f} frames/s with it) -> {out}"
    )
    return 0
