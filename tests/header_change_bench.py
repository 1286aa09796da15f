"""A header change under the same measurement_uid whose new templates are not cached: poses after the header.

    .venv/bin/python tests/header_change_bench.py [--frames 60] [--change-at 20] [--te-shift-ms 0.05]
                                                  [--no-bridge] [--small]

The real :class:`~smarttrack.server.session.SessionManager` with the shipped chain (``configs/spheres.toml``)
and a fresh cache directory, fed in real time by one dispatcher loop as the server's: the first header is
configured before the stream starts (a warm server), then at frame ``--change-at`` the scanner sends the same
header with every TE + ``--te-shift-ms``, whose templates must be simulated (a cold cache entry). Printed:
header -> first pose of a frame acquired after it, header -> first pose from the new header's own pipeline,
frames acquired after the header and posed, the session events, and the integrity against the truth (silent
identity swaps, ``tracking`` reports > 2 mm off). ``--no-bridge`` turns the bridge off (the new session's
lines wait while it configures) for the figure before it. tests/test_server_session.py checks the counts
on the small protocol.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import threading
import time
from pathlib import Path

from smarttrack.pipelines.chain import load_chain
from smarttrack.pipelines.evaluation import evaluate_integrity
from smarttrack.pipelines.replay import pose_record
from smarttrack.pipelines.result import pose_frame
from smarttrack.server.configure import PipelineFactory
from smarttrack.server.events import EventLog
from smarttrack.server.session import SessionManager, SessionSettings, State
from smarttrack.simulation.scenarios import SCENARIOS, make_scenario
from smarttrack.simulation.sequence import paper_header, small_header

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SESSION_CODES = (
    "session_started",
    "session_bridged",
    "session_handed_over",
    "session_catching_up",
    "session_streaming",
    "session_ended",
    "tracking_resumed",
    "identity_reset",
    "tracking_initialized",
)


def run(
    frames: int = 60,
    change_at: int = 20,
    te_shift_ms: float = 0.05,
    bridge: bool = True,
    small: bool = False,
    cache_dir: Path | None = None,
    rate: float = 1.0,
    resimulate: bool = True,
) -> dict:
    """Stream a scenario through a SessionManager with a TE change at frame ``change_at``; the figures."""
    planes = SCENARIOS["spheres-linear"].planes
    sc = make_scenario(
        "spheres-linear",
        n_frames=frames,
        seed=3,
        header=(small_header if small else paper_header)("header-change-bench", planes=planes),
    )
    timed = list(sc.lines())
    header = sc.header
    changed = dataclasses.replace(header, te_ms=tuple(t + te_shift_ms for t in header.te_ms))
    per_frame = header.profiles_per_frame * header.n_echoes
    if resimulate:
        # The scanner's data after the change is acquired at the new TE: the same devices and noise seed,
        # simulated with the changed header (what the old templates then meet).
        sc2 = make_scenario("spheres-linear", n_frames=frames, seed=3, header=changed)
        probe_s = [t for t, _ in timed[::per_frame]]
        assert all((sc.position_at(t) == sc2.position_at(t)).all() for t in probe_s), "the devices differ"
        timed = timed[: change_at * per_frame] + list(sc2.lines())[change_at * per_frame :]
    chain = load_chain(str(CONFIGS / "spheres.toml"))
    tmp = None
    if cache_dir is None:
        tmp = tempfile.TemporaryDirectory()
        cache_dir = Path(tmp.name)
    lock = threading.Lock()
    posed: list[tuple[int, int, float, dict, list[str]]] = []  # (session no, frame, perf s, record, codes)
    sessions: list = []

    def make_sink(session):
        no = len(sessions)
        sessions.append(session)

        def sink(p):
            codes = [e.code for e in p.complete().events]
            with lock:
                posed.append((no, p.item.frame, time.perf_counter(), pose_record(pose_frame(p.item, p.result)), codes))

        return sink

    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(
        PipelineFactory(chain, cache_dir), make_sink, events, SessionSettings(bridge_header_changes=bridge)
    )
    first = mgr.on_header("s0", header)
    while first.state == State.CONFIGURING:
        mgr.poll()
        time.sleep(0.01)
    per_frame = header.profiles_per_frame * header.n_echoes
    header_perf = None
    t0 = time.perf_counter()
    for i, (t_s, line) in enumerate(timed):
        if i == change_at * per_frame:
            header_perf = time.perf_counter()
            mgr.on_header("s0", changed)
        wait = t0 + t_s / rate - time.perf_counter()
        if wait > 0:
            mgr.poll()
            time.sleep(wait)
        mgr.on_line("s0", line, time.time_ns())
    deadline = time.perf_counter() + 60
    while any(s.state in State.ACTIVE or s.worker.alive for s in sessions) and time.perf_counter() < deadline:
        mgr.poll()
        time.sleep(0.01)
        if (
            all(s.state not in State.ACTIVE for s in sessions[:-1])
            and sessions[-1].state == State.STREAMING
            and len(posed) >= frames - 2
        ):
            break
    mgr.close()
    evs = [e for _, e in events.drain()]
    with lock:
        got = sorted(posed, key=lambda x: x[2])
    after = [x for x in got if x[1] >= change_at]
    first_after = min((x[2] for x in after), default=float("nan")) - header_perf
    first_new = min((x[2] for x in got if x[0] >= 1), default=float("nan")) - header_perf
    frame_s = (timed[per_frame][0] - timed[0][0]) if len(timed) > per_frame else float("nan")
    gaps = [b[2] - a[2] for a, b in zip(got, got[1:], strict=False)]
    codes = [c for x in got for c in x[4]] + [e.code for e in evs]
    ig = evaluate_integrity(sc.truth, [x[3] for x in got], codes)
    frames_seen = [x[1] for x in got]
    if tmp is not None:
        tmp.cleanup()
    return {
        "bridge": bridge,
        "frames": frames,
        "change_at": change_at,
        "frame_s": frame_s,
        "header_to_pose_s": first_after,
        "header_to_new_pipeline_pose_s": first_new,
        "frames_after_header": frames - change_at,
        "posed_after_header": len({f for f in frames_seen if f >= change_at}),
        "posed_twice": len(frames_seen) - len(set(frames_seen)),
        "longest_gap_s": max(gaps, default=float("nan")),
        "median_gap_s": statistics.median(gaps) if gaps else float("nan"),
        "missing_after_header": sorted(set(range(change_at, frames)) - set(frames_seen)),
        "frames_dropped_events": sum(e.code == "frame_dropped" for e in evs),
        "session_events": [e.code for e in evs if e.code in SESSION_CODES],
        "pipeline_events": [c for x in got for c in x[4] if c in SESSION_CODES],
        "configure_s": [s.configure_s for s in sessions],
        "silent_swaps": ig.silent_swaps,
        "tracking_off": ig.tracking_off,
        "identity_resets": ig.identity_resets,
        "integrity": ig.text(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--change-at", type=int, default=20)
    ap.add_argument("--te-shift-ms", type=float, default=0.05)
    ap.add_argument("--no-bridge", action="store_true")
    ap.add_argument("--small", action="store_true", help="the small protocol instead of the paper's")
    ap.add_argument(
        "--same-data",
        action="store_true",
        help="the lines after the change as simulated for the old TE (default: for the new one)",
    )
    args = ap.parse_args()
    r = run(
        args.frames, args.change_at, args.te_shift_ms, not args.no_bridge, args.small, resimulate=not args.same_data
    )
    print(
        f"bridge {'on' if r['bridge'] else 'off'}: TE change at frame {r['change_at']} of {r['frames']} "
        f"(frame time {r['frame_s'] * 1e3:.1f} ms); configure times {r['configure_s']}"
    )
    print(f"  header -> first pose of a frame after it: {r['header_to_pose_s']:.3f} s")
    print(f"  header -> first pose of the new pipeline: {r['header_to_new_pipeline_pose_s']:.3f} s")
    print(
        f"  frames after the header posed: {r['posed_after_header']} / {r['frames_after_header']} "
        f"(posed twice: {r['posed_twice']}); pose gaps median {r['median_gap_s'] * 1e3:.0f} ms, "
        f"longest {r['longest_gap_s'] * 1e3:.0f} ms"
    )
    print(
        f"  frames after the header not posed: {r['missing_after_header']} "
        f"({r['frames_dropped_events']} frame_dropped events)"
    )
    print(f"  session events: {' '.join(r['session_events'])}")
    print(f"  pipeline events: {' '.join(r['pipeline_events'])}")
    print(f"  integrity: {r['integrity']}")


if __name__ == "__main__":
    main()
