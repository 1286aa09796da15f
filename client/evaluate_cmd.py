"""``smart-client evaluate``: tracking accuracy of a replay against ground truth, and paper-style figures.

    smart-client evaluate --truth DIR/truth.jsonl --poses DIR/poses.jsonl [--json] [--loss-mm 2]
    smart-client evaluate --truth T --poses P --figures OUT [--images DIR/anatomical.npz]

Prints mean / p95 / max position error (mm), identity swaps, frames lost and the longest re-acquisition;
``--figures`` writes (like the paper's Figures 5-6) anatomical frames with the tracked positions, the tracked
feet-head position over time with the truth, and the error over time.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .plotting import pyplot


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="accuracy of tracked poses against ground truth",
        description="Tracking accuracy of replayed poses against ground truth.",
    )
    p.add_argument("--truth", required=True, metavar="JSONL", help="ground truth (GroundTruth JSON lines)")
    p.add_argument("--poses", required=True, metavar="JSONL", help="poses.jsonl written by `smart-client replay`")
    p.add_argument(
        "--space",
        choices=("auto", "plane", "scanner"),
        default="auto",
        help="compare in-plane (u, v) or 3D scanner positions (default: scanner for dual-plane)",
    )
    p.add_argument("--loss-mm", type=float, default=2.0, help="error counted as lost (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--figures", metavar="DIR", help="write PNG figures to DIR")
    p.add_argument("--images", metavar="NPZ", help="anatomical.npz of the replay, for the overlay figure")
    p.add_argument("--title", default="", help="title prefix of the figures")
    p.set_defaults(func=run)


def _read_poses(path: str) -> list[dict]:
    out = []
    with open(path) as fh:
        for n, line in enumerate(fh, 1):
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{path} line {n}: not JSON ({exc})") from None
    return out


def run(args: argparse.Namespace) -> int:
    from smarttrack.pipelines.evaluation import align_poses, evaluate_tracks
    from smarttrack.simulation.scenarios import GroundTruth

    try:
        truth = GroundTruth.load(args.truth)
        poses = _read_poses(args.poses)
        aligned = align_poses(truth, poses, args.space)
    except (OSError, ValueError, KeyError) as exc:
        print(f"evaluate: {exc}", file=sys.stderr)
        return 2
    ev = evaluate_tracks(aligned.truth, aligned.estimate, aligned.states, aligned.times_s, args.loss_mm)
    if args.json:
        print(json.dumps({**ev.as_dict(), "space": aligned.space}))
    else:
        print(f"({aligned.space} coordinates) " + ev.text())
    if args.figures:
        written = write_figures(aligned, Path(args.figures), args.images, args.title)
        if not args.json:
            for p in written:
                print(f"wrote {p}")
    return 0


def write_figures(aligned, out: Path, images_npz: str | None, title: str = "") -> list[Path]:
    """The paper-style figures of one replay; returns the files written."""
    plt = pyplot()

    from smarttrack.pipelines.evaluation import evaluate_tracks, track_identity

    out.mkdir(parents=True, exist_ok=True)
    written = []
    prefix = (title + ": ") if title else ""
    # Identity as the evaluation fixes it, so colours and errors follow one device each.
    truth = aligned.truth[:, track_identity(aligned.truth[0], aligned.estimate[0])]
    err = np.linalg.norm(aligned.estimate - truth, axis=-1)
    t = aligned.times_s
    # Feet-head is along B0 (scanner z): the in-plane v axis of a coronal plane, or z in scanner space.
    fh = 2 if aligned.space == "scanner" else 1

    fig, ax = plt.subplots(figsize=(8, 3.2))
    for d in range(truth.shape[1]):
        (line,) = ax.plot(t, aligned.estimate[:, d, fh], lw=1.2, label="tracked" if d == 0 else None)
        ax.plot(t, truth[:, d, fh], "--", color=line.get_color(), lw=0.8, alpha=0.7, label="truth" if d == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("feet-head position (mm)")
    ax.set_title(prefix + "tracked feet-head position vs truth")
    ax.legend(loc="best", fontsize=8)
    written.append(_save(fig, out / "position_fh.png"))

    ev = evaluate_tracks(aligned.truth, aligned.estimate, aligned.states, aligned.times_s)
    fig, ax = plt.subplots(figsize=(8, 2.6))
    ax.plot(t, err.mean(axis=1), lw=1.0, label="mean over devices")
    ax.axhline(ev.mean_mm, color="r", lw=1.0, label=f"mean {ev.mean_mm:.2f} mm")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error (mm)")
    ax.set_title(prefix + "position error vs truth")
    ax.legend(loc="upper right", fontsize=8)
    written.append(_save(fig, out / "error.png"))

    if images_npz:
        z = np.load(images_npz)
        data, frames, planes = z["data"], z["frame"], z["plane"]
        keyed = {(int(p), int(f)): i for i, (p, f) in enumerate(zip(planes, frames, strict=True))}
        picks = [
            i
            for i in np.linspace(0, len(aligned.frames) - 1, 5).astype(int)
            if (int(aligned.planes[i]), int(aligned.frames[i])) in keyed
        ]
        if picks and aligned.space == "plane":
            fig, axes = plt.subplots(1, len(picks), figsize=(3 * len(picks), 3.2))
            axes = np.atleast_1d(axes)
            for ax, i in zip(axes, picks, strict=True):
                img = data[keyed[(int(aligned.planes[i]), int(aligned.frames[i]))]]
                ny, nx = img.shape
                px = z["pixel_mm"] if "pixel_mm" in z else None
                du, dv = (float(px[0]), float(px[1])) if px is not None else (1.2, 1.2)
                extent = (-nx // 2 * du, (nx - nx // 2) * du, (ny - ny // 2) * dv, -ny // 2 * dv)
                ax.imshow(img, cmap="gray", extent=extent)
                ax.plot(aligned.estimate[i, :, 0], aligned.estimate[i, :, 1], "r.", ms=6)
                ax.set_title(f"t = {aligned.times_s[i]:.1f} s", fontsize=9)
                ax.set_xticks([])
                ax.set_yticks([])
            fig.suptitle(prefix + "anatomical sliding window with tracked positions", fontsize=10)
            written.append(_save(fig, out / "anatomical_overlay.png"))
    return written


def _save(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
