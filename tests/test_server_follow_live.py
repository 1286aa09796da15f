"""A real smart-server with a ``plane_follow`` chain publishes plane requests over Zenoh on loopback.

A short dual-plane needle stream (small protocol, coronal and sagittal frames interleaved) goes to the
server; a subscriber on ``<prefix>/<scanner>/plane_request`` must receive the stage's requests, decoded as
PlaneRequests computed from frames of that measurement, orientation kept.
"""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from server_helpers import REPO, ServerProcess, client_args, wait_for

from smarttrack.client.fanout_bench import client_config
from smarttrack.protocol.codec import decode
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import CORONAL, SAGITTAL, PlaneRequest

pytestmark = pytest.mark.zenoh  # a real server or Zenoh sessions on loopback

N_FRAMES = 16  # per plane: the stream of the shuffled-lines test (tests/test_pipelines_scenarios.py)


def _follow_chain(directory):
    """needle-dualplane with plane_follow after its tracker: every stage of the base, then the follow stage,
    set to ask on any offset (no dead band) so that a short stream surely gives requests."""
    base = (REPO / "configs" / "base" / "radial-smart.toml").read_text()
    stages = base[base.index("[[stage]]") :]
    path = directory / "follow.toml"
    path.write_text(
        f'base = "{REPO / "configs" / "needle-dualplane.toml"}"\nname = "needle-dualplane-follow"\n\n'
        f'{stages}\n[[stage]]\nname = "plane_follow"\ndead_band_mm = 0.0\nconfirm_frames = 1\n'
        "min_interval_s = 0.2\n"
    )
    return path


@pytest.mark.slow  # the needle templates of the small protocol (~40 s on a loaded machine), once a session
def test_server_publishes_the_follow_stage_plane_requests(small_stream, small_templates, streams_dir, tmp_path):
    # The session's stream and templates (tests/conftest.py): the client reads the stream from the streams
    # folder, the server finds the needle templates in its copy of the cache.
    small_stream("dualplane-needle", N_FRAMES, 3)
    cache = tmp_path / "cache"
    shutil.copytree(small_templates("needle-dualplane", (CORONAL, SAGITTAL)), cache)
    server = ServerProcess(
        _follow_chain(tmp_path),
        "--scanner",
        "follow",
        "--max-queued-frames",
        "64",
        log_path=tmp_path / "server.log",
        cache_dir=cache,
    )
    received: list[PlaneRequest] = []
    lock = threading.Lock()

    def on_request(sample: zenoh.Sample) -> None:
        with lock:
            received.append(decode(sample.payload.to_bytes(), PlaneRequest))

    try:
        server.wait_ready()
        with zenoh.open(client_config(server.endpoint)) as session:
            sub = session.declare_subscriber(ScannerKeys(scanner="follow").plane_request, on_request)
            stream = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "smarttrack.client.main",
                    "stream",
                    "--scenario",
                    "dualplane-needle",
                    "--small",
                    "--frames",
                    str(N_FRAMES),
                    "--seed",
                    "3",
                    "--streams-dir",
                    str(streams_dir),
                    "--scanner",
                    "follow",
                    "--rate",
                    "1",
                    "--wait-configured-s",
                    "240",
                    *client_args(server.port),
                ],
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=400,
            )
            assert stream.returncode == 0, stream.stdout + stream.stderr + server.log_text()
            assert wait_for(lambda: {q.plane for q in received} == {0, 1}, 30), server.log_text()
            sub.undeclare()
    finally:
        assert server.terminate() == 0
    with lock:
        reqs = list(received)
    assert {q.plane for q in reqs} == {0, 1}
    prescribed = {0: CORONAL, 1: SAGITTAL}
    for q in reqs:
        assert q.source == "plane_follow device 0" and q.reason in ("follow", "follow_clamped")
        assert q.measurement_uid and 0 <= q.frame < N_FRAMES and q.from_plane in (0, 1)
        g, p = q.geometry, prescribed[q.plane]
        assert (g.read_dir, g.phase_dir, g.slice_dir) == (p.read_dir, p.phase_dir, p.slice_dir)
        # Through-plane only (in_plane off): the centre moved along the slab normal, by at most the range.
        move = np.asarray(g.position_mm) - np.asarray(p.position_mm)
        assert np.allclose(move - (move @ np.asarray(p.slice_dir)) * np.asarray(p.slice_dir), 0.0, atol=1e-9)
        assert np.linalg.norm(move) <= 40.0 + 1e-9


