"""The production topology on loopback: ``smart-router`` alone, the server joining it, scanner and navigation
clients connected to the router. The server is killed (SIGKILL) mid-stream and started again; the scanner
and the subscriber keep their sessions, and poses resume from the restarted server."""

from __future__ import annotations

import argparse
import signal
import threading

import pytest
from server_helpers import client_args, free_port, synthetic_lines, wait_for, write_anatomical_chain

from smarttrack.client.live import SpawnedRouter, SpawnedServer
from smarttrack.client.outputs import OutputCollector
from smarttrack.client.streamer import Streamer
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.simulation.sequence import small_header
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

pytestmark = pytest.mark.zenoh

N_FRAMES = 150  # 68 ms each at 1x: ~10 s, the kill and the restart happen inside it


def _session(port: int):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    return open_session(p.parse_args(client_args(port)))


@pytest.mark.slow
def test_router_keeps_scanner_and_subscriber_connected_across_a_server_kill(tmp_path):
    port = free_port()
    router = SpawnedRouter(f"tcp/127.0.0.1:{port}", tmp_path / "router.log").__enter__()
    server = SpawnedServer(
        write_anatomical_chain(tmp_path),
        router.endpoint,
        tmp_path / "server.log",
        ("--max-queued-frames", "16", "--cache-dir", str(tmp_path / "cache"), "--scanner", "s-router"),
        connect=True,
    )
    header = small_header("router-restart")
    lines = synthetic_lines(header, N_FRAMES)
    try:
        router.wait_ready(30)
        server.__enter__()
        server.wait_ready(60)
        with _session(port) as scanner, _session(port) as navigation:
            router_zid = {str(z) for z in scanner.info.routers_zid()}
            assert len(router_zid) == 1
            poses = OutputCollector(navigation, scanner="s-router", topics=("poses",))
            with Streamer(scanner, ScannerKeys("smart", "s-router")) as st:
                assert st.wait_for_server(20)
                st.publish_header(header)
                assert st.wait_configured(header.measurement_uid, 30), server.log_path.read_text()
                box = {}
                th = threading.Thread(target=lambda: box.update(stats=st.stream(lines, 1.0)), daemon=True)
                th.start()
                assert wait_for(lambda: poses.counts["poses"] >= 20, 30), server.log_path.read_text()
                server.kill()
                assert server.returncode == -signal.SIGKILL
                before = poses.take()
                server.__enter__()  # the same command again; it gets the header from the scanner's cache
                server.wait_ready(60)
                # Poses come again while the stream is still running (it ends ~10 s after it started).
                assert wait_for(lambda: poses.counts["poses"] > len(before) + 10, 30), server.log_path.read_text()
                th.join(60)
                assert not th.is_alive()
            wait_for(lambda: False, 1.0)  # the last frames' poses still in flight
            after = poses.take()
            poses.close()
            # Neither client reconnected: the same router, the same open sessions, all along.
            assert {str(z) for z in scanner.info.routers_zid()} == router_zid
            assert {str(z) for z in navigation.info.routers_zid()} == router_zid
    finally:
        server.stop()
        assert router.stop() == 0, router.log_path.read_text()
    assert box["stats"].lines_sent == len(lines)  # the scanner side never failed a put
    killed_at = max(r.message.frame for r in before)
    resumed = sorted(r.message.frame for r in after if r.message.frame > killed_at)
    assert len(resumed) >= 10, server.log_path.read_text()
    assert resumed[-1] == N_FRAMES - 1  # posed to the end of the stream
    assert server.log_path.read_text().count("smart-server ready") == 2


def test_router_refuses_a_mode_that_is_not_a_router_and_stops_cleanly_on_sigterm(tmp_path):
    import subprocess
    import sys

    bad = subprocess.run(
        [sys.executable, "-m", "smarttrack.transport.router", "--mode", "client"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "mode 'client'" in bad.stderr
    router = SpawnedRouter(f"tcp/127.0.0.1:{free_port()}", tmp_path / "router.log").__enter__()
    try:
        router.wait_ready(30)
    finally:
        rc = router.stop()
    log = router.log_path.read_text()
    assert rc == 0 and "shutting down" in log and "stopped" in log, log
