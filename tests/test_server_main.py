"""smart-server as a real process on loopback with real Zenoh sessions (no mocked transport).

The chain here is the anatomical-only test chain (real stages, no templates): it checks transport,
sessions, metrics, images, events, status, late joining, namespaces and shutdown. Tracking accuracy over
the same path is tested with the simulated scenarios in test_client_live.py.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from server_helpers import (
    REPO,
    ServerProcess,
    client_args,
    free_port,
    synthetic_lines,
    wait_for,
    write_anatomical_chain,
)

from smarttrack.client.outputs import OutputCollector
from smarttrack.client.streamer import Streamer
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import FrameMetrics, Image, PoseFrame
from smarttrack.simulation.sequence import small_header
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

pytestmark = pytest.mark.zenoh


def _client(port: int):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    return open_session(p.parse_args(client_args(port)))


def _by_topic(received, topic, scanner=None):
    return [r.message for r in received if r.topic == topic and (scanner is None or r.scanner == scanner)]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("server")
    srv = ServerProcess(write_anatomical_chain(d), "--max-queued-frames", "16", log_path=d / "server.log")
    srv.wait_ready()
    yield srv
    rc = srv.terminate()
    log = srv.log_text()
    assert rc == 0, log
    assert "shutting down" in log and "stopped" in log  # SIGTERM: clean shutdown, not a kill


@pytest.fixture(scope="module")
def client(server):
    session = _client(server.port)
    yield session
    session.close()


def _stream(session, scanner, header, lines, rate=2.0, garbage_every=None):
    with Streamer(session, ScannerKeys("smart", scanner)) as st:
        assert st.wait_for_server(20), "server never declared its liveliness token"
        st.warm_up()
        st.publish_header(header)
        assert st.wait_configured(header.measurement_uid, 20)
        if garbage_every is None:
            return st.stream(lines, rate)
        stats = None
        for i in range(0, len(lines), garbage_every):
            stats = st.stream(lines[i : i + garbage_every], rate)
            session.put(st.keys.lines, b"\x93garbage\xff")  # not msgpack of a line
        return stats


def _superseded_images(session, scanner) -> int:
    """The server's count of images replaced in their slot before they went out (previews, latest wins)."""
    replies = Streamer(session, ScannerKeys("smart", scanner)).query_status(timeout_s=5.0)
    assert replies, "no status reply"
    return int(replies[0].counters.get("images_superseded", 0))


def test_server_streamed_lines_give_metrics_poses_and_images_per_frame(client):
    header = small_header("live-basic")
    lines = synthetic_lines(header, 10)
    col = OutputCollector(client, scanner="s-basic", topics=("poses", "metrics", "images", "events"))
    try:
        superseded_before = _superseded_images(client, "s-basic")
        stats = _stream(client, "s-basic", header, lines)
        assert wait_for(lambda: col.counts["metrics"] >= 10, 20)
        # An image replaced by the next frame's before it went out (a loaded host) is counted, not lost.
        assert wait_for(
            lambda: col.counts["images"] + _superseded_images(client, "s-basic") - superseded_before >= 10, 10
        )
        superseded = _superseded_images(client, "s-basic") - superseded_before
        got = col.take()
    finally:
        col.close()
    metrics = _by_topic(got, "metrics")
    assert [m.frame for m in metrics] == list(range(10))
    assert all(isinstance(m, FrameMetrics) and m.lines_missing == 0 and m.lines_duplicate == 0 for m in metrics)
    assert all(m.lines_received == header.profiles_per_frame * header.n_echoes for m in metrics)
    assert {"density_compensation", "anatomical_image", "queue_wait"} <= set(metrics[-1].stage_ms)
    poses = _by_topic(got, "poses")
    assert [p.frame for p in poses] == list(range(10)) and all(isinstance(p, PoseFrame) for p in poses)
    for p in poses:
        sent = stats.last_sent_ns[(p.plane, p.frame)]
        assert sent <= p.latency.last_line_received_ns <= p.latency.published_ns  # one host, one clock
    images = _by_topic(got, "images")
    assert len(images) + superseded == 10 and all(isinstance(i, Image) and i.kind == "anatomical" for i in images)
    assert images[0].data.shape == (header.matrix[1], header.matrix[0])


