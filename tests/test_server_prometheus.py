"""Prometheus metrics: scraped over HTTP from a real smart-server process during a live Zenoh stream, and
from server nodes in this process (one registry each), with the real anatomical-only chain."""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import urllib.request

import pytest
import zenoh
from prometheus_client.parser import text_string_to_metric_families
from server_helpers import (
    REPO,
    ServerProcess,
    anatomical_chain,
    client_args,
    free_port,
    synthetic_lines,
    wait_for,
    write_anatomical_chain,
)

from smarttrack.client.outputs import OutputCollector
from smarttrack.client.streamer import Streamer
from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.result import FrameResult
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.protocol.messages import DevicePose
from smarttrack.server.node import ServerNode, pipeline_processor
from smarttrack.server.prometheus import MAX_SCANNER_LABELS, OTHER_SCANNER, MetricsServer, ServerMetrics
from smarttrack.server.session import SessionSettings
from smarttrack.server.worker import Processed
from smarttrack.simulation.sequence import small_header
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

GARBAGE = b"\x93garbage\xff"  # not msgpack of a line


def _client(port: int) -> zenoh.Session:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    return open_session(p.parse_args(client_args(port)))


def _scrape(url: str) -> dict[str, list[tuple[dict[str, str], float]]]:
    """Sample name -> [(labels, value)] of one scrape."""
    with urllib.request.urlopen(url, timeout=5) as r:
        assert r.headers["Content-Type"].startswith("text/plain")
        text = r.read().decode()
    out: dict[str, list[tuple[dict[str, str], float]]] = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out.setdefault(s.name, []).append((s.labels, s.value))
    return out


def _total(scrape, name: str, **labels: str) -> float:
    """Sum of the samples of ``name`` whose labels include ``labels`` (0 when there is none)."""
    return sum(v for lab, v in scrape.get(name, []) if all(lab.get(k) == x for k, x in labels.items()))


def _plan(header, n_frames: int, drop: list[tuple[int, int]], duplicate: list[tuple[int, int]]):
    """The lines to send: ``drop`` (frame, line in frame) left out, ``duplicate`` ones sent twice in a row."""
    per = header.profiles_per_frame * header.n_echoes
    out = []
    for i, item in enumerate(synthetic_lines(header, n_frames)):
        where = divmod(i, per)
        if where in drop:
            continue
        out.append(item)
        if where in duplicate:
            out.append(item)
    return out


