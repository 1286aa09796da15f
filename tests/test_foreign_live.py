"""A foreign MRD file streamed live, at real-time pace, into a fresh smart-server with an empty cache.

This is how a site first connects a scanner: the file is written by the ismrmrd library in vendor conventions
(angle-numbered profiles, traj on every line with the reversed echoes one oversampled sample off centre,
2.5 ms ticks without acquisition_tick_us, channel_mask 0, noise scans first), read back by
``smart-client stream``'s reader, and sent header-then-lines at once while the server still has to simulate
its template. Every frame must be posed, in order, without an identity swap, and as accurately as the same
scenario replayed in our own conventions.
"""

from __future__ import annotations

import argparse
import dataclasses
import threading

import pytest
from foreign_mrd import CONVENTIONS, write_scenario
from server_helpers import REPO, ServerProcess, client_args

from smarttrack.client.live import run_live, track_accuracy
from smarttrack.client.streamer import mrd_source
from smarttrack.pipelines.chain import Pipeline, load_chain
from smarttrack.pipelines.evaluation import evaluate_poses
from smarttrack.pipelines.replay import pose_record, replay_lines
from smarttrack.pipelines.result import pose_frame
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.simulation.scenarios import GroundTruth, make_scenario
from smarttrack.simulation.sequence import offcentre_reversed_echoes, small_header
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

pytestmark = pytest.mark.zenoh

CONFIG = REPO / "configs" / "spheres.toml"
N_FRAMES = 48  # 3.2 s of scan at the small protocol; the cold template takes seconds, so frames back up


@pytest.fixture(scope="module")
def scenario():
    return make_scenario(
        "spheres-linear", header=offcentre_reversed_echoes(small_header("vendor-live")), n_frames=N_FRAMES, seed=3
    )


def test_vendor_file_streamed_live_into_a_cold_server_tracks_as_our_own_stream(
    scenario, small_template_cache, tmp_path
):
    written = write_scenario(tmp_path / "vendor.h5", scenario, CONVENTIONS["vendor"])
    source = mrd_source(written.path)
    source = dataclasses.replace(
        source,
        truth=GroundTruth.load(written.path.with_suffix(".truth.jsonl")),
        n_devices=len(scenario.truth.frames[0].position_mm),
    )
    codes = {e.code for e in source.events}
    assert {"tick_inferred", "channel_mask_empty"} <= codes, codes  # said, not silently assumed

    ours = evaluate_poses(
        scenario.truth,
        [
            pose_record(pose_frame(f, r))
            for f, r in replay_lines(
                Pipeline(load_chain(CONFIG), cache_dir=small_template_cache),
                scenario.header,
                (ln for _, ln in scenario.lines()),
            )
        ],
    )

    server = ServerProcess(
        CONFIG, "--scanner", "vendor", log_path=tmp_path / "server.log", cache_dir=tmp_path / "empty-cache"
    )
    try:
        server.wait_ready()
        p = argparse.ArgumentParser()
        add_zenoh_arguments(p, "client")
        with open_session(p.parse_args(client_args(server.port))) as session:
            result = run_live(
                session,
                ScannerKeys("smart", "vendor"),
                source,
                1.0,
                None,
                threading.Event(),
                loop=False,
                wait_configured=False,
            )
    finally:
        assert server.terminate() == 0, server.log_text()
    frames = [r.message.frame for r in result.poses]
    assert frames == list(range(N_FRAMES)), server.log_text()
    event_codes = [r.message.code for r in result.events]
    assert "session_catching_up" in event_codes and "frame_dropped" not in event_codes, event_codes
    acc = track_accuracy(result, first_pass=True)
    assert acc is not None
    live = acc[0]
    print(
        f"vendor file live from a cold server: {live['mean_mm']:.3f} mm ({live['identity_swaps']} swaps); "
        f"our conventions replayed: {ours.mean_mm:.3f} mm ({ours.identity_swaps} swaps)"
    )
    assert live["identity_swaps"] == 0 and ours.identity_swaps == 0
    assert abs(live["mean_mm"] - ours.mean_mm) <= 0.02, (live, ours)
