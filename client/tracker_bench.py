"""The tracker stage against an earlier version of itself: the same frames, identical output, time per frame.

    python -m smarttrack.client.bench --only tracker [--speed-frames 48] [--tracker-baseline REV]

The frames of each scenario go through its whole shipped chain once (:func:`record_frames`); then the tracker
stage of this checkout and the one of git revision ``REV`` (its ``pipelines/`` loaded as a second package,
:func:`load_baseline`) run on copies of the same frames, frame by frame alternately (which goes first
alternates by pass), each reset at every pass. :func:`compare_outputs` says whether they produced the same
poses, motion hint and events; :func:`time_stages` gives each one's thread CPU per frame (p50 / p99) and
their ratio from the same run.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

_BASELINE_PACKAGE = "_smarttrack_tracker_baseline"

# Parameters added since the baseline (991f002) that change what the tracker does, at the values that do
# what it did, so that a comparison tells the same arithmetic faster from different behaviour.
AS_BEFORE = {"unsupported_min_score": 0.0, "resume_velocity_max_gap_s": math.inf}

# Five spheres moving, and in chaos (losses, jumps), and the needle: what the shipped chains' trackers see.
SCENARIOS = (("spheres-linear", "spheres"), ("spheres-chaos", "spheres"), ("needle-straight", "needle"))


def repo_root() -> Path:
    """The checkout this module lives in (its git work tree)."""
    return Path(__file__).resolve().parent.parent


def load_baseline(rev: str, module: str = "tracking_stages") -> Any:
    """The module ``module`` of ``pipelines/`` at git revision ``rev``, imported as a second package.

    Raises
    ------
    RuntimeError
        ``rev`` is not a revision of this checkout (or git is missing).
    """
    try:
        tar = subprocess.run(
            ["git", "-C", str(repo_root()), "archive", "--format=tar", rev, "pipelines"],
            check=True,
            capture_output=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise RuntimeError(f"cannot read pipelines/ at {rev!r}: {exc}") from exc
    for name in [m for m in sys.modules if m == _BASELINE_PACKAGE or m.startswith(_BASELINE_PACKAGE + ".")]:
        del sys.modules[name]
    root = Path(tempfile.mkdtemp(prefix="tracker-baseline-"))
    with tarfile.open(fileobj=BytesIO(tar)) as archive:
        archive.extractall(root, filter="data")
    (root / "pipelines").rename(root / _BASELINE_PACKAGE)
    sys.path.insert(0, str(root))
    try:
        return importlib.import_module(f"{_BASELINE_PACKAGE}.{module}")
    finally:
        sys.path.remove(str(root))


def record_frames(scenario: str, chain: str, n_frames: int) -> tuple:
    """The header and the frames (outputs of the whole shipped chain ``chain``) of ``scenario``."""
    from smarttrack.pipelines.chain import Pipeline, load_chain
    from smarttrack.pipelines.replay import replay_lines
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario(scenario, n_frames=n_frames, seed=0)
    pipe = Pipeline(load_chain(chain))
    return sc.header, [f for f, _ in replay_lines(pipe, sc.header, (ln for _, ln in sc.lines()))]


def tracker_stages(header: Any, chain: str, baseline: Any) -> tuple:
    """This checkout's tracker stage of ``chain`` and ``baseline``'s with the same parameters, both configured
    on one :class:`~smarttrack.pipelines.chain.Pipeline` of the chain: ``(pipeline, new, old)``."""
    from smarttrack.pipelines.chain import Pipeline, load_chain

    pipe = Pipeline(load_chain(chain))
    pipe.configure(header)
    new = next(s for s in pipe.stages if s.name == "tracker")
    cls = baseline.TrackerStage
    names = {f.name for f in dataclasses.fields(cls.Params)}
    as_before = {k: v for k, v in AS_BEFORE.items() if k not in names}
    if as_before:
        new.params = dataclasses.replace(new.params, **as_before)
        new.configure(pipe.ctx)
    old = cls(cls.Params(**{k: v for k, v in dataclasses.asdict(new.params).items() if k in names}))
    old.configure(pipe.ctx)
    return pipe, new, old


def _copy(frame: Any) -> Any:
    """``frame`` with a copy of its outputs, without what the tracker stage produced when it was recorded."""
    outputs = {k: v for k, v in frame.outputs.items() if k not in ("poses", "motion_hint_mm_s")}
    outputs["events"] = []
    return dataclasses.replace(frame, outputs=outputs)


def _outputs(stage: Any, frame: Any, ctx: Any) -> dict:
    copy = _copy(frame)
    stage.process(copy, ctx)
    return copy.outputs


def _pose_numbers(pose: Any) -> list[float]:
    return [*pose.position_mm, *pose.plane_mm, *pose.velocity_mm_s, *(pose.position_sd_mm or ()), pose.score]


def compare_outputs(frames: list, ctx: Any, new: Any, old: Any) -> dict:
    """Both stages (freshly configured) over ``frames``: the largest difference of any pose number (mm, mm/s,
    score), and the frames whose ids, states, motion hint presence or events (code and message) differ."""
    new.configure(ctx)
    old.configure(ctx)
    worst, mismatched = 0.0, []
    for frame in frames:
        a, b = _outputs(new, frame, ctx), _outputs(old, frame, ctx)
        pa, pb = a.get("poses", ()), b.get("poses", ())
        same = len(pa) == len(pb) and all((p.id, p.state) == (q.id, q.state) for p, q in zip(pa, pb, strict=False))
        ea = [(e.code, e.message) for e in a.get("events", [])]
        eb = [(e.code, e.message) for e in b.get("events", [])]
        ha, hb = a.get("motion_hint_mm_s"), b.get("motion_hint_mm_s")
        same = same and ea == eb and (ha is None) == (hb is None)
        if same:
            for p, q in zip(pa, pb, strict=True):
                worst = max(worst, float(np.max(np.abs(np.subtract(_pose_numbers(p), _pose_numbers(q))))))
            if ha is not None:
                worst = max(worst, float(np.max(np.abs(ha - hb))))
        else:
            mismatched.append(frame.frame)
    return {"frames": len(frames), "max_abs_diff": worst, "mismatched_frames": mismatched}


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def time_stages(frames: list, ctx: Any, new: Any, old: Any, passes: int = 5) -> dict:
    """Thread CPU (ms) of each stage per frame, the two alternating frame by frame on copies of the same
    frames (the initializing frame left out); who goes first alternates by pass."""
    times: dict[str, list[float]] = {"new": [], "old": []}
    for k in range(passes):
        new.configure(ctx)
        old.configure(ctx)
        order = (("new", new), ("old", old)) if k % 2 == 0 else (("old", old), ("new", new))
        for i, frame in enumerate(frames):
            for name, stage in order:
                copy = _copy(frame)
                c0 = time.thread_time_ns()
                stage.process(copy, ctx)
                if i:
                    times[name].append((time.thread_time_ns() - c0) / 1e6)
    out: dict[str, Any] = {name: {"p50": _pct(v, 50), "p99": _pct(v, 99)} for name, v in times.items()}
    out["ratio_p50"] = out["new"]["p50"] / out["old"]["p50"]
    out["calls"] = len(times["new"])
    return out


def bench_against(rev: str, n_frames: int, scenarios: tuple = SCENARIOS, passes: int = 5) -> dict:
    """:func:`compare_outputs` and :func:`time_stages` of every ``(scenario, chain)``, against revision ``rev``."""
    baseline = load_baseline(rev)
    rows = []
    for scenario, chain in scenarios:
        header, frames = record_frames(scenario, chain, n_frames)
        pipe, new, old = tracker_stages(header, chain, baseline)
        same = compare_outputs(frames, pipe.ctx, new, old)
        timing = time_stages(frames, pipe.ctx, new, old, passes)
        rows.append({"scenario": scenario, "chain": chain, "devices": pipe.ctx.n_devices, **same, **timing})
    return {"baseline": rev, "load_average": list(os.getloadavg()), "rows": rows}


def print_against(r: dict) -> None:
    print(
        f"\n== tracker stage, this checkout against {r['baseline']} (same frames, alternating; thread CPU ms "
        f"per frame; load average {r['load_average'][0]:.2f}) =="
    )
    print(
        f"{'scenario':16s} {'chain':8s} {'dev':>3s} {'frames':>6s} {'old p50':>8s} {'old p99':>8s} "
        f"{'new p50':>8s} {'new p99':>8s} {'new/old':>7s} {'max |diff|':>10s} mismatched"
    )
    for x in r["rows"]:
        print(
            f"{x['scenario']:16s} {x['chain']:8s} {x['devices']:3d} {x['frames']:6d} {x['old']['p50']:8.3f} "
            f"{x['old']['p99']:8.3f} {x['new']['p50']:8.3f} {x['new']['p99']:8.3f} {x['ratio_p50']:7.2f} "
            f"{x['max_abs_diff']:10.2e} {x['mismatched_frames'] or '-'}   (goal new p50 <= 0.3 ms)"
        )