@pytest.mark.zenoh
def test_prometheus_scrape_of_live_server_matches_poses_and_lines_sent(tmp_path):
    n_frames, scanner = 16, "prom"
    header = small_header("live-prom")
    # Lines inside a frame (never its first or last): the frame still completes on its LAST_IN_REPETITION line.
    drop, duplicate = [(2, 5), (6, 10)], [(4, 7), (9, 12)]
    plan = _plan(header, n_frames, drop, duplicate)
    half = len(plan) // 2
    metrics_port = free_port()
    server = ServerProcess(
        write_anatomical_chain(tmp_path),
        "--max-queued-frames",
        "64",
        "--metrics-port",
        str(metrics_port),
        log_path=tmp_path / "server.log",
    )
    url = f"http://127.0.0.1:{metrics_port}/metrics"
    client = None
    try:
        server.wait_ready()
        assert f"metrics on {url}" in server.log_text()
        client = _client(server.port)
        poses = OutputCollector(client, scanner=scanner, topics=("poses",))
        during: list[dict] = []
        with Streamer(client, ScannerKeys("smart", scanner)) as st:
            assert st.wait_for_server(20)
            st.warm_up()
            st.publish_header(header)
            assert st.wait_configured(header.measurement_uid, 30), server.log_text()
            st.stream(plan[:half], 2.0)
            for _ in range(2):
                client.put(st.keys.lines, GARBAGE)
            # Mid-measurement: the session is streaming and the garbage has been counted.
            assert wait_for(lambda: _total(_scrape(url), "smarttrack_lines_malformed_total", scanner=scanner) == 2, 10)
            assert _total(_scrape(url), "smarttrack_sessions_active", scanner=scanner) == 1
            second = threading.Thread(target=st.stream, args=(plan[half:], 2.0))
            second.start()
            while second.is_alive():  # scrapes while lines are coming in and frames are processed
                during.append(_scrape(url))
            second.join()
            client.put(st.keys.lines, GARBAGE)
        assert wait_for(lambda: poses.counts["poses"] >= n_frames, 20), server.log_text()
        # The sink observes just after handing the pose to Zenoh: the scrape may lag the subscriber by a hair.
        assert wait_for(
            lambda: _total(_scrape(url), "smarttrack_frames_processed_total", scanner=scanner) >= n_frames, 10
        )
        # The last garbage sample comes after the last line: wait until the ingest has counted it.
        assert wait_for(lambda: _total(_scrape(url), "smarttrack_lines_malformed_total", scanner=scanner) >= 3, 10)
        final = _scrape(url)
        n_poses = len(poses.take())
        poses.close()
    finally:
        if client is not None:
            client.close()
        rc = server.terminate()
    assert rc == 0, server.log_text()

    assert n_poses == n_frames
    assert _total(final, "smarttrack_frame_latency_seconds_count", scanner=scanner) == n_poses
    assert _total(final, "smarttrack_frame_latency_seconds_bucket", scanner=scanner, le="+Inf") == n_poses
    assert 0 < _total(final, "smarttrack_frame_latency_seconds_sum", scanner=scanner) < n_poses * 5.0
    assert _total(final, "smarttrack_frames_processed_total", scanner=scanner, plane="0") == n_frames
    assert _total(final, "smarttrack_frames_dropped_total", scanner=scanner) == 0
    assert _total(final, "smarttrack_lines_received_total", scanner=scanner) == len(plan) + 3
    assert _total(final, "smarttrack_lines_malformed_total", scanner=scanner) == 3
    assert _total(final, "smarttrack_lines_missing_total", scanner=scanner, plane="0") == len(drop)
    assert _total(final, "smarttrack_lines_duplicate_total", scanner=scanner, plane="0") == len(duplicate)
    for stage in ("density_compensation", "anatomical_image", "queue_wait"):
        assert _total(final, "smarttrack_stage_duration_seconds_count", scanner=scanner, stage=stage) == n_frames
    assert _total(final, "smarttrack_sessions_active", scanner=scanner) == 1
    devices = {lab["state"]: v for lab, v in final["smarttrack_tracked_devices"] if lab["scanner"] == scanner}
    assert devices == {"tracking": 0, "coasting": 0, "lost": 0, "reacquired": 0}  # this chain tracks nothing
    assert _total(final, "process_resident_memory_bytes") > 20 * 2**20
    # Scraped while streaming: the counters only grow (a scrape reads each metric at its own moment, so
    # only the final scrape compares two of them).
    assert len(during) >= 2
    for name in (
        "smarttrack_frames_processed_total",
        "smarttrack_frame_latency_seconds_count",
        "smarttrack_lines_received_total",
    ):
        seen = [_total(s, name, scanner=scanner) for s in during]
        assert seen == sorted(seen) and seen[-1] <= _total(final, name, scanner=scanner), name
    assert all(_total(s, "smarttrack_sessions_active", scanner=scanner) == 1 for s in during)


@pytest.mark.zenoh
def test_prometheus_nodes_in_one_process_keep_their_own_series_and_count_drops(tmp_path):
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("timestamping/enabled", "true")
    header = small_header("drops")
    n_frames = 24
    n_lines = n_frames * header.profiles_per_frame * header.n_echoes
    factory = pipeline_processor(anatomical_chain(), tmp_path / "cache")
    with zenoh.open(conf) as router:
        # One frame of queue and lines as fast as Zenoh takes them: the worker may fall behind and drop.
        fast = ServerNode(router, factory, scanner="fast", settings=SessionSettings(max_queued_frames=1))
        idle = ServerNode(router, factory, scanner="idle")
        for node in (fast, idle):
            node.start()
        exporter = MetricsServer(fast.prometheus.registry, "127.0.0.1", 0)
        try:
            client = _client(port)
            try:
                with Streamer(client, ScannerKeys("smart", "fast")) as st:
                    assert st.wait_for_server(20)
                    st.publish_header(header)
                    assert st.wait_configured(header.measurement_uid, 30)
                    st.stream(synthetic_lines(header, n_frames), None)
                session = fast.manager.current["fast"]

                def settled():
                    s = _scrape(exporter.url)
                    return (
                        _total(s, "smarttrack_frames_processed_total", scanner="fast")
                        + _total(s, "smarttrack_frames_dropped_total", scanner="fast")
                    ) >= n_frames

                assert wait_for(settled, 20)
            finally:
                client.close()
            scrape = _scrape(exporter.url)
        finally:
            exporter.close()
            for node in (fast, idle):
                node.close()
    processed = _total(scrape, "smarttrack_frames_processed_total", scanner="fast")
    dropped = _total(scrape, "smarttrack_frames_dropped_total", scanner="fast")
    assert processed == session.worker.n_processed and dropped == session.worker.queue.n_dropped
    assert processed + dropped == n_frames and processed >= 1
    assert _total(scrape, "smarttrack_frame_latency_seconds_count", scanner="fast") == processed
    assert _total(scrape, "smarttrack_lines_received_total", scanner="fast") == n_lines
    # The other node saw no line of "fast": its registry is its own.
    reg = idle.prometheus.registry
    assert reg.get_sample_value("smarttrack_lines_received_total", {"scanner": "fast"}) is None
    assert fast.prometheus.registry.get_sample_value("smarttrack_lines_received_total", {"scanner": "fast"}) == n_lines
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # close stopped listening (scrapes left TIME_WAIT)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", exporter.port))
        s.listen(1)
    with pytest.raises(OSError):
        MetricsServer(ServerMetrics(process=False).registry, "127.0.0.1", _listening_port())


