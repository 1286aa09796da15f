"""``smart-client record``: save what the server publishes and render a tracking video.

    smart-client record --out DIR [--scanner ID] [--duration-s S]

Writes ``DIR/poses.jsonl`` (every PoseFrame as its protocol map plus ``received_ns``), ``DIR/images.npz``
(anatomical images: ``data`` (n, ny, nx) float32, ``plane``, ``frame``, ``pixel_spacing_mm``) and
``DIR/tracking.mp4``, or ``DIR/tracking.gif`` when ffmpeg is not installed (the command says which).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from smarttrack.protocol import keys
from smarttrack.protocol.codec import to_dict
from smarttrack.protocol.messages import Image, PoseFrame
from smarttrack.transport.signals import stop_on_signals
from smarttrack.transport.zenoh_config import add_zenoh_arguments

from .connect import open_client_session
from .outputs import OutputCollector, Received


class Recording:
    """What a recording collected, split by kind (keeps only the last ``max_images`` images)."""

    def __init__(self, max_images: int = 3000):
        self.poses: list[Received] = []
        self.images: list[Image] = []
        self.max_images = max_images
        self.n_images = 0

    def add(self, items: Sequence[Received]) -> None:
        for r in items:
            if isinstance(r.message, PoseFrame):
                self.poses.append(r)
            elif isinstance(r.message, Image) and r.message.kind == "anatomical":
                self.images.append(r.message)
                self.n_images += 1
                if len(self.images) > self.max_images:
                    del self.images[: len(self.images) - self.max_images]


def save_recording(rec: Recording, out: Path, fps: float = 10.0, video: bool = True) -> dict[str, Path]:
    """Write poses.jsonl, images.npz and the video into ``out``; return the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    poses_path = out / "poses.jsonl"
    with poses_path.open("w") as f:
        for r in rec.poses:
            d = to_dict(r.message)
            d.update(scanner=r.scanner, received_ns=r.received_ns)
            f.write(json.dumps(d) + "\n")
    written["poses"] = poses_path
    if rec.images:
        shapes = {im.data.shape for im in rec.images}
        images_path = out / "images.npz"
        if len(shapes) == 1:
            np.savez_compressed(
                images_path,
                data=np.stack([im.data for im in rec.images]),
                plane=np.asarray([im.plane for im in rec.images]),
                frame=np.asarray([im.frame for im in rec.images]),
                pixel_spacing_mm=np.asarray(rec.images[0].pixel_spacing_mm),
            )
            written["images"] = images_path
        if video:
            from .video import render_tracking_video

            written["video"] = render_tracking_video(
                rec.images, [r.message for r in rec.poses], out / "tracking", fps=fps
            )
    return written


def run(args: argparse.Namespace) -> int:
    stop = stop_on_signals()
    session = open_client_session(args, "record")
    if session is None:
        return 1
    rec = Recording(max_images=args.max_images)
    with session:
        collector = OutputCollector(session, args.prefix, args.scanner, topics=("poses", "images"))
        print(f"recording {args.prefix}/{args.scanner} into {args.out} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        try:
            while not stop.wait(0.5) and (t_end is None or time.monotonic() < t_end):
                rec.add(collector.take())
        finally:
            collector.close()
        rec.add(collector.take())
    written = save_recording(rec, Path(args.out), fps=args.fps)
    print(f"recorded {len(rec.poses)} pose frames and {rec.n_images} anatomical images")
    for what, path in written.items():
        print(f"  {what}: {path}")
    if "video" in written and written["video"].suffix == ".gif":
        print("  (ffmpeg not found: wrote an animated GIF instead of an MP4)")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "record", help="save images and poses, render a tracking video", description=__doc__.splitlines()[0]
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--prefix", default=keys.DEFAULT_PREFIX, help="key prefix (default: %(default)s)")
    p.add_argument("--scanner", default="*", help="scanner id, or '*' for all (default: %(default)s)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--fps", type=float, default=10.0, help="video frame rate (default: %(default)s)")
    p.add_argument("--max-images", type=int, default=3000, help="keep at most the last N images")
    add_zenoh_arguments(p, "client")
    p.set_defaults(func=run)