def test_server_two_scanner_namespaces_in_parallel_with_garbage_on_one(client):
    ha, hb = small_header("live-a"), small_header("live-b")
    col = OutputCollector(client, topics=("metrics", "events"))
    errors = []

    def run(scanner, header, garbage_every):
        try:
            _stream(
                client,
                scanner,
                header,
                synthetic_lines(header, 12, seed=hash(scanner) % 100),
                rate=2.0,
                garbage_every=garbage_every,
            )
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=("s-a", ha, 40)), threading.Thread(target=run, args=("s-b", hb, None))]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert not errors, errors
        assert wait_for(lambda: col.counts["metrics"] >= 24, 20)
        got = col.take()
    finally:
        col.close()
    for scanner, header in (("s-a", ha), ("s-b", hb)):
        metrics = _by_topic(got, "metrics", scanner)
        assert [m.frame for m in metrics] == list(range(12)), scanner
        assert {m.measurement_uid for m in metrics} == {header.measurement_uid}
        assert all(m.lines_missing == 0 for m in metrics)
    garbage_events = [e for e in _by_topic(got, "events", "s-a") if e.code == "malformed_line"]
    assert garbage_events and all("msgpack" in e.message for e in garbage_events)
    assert not [e for e in _by_topic(got, "events", "s-b") if e.code == "malformed_line"]
    with Streamer(client, ScannerKeys("smart", "s-a")) as st:
        (status,) = st.query_status()
    n_garbage = -(-len(synthetic_lines(ha, 12)) // 40)
    assert status.counters["s-a.lines_malformed"] == n_garbage
    assert status.counters.get("s-b.lines_malformed", 0) == 0
    assert [s["measurement_uid"] for s in status.sessions] == ["live-a"]
    assert status.sessions[0]["frames_processed"] == 12 and status.uptime_s > 0


def test_server_status_queryable_reports_config_and_sessions(client):
    with Streamer(client, ScannerKeys("smart", "anyone")) as st:
        (status,) = st.query_status()
    assert status.config["chain"]["name"] == "anatomical"
    assert [s["name"] for s in status.config["chain"]["stages"]][-1] == "anatomical_image"
    assert status.config["scanner"] == "*" and status.server_version


def test_server_started_mid_measurement_gets_the_header_and_tracks_from_next_full_frame(tmp_path):
    header = small_header("live-late")
    n_frames = 90  # ~6 s at 1x: the server process starts during it
    lines = synthetic_lines(header, n_frames)
    port = free_port()
    conf = zenoh.Config()  # the scanner's side of the network: a plain Zenoh router, no tracking server yet
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("timestamping/enabled", "true")
    late = None
    with zenoh.open(conf) as router:
        col = OutputCollector(router, scanner="s-late", topics=("metrics",))
        with Streamer(router, ScannerKeys("smart", "s-late")) as st:
            st.publish_header(header)
            th = threading.Thread(target=st.stream, args=(lines, 1.0))
            th.start()
            time.sleep(0.3)
            late = ServerProcess(
                write_anatomical_chain(tmp_path),
                "--mode",
                "client",
                "-e",
                f"tcp/127.0.0.1:{port}",
                "--max-queued-frames",
                "16",
                log_path=tmp_path / "late.log",
            )
            th.join(60)
        wait_for(lambda: col.counts["metrics"] > 0, 5)
        time.sleep(0.5)
        metrics = [r.message for r in col.take()]
        col.close()
        assert late.terminate() == 0
    assert metrics, late.log_text()
    frames = [m.frame for m in metrics]
    assert frames[0] > 0, "the late server cannot have seen frame 0"
    assert frames == list(range(frames[0], n_frames)), late.log_text()  # every frame from the first full one on
    assert all(m.lines_missing == 0 for m in metrics)  # it started at a full frame, not mid-way


def test_server_exits_loudly_when_connect_reaches_nobody_or_the_chain_is_bad(tmp_path):
    def run(*argv):
        return subprocess.run(
            [sys.executable, "-m", "smarttrack.server.main", *argv],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )

    nobody = f"tcp/127.0.0.1:{free_port()}"
    r = run(
        "--config", str(write_anatomical_chain(tmp_path)), "--mode", "peer", "-e", nobody, "--connect-timeout-s", "0.5"
    )
    assert r.returncode == 1 and nobody in r.stderr and "no Zenoh router or peer" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('[[stage]]\nname = "anatomical_image"\nechoo = 0\n')
    r = run("--config", str(bad), "-l", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 2 and "bad.toml" in r.stderr and "echoo" in r.stderr