def _listening_port() -> int:
    """A port some socket is bound to and listening on right now (kept open until the process ends)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    _held.append(s)
    return s.getsockname()[1]


_held: list[socket.socket] = []


def test_prometheus_scanner_labels_are_bounded():
    m = ServerMetrics(process=False)
    for i in range(MAX_SCANNER_LABELS + 5):
        m.line_received(f"s{i}")
    reg = m.registry
    assert reg.get_sample_value("smarttrack_lines_received_total", {"scanner": f"s{MAX_SCANNER_LABELS - 1}"}) == 1
    assert reg.get_sample_value("smarttrack_lines_received_total", {"scanner": f"s{MAX_SCANNER_LABELS}"}) is None
    assert reg.get_sample_value("smarttrack_lines_received_total", {"scanner": OTHER_SCANNER}) == 5


def test_prometheus_devices_by_state_of_the_latest_frame_while_the_session_is_active():
    header = small_header("devices")
    asm = FrameAssembler(header)
    frames = [f for i, (_, line) in enumerate(synthetic_lines(header, 2)) for f in asm.add(line, 1_000 + i)]
    m = ServerMetrics(process=False)
    active = {"s": True}
    m.watch_sessions(lambda: active)

    def publish(frame, states):
        poses = tuple(
            DevicePose(i, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0, 0.0), 1.0, state) for i, state in enumerate(states)
        )
        result = FrameResult(
            header.measurement_uid, frame.frame, frame.plane, frame.time_s, poses, (), {"tracker": 2.5}, (), 3.0
        )
        m.frame_published("s", Processed(frame, result, 3.0, 0.25, 0, 0), frame.last_line_ns + 7_000_000)

    def gauge(state):
        return m.registry.get_sample_value("smarttrack_tracked_devices", {"scanner": "s", "plane": "0", "state": state})

    publish(frames[0], ["tracking", "tracking", "coasting"])
    publish(frames[1], ["tracking", "lost", "reacquired"])
    assert [gauge(s) for s in ("tracking", "coasting", "lost", "reacquired")] == [1, 0, 1, 1]
    assert m.registry.get_sample_value("smarttrack_sessions_active", {"scanner": "s"}) == 1
    latency = {"scanner": "s", "plane": "0"}
    assert m.registry.get_sample_value("smarttrack_frame_latency_seconds_count", latency) == 2
    assert m.registry.get_sample_value("smarttrack_frame_latency_seconds_sum", latency) == pytest.approx(0.014)
    assert m.registry.get_sample_value(
        "smarttrack_stage_duration_seconds_sum", {**latency, "stage": "tracker"}
    ) == pytest.approx(0.005)
    assert (
        m.registry.get_sample_value(
            "smarttrack_stage_duration_seconds_bucket", {**latency, "stage": "queue_wait", "le": "0.0005"}
        )
        == 2
    )
    active["s"] = False  # the measurement ended: no device is tracked any more
    assert m.registry.get_sample_value("smarttrack_sessions_active", {"scanner": "s"}) == 0
    assert [gauge(s) for s in ("tracking", "coasting", "lost", "reacquired")] == [0, 0, 0, 0]


@pytest.mark.zenoh
def test_server_metrics_port_in_use_exits_1_naming_it(tmp_path):
    port = _listening_port()
    chain = write_anatomical_chain(tmp_path)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "smarttrack.server.main",
            "--config",
            str(chain),
            "-l",
            f"tcp/127.0.0.1:{free_port()}",
            "--metrics-port",
            str(port),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and f"cannot serve metrics on 127.0.0.1:{port}" in r.stderr
