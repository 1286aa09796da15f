"""Integrity end to end: a stream too fast for the server (every k-th frame processed) against the truth."""

from pathlib import Path

import pytest

from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.evaluation import evaluate_integrity
from smarttrack.pipelines.replay import pose_record, replay_lines
from smarttrack.pipelines.result import pose_frame
from smarttrack.simulation.scenarios import make_scenario

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _replay(scenario, n_frames, every, cache):
    sc = make_scenario(scenario, n_frames=n_frames, seed=1)
    pipe = Pipeline(parse_chain(read_chain_data(CONFIGS / "spheres.toml"), "spheres.toml"), cache_dir=cache)
    results = list(replay_lines(pipe, sc.header, (line for _, line in sc.lines()), every=every))
    poses = [pose_record(pose_frame(f, r)) for f, r in results]
    codes = [e.code for _, r in results for e in r.events]
    return sc, results, evaluate_integrity(sc.truth, poses, codes)


@pytest.mark.slow
def test_every_sixth_frame_gives_no_tracking_report_off_and_no_silent_swap(tmp_path):
    """10x real time at the paper's protocol leaves the server about one frame in six (latest frame wins)."""
    sc, results, ig = _replay("spheres-linear", 96, 6, tmp_path)
    assert [f.frame for f, _ in results] == list(range(0, 96, 6))
    assert ig.frames_posed == 16
    assert ig.tracking_off == 0, ig.text()
    assert ig.silent_swaps == 0, ig.text()
    assert ig.tracking_reports > 0
    # What the tracker did instead of guessing is said: each identity it could not keep has its event.
    assert ig.identity_resets >= 1


def test_integrity_counts_a_silent_swap_and_a_report_off():
    class Frame:
        def __init__(self, frame, plane_mm):
            self.plane, self.frame, self.plane_mm, self.position_mm = 0, frame, plane_mm, None

    class Truth:
        frames = [Frame(0, [[0.0, 0.0], [10.0, 0.0]]), Frame(1, [[0.0, 0.0], [10.0, 0.0]]),
                  Frame(2, [[0.0, 0.0], [10.0, 0.0]])]

    def rec(frame, devices):
        return {"plane": 0, "frame": frame, "acquisition_time_s": 0.1 * frame,
                "devices": [{"id": i, "plane_mm": p, "state": s} for i, p, s in devices]}

    poses = [rec(0, [(0, [0.0, 0.0], "tracking"), (1, [10.0, 0.0], "tracking")]),
             rec(1, [(0, [10.0, 0.1], "tracking"), (1, [0.0, 0.1], "tracking")]),  # swapped, same ids
             rec(2, [(0, [10.0, 0.0], "tracking"), (1, [5.0, 0.0], "tracking")])]  # id 1 on no device
    ig = evaluate_integrity(Truth(), poses, ["identity_reset"])
    assert ig.silent_swaps == 2 and ig.tracking_off == 1 and ig.identity_resets == 1
    assert ig.frames_posed == 3 and ig.tracking_reports == 6
