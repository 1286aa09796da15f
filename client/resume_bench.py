"""``python -m smarttrack.client.bench --only resume``: the tracker resumed from a checkpoint after a gap, as
after a server restart, against the truth.

One stream runs through the spheres chain with a state directory, and the checkpoint after each frame ``c``
of a range (by default every other frame of 60-102 of spheres-linear, 144 frames) is kept. For
every ``c`` and gap ``g`` (frames), a fresh pipeline of each variant resumes that checkpoint at frame
``c + g`` and tracks ``follow`` frames. What navigation would have been told over the
frames before and after (:func:`~smarttrack.pipelines.evaluation.evaluate_integrity`): ``tracking`` reports
more than 2 mm from every true device, silent identity swaps, and the ``identity_reset`` events the resume
needed (one is the least a gap that takes in the neighbours allows: identity argued once, then kept).

The variants switch off what guards a resume: ``resume_velocity_max_gap_s`` (the checkpoint's velocities
forgotten over a longer gap) and ``unsupported_min_score`` (a coasting or resumed track takes no weak peak).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

VARIANTS: dict[str, dict[str, dict[str, float]]] = {
    "shipped": {},
    "velocities kept": {"tracker": {"resume_velocity_max_gap_s": 1e9}},
    "any gated candidate": {"tracker": {"unsupported_min_score": 0.0}},
    "neither (before)": {"tracker": {"resume_velocity_max_gap_s": 1e9, "unsupported_min_score": 0.0}},
}


def bench_resume(
    scenario: str = "spheres-linear",
    n_frames: int = 144,
    checkpoints: range = range(60, 104, 2),
    gaps: tuple[int, ...] = (9, 17, 25),
    follow: int = 16,
    variants: dict[str, dict[str, dict[str, float]]] | None = None,
    cache_dir: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Per variant and gap: resumes, ``tracking`` reports after them, those off by more than 2 mm and the
    largest error (mm), silent swaps, identity resets per resume (mean, max) and the checkpoints ``c`` whose
    resume was off or swapped.

    ``checkpoints``: the frames whose checkpoint is resumed (each needs ``c + max(gaps) + follow`` frames);
    ``gaps``: frames between the checkpoint and the first resumed frame (17 at 10 frames/s: the chaos soak's
    1.7 s kill -> first pose); ``cache_dir``: the templates' (None: the default cache).
    """
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.checkpoints import WRITER, checkpoint_path
    from smarttrack.pipelines.evaluation import evaluate_integrity
    from smarttrack.pipelines.replay import pose_record
    from smarttrack.pipelines.result import pose_frame
    from smarttrack.simulation.scenarios import make_scenario

    from .bench import _chain, _frames, _fresh

    sc = make_scenario(scenario, n_frames=n_frames, seed=0)
    frames = _frames(sc.header, [line for _, line in sc.lines()])
    last = max(checkpoints) + max(gaps) + follow
    if last > len(frames):
        raise ValueError(f"checkpoint {max(checkpoints)} + gap {max(gaps)} + {follow} frames: {len(frames)} frames")
    uid = sc.header.measurement_uid
    with tempfile.TemporaryDirectory(prefix="resume-bench-") as tmp:
        first_dir, second_dir = Path(tmp) / "first", Path(tmp) / "second"
        first = Pipeline(_chain("spheres"), cache_dir=cache_dir, state_dir=first_dir)
        first.configure(sc.header)
        templates = first.ctx.templates if first.ctx is not None else None
        before: list[dict] = []
        saved: dict[int, dict] = {}
        for i, f in enumerate(frames[: max(checkpoints) + 1]):
            before.append(pose_record(pose_frame(f, first.process(_fresh(f)))))
            if i in checkpoints:
                path = checkpoint_path(first_dir, uid)
                WRITER.flush(path)
                saved[i] = json.loads(path.read_text())
        rows = []
        for label, overrides in (variants or VARIANTS).items():
            second = Pipeline(_chain("spheres", **overrides), templates=templates, state_dir=second_dir)
            path = checkpoint_path(second_dir, uid)
            for gap in gaps:
                tracking = off = swaps = 0
                err_max = 0.0
                resets: list[int] = []
                bad: list[int] = []
                for c in checkpoints:
                    WRITER.flush(path)  # the previous resume's last checkpoint is written before this one
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_text(json.dumps({**saved[c], "wall_ns": time.time_ns()}))
                    second.configure(sc.header)
                    after, codes = [], []
                    for f in frames[c + gap : c + gap + follow]:
                        res = second.process(_fresh(f))
                        after.append(pose_record(pose_frame(f, res)))
                        codes += [e.code for e in res.events]
                    if "tracking_resumed" not in codes:
                        raise RuntimeError(f"checkpoint of frame {c} not resumed: {codes[:4]}")
                    # Swaps across the gap need the ids before it; the reports are the resumed frames'.
                    ig = evaluate_integrity(sc.truth, before[: c + 1] + after, codes)
                    now = evaluate_integrity(sc.truth, after)
                    tracking += now.tracking_reports
                    off += now.tracking_off
                    swaps += ig.silent_swaps
                    err_max = max(err_max, now.tracking_max_mm)
                    resets.append(ig.identity_resets)
                    if now.tracking_off or ig.silent_swaps:
                        bad.append(c)
                WRITER.flush(path)
                rows.append(
                    {
                        "variant": label,
                        "gap_frames": gap,
                        "resumes": len(checkpoints),
                        "tracking_reports": tracking,
                        "tracking_off": off,
                        "tracking_max_mm": err_max,
                        "silent_swaps": swaps,
                        "resets_mean": sum(resets) / len(resets),
                        "resets_max": max(resets),
                        "bad_checkpoints": bad,
                    }
                )
    return rows


def print_resume(rows: list[dict[str, Any]]) -> None:
    print("\n== resume from a checkpoint after a gap (spheres chain; every checkpoint of a range) ==")
    print(
        f"{'variant':20s} {'gap':>3s} {'resumes':>7s} {'tracking':>8s} {'off>2mm':>7s} {'max mm':>7s} "
        f"{'silent':>6s} {'resets/resume':>13s}  off or swapped at"
    )
    for r in rows:
        bad = ",".join(str(c) for c in r["bad_checkpoints"]) or "-"
        print(
            f"{r['variant']:20s} {r['gap_frames']:3d} {r['resumes']:7d} {r['tracking_reports']:8d} "
            f"{r['tracking_off']:7d} {r['tracking_max_mm']:7.2f} {r['silent_swaps']:6d} "
            f"{r['resets_mean']:6.2f} / {r['resets_max']:<4d}  {bad}"
        )
    print("(gap in frames of 0.1 s; tracking = reports after the resume; resets: identity_reset events per resume)")