def _router_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def test_publishers_put_a_frames_requests_and_withhold_a_stale_frames(tmp_path):
    """ScannerPublishers over a real loopback link: a fresh frame's requests arrive on plane_request (latest
    per plane), a stale frame's are counted in plane_requests_withheld_stale and never sent."""
    from server_helpers import free_port, synthetic_lines

    from smarttrack.pipelines.assembly import FrameAssembler
    from smarttrack.pipelines.result import STALE_AFTER_MS, FrameResult
    from smarttrack.server.metrics import Counters
    from smarttrack.server.publish import ScannerPublishers
    from smarttrack.server.worker import Processed
    from smarttrack.simulation.sequence import small_header

    header = small_header("publish-follow", planes=(CORONAL, SAGITTAL))
    asm = FrameAssembler(header)
    frames = [f for i, (_, line) in enumerate(synthetic_lines(header, 2)) for f in asm.add(line, 1_000 + i)]
    frames += asm.flush()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    received: list[PlaneRequest] = []
    lock = threading.Lock()

    def on_request(sample: zenoh.Sample) -> None:
        with lock:
            received.append(decode(sample.payload.to_bytes(), PlaneRequest))

    def processed(frame, requests):
        result = FrameResult(
            header.measurement_uid,
            frame.frame,
            frame.plane,
            frame.time_s,
            (),
            (),
            {},
            (),
            1.0,
            plane_requests=tuple(requests),
        )
        return Processed(frame, result, 1.0, 0.0, 0, 0)

    def request(plane, y_mm, frame):
        return PlaneRequest(
            plane,
            dataclasses.replace(header.planes[plane], position_mm=(0.0, y_mm, 0.0)),
            "plane_follow device 0",
            1,
            "follow",
            header.measurement_uid,
            frame.frame,
            frame.plane,
        )

    counters = Counters()
    keys = ScannerKeys(scanner="pubfollow")
    with zenoh.open(_router_config(endpoint)) as server, zenoh.open(client_config(endpoint)) as client:
        sub = client.declare_subscriber(keys.plane_request, on_request)
        pubs = ScannerPublishers(server, keys, counters)
        try:
            time.sleep(0.5)  # the subscription reaches the router
            fresh, stale = frames[0], frames[1]
            fresh.last_line_ns = time.time_ns()
            stale.last_line_ns = time.time_ns() - int(2 * STALE_AFTER_MS * 1e6)
            pubs.publish_frame(processed(fresh, [request(0, 2.0, fresh)]))
            pubs.publish_frame(processed(stale, [request(0, 9.0, stale)]))
            assert pubs.flush_plane_requests(5.0)
            assert wait_for(lambda: len(received) >= 1, 10)
            time.sleep(0.3)  # anything else sent would have arrived by now
        finally:
            pubs.undeclare()
            sub.undeclare()
    assert [q.geometry.position_mm for q in received] == [(0.0, 2.0, 0.0)]
    assert received[0].frame == frames[0].frame and received[0].reason == "follow"
    assert counters["plane_requests_withheld_stale"] == 1 and counters["output_puts.plane_request"] == 1


def test_publishers_hold_plane_requests_back_while_a_pose_is_on_its_way():
    """Poses first: while a worker processes a frame, the request thread waits before its put (counted);
    once the pose is out it goes. The wait's bound is set long here, so only the pose's end releases it."""
    from server_helpers import free_port, synthetic_lines

    from smarttrack.pipelines.assembly import FrameAssembler
    from smarttrack.pipelines.result import FrameResult
    from smarttrack.server.metrics import Counters
    from smarttrack.server.publish import ScannerPublishers
    from smarttrack.server.worker import Processed
    from smarttrack.simulation.sequence import small_header

    header = small_header("publish-first")
    asm = FrameAssembler(header)
    frame = next(f for _, line in synthetic_lines(header, 2) for f in asm.add(line, time.time_ns()))
    request = PlaneRequest(0, header.planes[0], "test", 1, "follow", header.measurement_uid, frame.frame, 0)
    result = FrameResult(
        header.measurement_uid, frame.frame, 0, frame.time_s, (), (), {}, (), 1.0, plane_requests=(request,)
    )
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    received: list[PlaneRequest] = []
    counters = Counters()
    keys = ScannerKeys(scanner="posefirst")
    with zenoh.open(_router_config(endpoint)) as server, zenoh.open(client_config(endpoint)) as client:
        sub = client.declare_subscriber(
            keys.plane_request, lambda s: received.append(decode(s.payload.to_bytes(), PlaneRequest))
        )
        pubs = ScannerPublishers(server, keys, counters)
        pubs.max_defer_s = 60.0
        try:
            time.sleep(0.5)  # the subscription reaches the router
            pubs.pose_pending(True)  # the next frame is being processed
            frame.last_line_ns = time.time_ns()
            pubs.publish_frame(Processed(frame, result, 1.0, 0.0, 0, 0))
            assert wait_for(lambda: counters["output_deferred.plane_request"] == 1, 10)
            assert not pubs.flush_plane_requests(0.3) and received == []  # held back behind the pose
            pubs.pose_pending(False)  # its pose is out
            assert pubs.flush_plane_requests(5.0)
            assert wait_for(lambda: len(received) == 1, 10)
        finally:
            pubs.undeclare()
            sub.undeclare()
    assert counters["output_defer_timeouts.plane_request"] == 0
