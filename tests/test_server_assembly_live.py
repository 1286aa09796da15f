"""A stream whose lines arrive shuffled within each frame, live through a real smart-server on loopback.

The spec lets a frame's lines arrive in any order, with the ACQ_*_IN_REPETITION flags on their original
lines. Every frame must be posed whole, in order, and as accurately as the same scenario, in order, replayed
offline through the same chain.
"""

from __future__ import annotations

import argparse
import threading

import numpy as np
import pytest
from server_helpers import REPO, ServerProcess, client_args

from smarttrack.client.live import run_live, track_accuracy
from smarttrack.client.streamer import LineSource
from smarttrack.pipelines.chain import Pipeline, load_chain
from smarttrack.pipelines.evaluation import evaluate_poses
from smarttrack.pipelines.replay import pose_record, replay_lines
from smarttrack.pipelines.result import pose_frame
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

pytestmark = pytest.mark.zenoh

CONFIG = REPO / "configs" / "spheres.toml"
N_FRAMES = 32  # 2.2 s of scan at the small protocol: the session's spheres-linear stream (tests/conftest.py)


def _shuffled_within_frames(timed, per_frame, seed):
    """Each frame's lines in a random order, sent at the frame's original line times."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(0, len(timed), per_frame):
        chunk = timed[f : f + per_frame]
        out += [(chunk[k][0], chunk[i][1]) for k, i in enumerate(rng.permutation(len(chunk)))]
    return out


def test_server_tracks_a_stream_shuffled_within_each_frame_as_the_ordered_one(small_stream, warm_cache, tmp_path):
    sc = small_stream("spheres-linear", N_FRAMES, 3)
    timed = sc.lines
    cache = warm_cache  # the server's, with the chain's templates in it
    # The ordered stream offline: the reference.
    ordered = evaluate_poses(
        sc.truth,
        [
            pose_record(pose_frame(f, r))
            for f, r in replay_lines(Pipeline(load_chain(CONFIG), cache_dir=cache), sc.header, (ln for _, ln in timed))
        ],
    )
    shuffled = _shuffled_within_frames(timed, sc.header.profiles_per_frame * sc.header.n_echoes, seed=5)
    source = LineSource(sc.header, shuffled, sc.truth, "spheres-linear shuffled", int(sc.n_devices))

    server = ServerProcess(
        CONFIG, "--scanner", "shuffled", "--max-queued-frames", "64", log_path=tmp_path / "server.log", cache_dir=cache
    )
    try:
        server.wait_ready()
        p = argparse.ArgumentParser()
        add_zenoh_arguments(p, "client")
        with open_session(p.parse_args(client_args(server.port))) as session:
            result = run_live(
                session, ScannerKeys("smart", "shuffled"), source, 1.0, None, threading.Event(), loop=False
            )
    finally:
        assert server.terminate() == 0, server.log_text()
    assert [r.message.frame for r in result.poses] == list(range(N_FRAMES)), server.log_text()
    assert [r.message.lines_missing for r in result.metrics] == [0] * N_FRAMES
    codes = [r.message.code for r in result.events]
    assert not {"line_late", "line_rejected", "lines_missing", "frame_dropped"} & set(codes), codes
    acc = track_accuracy(result, first_pass=True)
    assert acc is not None
    live = acc[0]
    print(
        f"shuffled live: {live['mean_mm']:.3f} mm ({live['identity_swaps']} swaps); "
        f"ordered offline: {ordered.mean_mm:.3f} mm ({ordered.identity_swaps} swaps)"
    )
    assert live["n_frames"] == ordered.n_frames == N_FRAMES
    assert live["identity_swaps"] == 0 and ordered.identity_swaps == 0
    assert abs(live["mean_mm"] - ordered.mean_mm) <= 0.02, (live, ordered)
