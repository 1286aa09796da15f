"""A real smart-server with a ``plane_follow`` chain publishes plane requests over Zenoh on loopback.

A short dual-plane needle stream (small protocol, coronal and sagittal frames interleaved) goes to the
server; a subscriber on ``<prefix>/<scanner>/plane_request`` must receive the stage's requests, decoded as
PlaneRequests computed from frames of that measurement, orientation kept.
"""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import zenoh
from server_helpers import REPO, ServerProcess, client_args, wait_for

from smarttrack.client.fanout_bench import client_config
from smarttrack.protocol.codec import decode
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import CORONAL, SAGITTAL, PlaneRequest

N_FRAMES = 24  # per plane


def _follow_chain(directory):
    """needle-dualplane with plane_follow after its tracker: every stage of the base, then the follow stage,
    set to ask on any offset (no dead band) so that a short stream surely gives requests."""
    base = (REPO / "configs" / "base" / "radial-smart.toml").read_text()
    stages = base[base.index("[[stage]]"):]
    path = directory / "follow.toml"
    path.write_text(f'base = "{REPO / "configs" / "needle-dualplane.toml"}"\nname = "needle-dualplane-follow"\n\n'
                    f'{stages}\n[[stage]]\nname = "plane_follow"\ndead_band_mm = 0.0\nconfirm_frames = 1\n'
                    'min_interval_s = 0.2\n')
    return path


def test_server_publishes_the_follow_stage_plane_requests(tmp_path):
    server = ServerProcess(_follow_chain(tmp_path), "--scanner", "follow", "--max-queued-frames", "64",
                           log_path=tmp_path / "server.log")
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
                [sys.executable, "-m", "smarttrack.client.main", "stream", "--scenario", "dualplane-needle",
                 "--small", "--frames", str(N_FRAMES), "--scanner", "follow", "--fast",
                 "--wait-configured-s", "240", *client_args(server.port)],
                cwd=REPO, capture_output=True, text=True, timeout=400)
            assert stream.returncode == 0, stream.stdout + stream.stderr + server.log_text()
            assert wait_for(lambda: len(received) >= 2, 30), server.log_text()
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
