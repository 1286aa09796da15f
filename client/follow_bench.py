"""Automatic slice tracking, closed loop and offline: the simulated scanner honours the chain's plane requests.

The scenario's simulator, the frame assembler, the chain (with its ``plane_follow`` stage) and the requests'
way back run in one process, without Zenoh: each frame's plane requests go to
:meth:`~smarttrack.simulation.stream.StreamSimulator.request_plane` as soon as the frame is processed, and
the simulator applies them ``latency_frames`` frames after the next one starts, as a scanner would. Without
``follow`` the same chain runs and its requests are dropped: the planes stay where they were prescribed.

    python -m smarttrack.client.follow_bench [--small] [--frames N] [--latency-frames 2] [--figure PNG]

prints, for both runs, the tip's 3D RMS error, the frames in which the device was not tracking, and the
largest distance of the true tip from each slab's centre (measured in the frames of that plane, in the plane
that frame was acquired in); ``--figure`` draws the through-plane tip position with the planes' positions and
the error over time (client/plotting.py, the ``plots`` extra).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.chain import Pipeline, load_chain
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import DeviceState

__all__ = ["LoopFrame", "LoopRun", "closed_loop", "main"]

DEFAULT_CHAIN = "needle-insertion"
DEFAULT_SCENARIO = "needle-insertion"
SLAB_MM = 15.0  # the paper's slice thickness, for a figure drawn from a --json file


@dataclass(frozen=True)
class LoopFrame:
    """One processed frame of a closed-loop run (scanner mm, seconds on the scanner's clock)."""

    plane: int
    frame: int
    time_s: float
    true_mm: tuple[float, float, float]  # the device origin (the needle tip) at the frame's mid-time
    tracked_mm: tuple[float, float, float] | None  # the tracker's position; None: no pose
    state: str  # the device's state, "absent" without a pose
    slab_offset_mm: float  # the true tip's signed distance from the centre of the slab this frame acquired
    plane_positions_mm: tuple[tuple[float, float, float], ...]  # every plane's centre as of this frame
    n_requests: int  # plane requests this frame's result carried

    @property
    def error_mm(self) -> float | None:
        if self.tracked_mm is None:
            return None
        return float(np.linalg.norm(np.subtract(self.tracked_mm, self.true_mm)))


@dataclass
class LoopRun:
    """A closed-loop (or open-loop) run and what it measured."""

    follow: bool
    latency_frames: int
    frames: list[LoopFrame] = field(default_factory=list)
    requests_applied: int = 0
    requests_refused: int = 0
    lines_rejected: int = 0
    wall_s: float = 0.0

    def summary(self) -> dict:
        """RMS error (all posed frames and tracking ones), frames not tracking, largest slab offsets."""
        err = np.array([f.error_mm for f in self.frames if f.error_mm is not None])
        tracking = np.array([f.error_mm for f in self.frames if f.state == DeviceState.TRACKING])
        started = next((i for i, f in enumerate(self.frames) if f.state != "absent"), len(self.frames))
        after = self.frames[started:]
        lost = [f for f in after if f.state in (DeviceState.LOST, "absent")]
        planes = sorted({f.plane for f in self.frames})
        return {
            "follow": self.follow,
            "latency_frames": self.latency_frames,
            "n_frames": len(self.frames),
            "rms_mm": float(np.sqrt(np.mean(err**2))) if err.size else float("nan"),
            "rms_tracking_mm": float(np.sqrt(np.mean(tracking**2))) if tracking.size else float("nan"),
            "max_error_mm": float(err.max()) if err.size else float("nan"),
            "frames_lost": len(lost),
            "frames_coasting": sum(f.state == DeviceState.COASTING for f in after),
            "first_lost_s": lost[0].time_s if lost else None,
            "max_slab_offset_mm": {
                str(p): float(max(abs(f.slab_offset_mm) for f in self.frames if f.plane == p)) for p in planes
            },
            "requests_applied": self.requests_applied,
            "requests_refused": self.requests_refused,
            "lines_rejected": self.lines_rejected,
            "wall_s": round(self.wall_s, 1),
        }


def closed_loop(scenario, pipeline: Pipeline, *, follow: bool, latency_frames: int = 1, device: int = 0) -> LoopRun:
    """Stream ``scenario`` through ``pipeline``; with ``follow`` the simulator applies its plane requests.

    Parameters
    ----------
    scenario : smarttrack.simulation.scenarios.Scenario
        A fresh scenario (its simulator is consumed; its truth records the plane of every frame).
    pipeline : Pipeline
        Not configured yet; configured here for the scenario's header.
    follow : bool
        Hand each result's plane requests to the simulator (else drop them).
    latency_frames : int
        Frames between the next frame and the one a request applies from (the scanner's reaction).
    device : int
        The truth's device compared with the (single) tracked one.
    """
    sim = scenario.simulator
    header = scenario.header
    pipeline.configure(header)
    assembler = FrameAssembler(header)
    run = LoopRun(follow=follow, latency_frames=latency_frames)
    t0 = time.perf_counter()
    g_of = {sim.frame_of(g): g for g in range(sim.n_frames)}
    for _, line in scenario.lines():
        try:
            frames = assembler.add(line, time.time_ns())
        except ProtocolError:
            run.lines_rejected += 1
            continue
        for frame in frames:
            result = pipeline.process(frame)
            if follow:
                for q in result.plane_requests:
                    sim.request_plane(q.plane, q.geometry, latency_frames)
            g = g_of[(frame.plane, frame.frame)]
            run.frames.append(_record(scenario, frame, result, g, device))
    for frame in assembler.flush():
        result = pipeline.process(frame)
        run.frames.append(_record(scenario, frame, result, g_of[(frame.plane, frame.frame)], device))
    run.requests_applied, run.requests_refused = sim.n_requests_applied, sim.n_requests_refused
    run.wall_s = time.perf_counter() - t0
    return run


def _record(scenario, frame, result, g: int, device: int) -> LoopFrame:
    sim = scenario.simulator
    true = scenario.truth.position_at(frame.time_s)[device]
    poses = result.poses
    pose = poses[0] if len(poses) == 1 else None
    positions = []
    for p in range(sim.n_planes):
        # The newest frame of plane p up to this one says where that plane is.
        h = max((k for k in range(g + 1) if sim.frame_of(k)[0] == p), default=None)
        geom = scenario.header.planes[p] if h is None else sim.geometry_of(h)
        positions.append(tuple(float(v) for v in geom.position_mm))
    return LoopFrame(
        plane=frame.plane,
        frame=frame.frame,
        time_s=float(frame.time_s),
        true_mm=tuple(float(v) for v in true),
        tracked_mm=None if pose is None else tuple(float(v) for v in pose.position_mm),
        state="absent" if pose is None else pose.state,
        slab_offset_mm=float(frame.geometry.slice_offset_mm(true)),
        plane_positions_mm=tuple(positions),
        n_requests=len(result.plane_requests),
    )


def load_runs(path: str | Path) -> list[LoopRun]:
    """The runs of a ``--json`` file."""
    runs = []
    for r in json.loads(Path(path).read_text()):
        s = r["summary"]
        frames = [
            LoopFrame(**{**f, "plane_positions_mm": tuple(tuple(p) for p in f["plane_positions_mm"])})
            for f in r["frames"]
        ]
        runs.append(
            LoopRun(
                s["follow"],
                s["latency_frames"],
                frames,
                s["requests_applied"],
                s["requests_refused"],
                s["lines_rejected"],
                s["wall_s"],
            )
        )
    return runs


def figure(runs: list[LoopRun], path: str | Path, slab_mm: float) -> Path:
    """Through-plane tip position with the planes' positions (one panel per run), and the error over time."""
    from .plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(len(runs) + 1, 1, figsize=(8, 3 * (len(runs) + 1)), sharex=True)
    colours = ("tab:blue", "tab:orange")
    for ax, run in zip(axes, runs, strict=False):
        t = np.array([f.time_s for f in run.frames])
        true = np.array([f.true_mm for f in run.frames])
        planes = np.array([f.plane_positions_mm for f in run.frames])  # (F, n_planes, 3)
        for p, (axis, name) in enumerate(((1, "coronal (y)"), (0, "sagittal (x)"))[: planes.shape[1]]):
            c = colours[p]
            ax.plot(t, true[:, axis], color=c, lw=1.2, label=f"tip {name}")
            centre = planes[:, p, axis]
            ax.plot(t, centre, color=c, lw=0.8, ls="--", label=f"{name.split()[0]} slab centre")
            ax.fill_between(t, centre - slab_mm / 2, centre + slab_mm / 2, color=c, alpha=0.12)
        ax.set_ylabel("through-plane mm")
        ax.set_title(("with" if run.follow else "without") + " plane following", fontsize=10)
        ax.legend(fontsize=7, loc="upper left", ncol=2)
        depth = ax.twinx()  # the insertion itself: the tip feet-head, breathing on top, in the planes
        depth.plot(t, true[:, 2], color="0.5", lw=0.6)
        depth.set_ylabel("tip feet-head z mm (grey)", fontsize=8, color="0.4")
    ax = axes[-1]
    for run in runs:
        t = np.array([f.time_s for f in run.frames])
        err = np.array([np.nan if f.error_mm is None else f.error_mm for f in run.frames])
        label = "with following" if run.follow else "without following"
        ax.semilogy(t, err, lw=0.8, label=label)
        lost = np.array([f.state in (DeviceState.LOST, "absent") for f in run.frames])
        if lost.any():
            ax.plot(t[lost], np.full(lost.sum(), np.nanmax(err)), "|", ms=6, label=f"{label}: lost")
    ax.set_xlabel("acquisition time s")
    ax.set_ylabel("tip 3D error mm")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    from smarttrack.simulation.scenarios import SCENARIOS, make_scenario
    from smarttrack.simulation.sequence import small_header

    p = argparse.ArgumentParser(prog="python -m smarttrack.client.follow_bench", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=DEFAULT_SCENARIO)
    p.add_argument("--config", default=DEFAULT_CHAIN, help="chain with a plane_follow stage (default: %(default)s)")
    p.add_argument("--frames", type=int, default=None, help="frames in all, planes interleaved (default: scenario's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--small", action="store_true", help="the small 64 x 64 protocol")
    p.add_argument("--latency-frames", type=int, default=2, help="scanner reaction to a request (frames)")
    p.add_argument("--only", choices=("follow", "fixed"), default=None, help="one run only")
    p.add_argument("--json", default=None, metavar="FILE", help="write both runs' summaries and frames there")
    p.add_argument("--figure", default=None, metavar="PNG", help="draw the runs there (needs the plots extra)")
    p.add_argument("--from-json", default=None, metavar="FILE", help="draw --figure from a --json file, run nothing")
    args = p.parse_args(argv)
    if args.from_json:
        runs = load_runs(args.from_json)
        for run in runs:
            print(json.dumps(run.summary()))
        if args.figure:
            print(f"figure: {figure(runs, args.figure, SLAB_MM)}")
        return 0
    planes = SCENARIOS[args.scenario].planes
    runs = []
    for follow in (True, False):
        if args.only is not None and follow != (args.only == "follow"):
            continue
        header = small_header(f"{args.scenario}-{args.seed}", planes=planes) if args.small else None
        sc = make_scenario(args.scenario, n_frames=args.frames, seed=args.seed, header=header)
        run = closed_loop(sc, Pipeline(load_chain(args.config)), follow=follow, latency_frames=args.latency_frames)
        runs.append(run)
        print(json.dumps(run.summary()), flush=True)
    if args.json:
        Path(args.json).write_text(
            json.dumps([{"summary": r.summary(), "frames": [asdict(f) for f in r.frames]} for r in runs])
        )
    if args.figure:
        print(f"figure: {figure(runs, args.figure, sc.header.slice_thickness_mm)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
