"""One consumer cannot stall another: a real server, real Zenoh clients on loopback.

The misbehaving subscribers connect to a second listener of the server whose sockets have small send
buffers (and ask for a small receive buffer themselves), so that their link fills within a short stream
instead of after the ~10 MB a default loopback socket pair holds. The healthy subscriber uses the normal
listener. Counts are asserted, not timings (timings: ``smart-client bench-fanout``).
"""

from __future__ import annotations

import socket
import threading

import pytest
import zenoh
from server_helpers import ServerProcess, free_port, synthetic_lines, wait_for, write_anatomical_chain

from smarttrack.client.fanout_bench import Staller, client_config
from smarttrack.client.outputs import OutputCollector
from smarttrack.client.streamer import Streamer
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.simulation.sequence import small_header

N_FRAMES = 150  # ~17 KB of outputs per frame: the small-buffer link is full after ~20 frames


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("fanout")
    slow_port = free_port()
    srv = ServerProcess(
        write_anatomical_chain(d),
        "--max-queued-frames",
        "16",
        "--slow-consumer-kib",
        "32",
        "-l",
        f"tcp/127.0.0.1:{slow_port}#so_sndbuf=32768",
        log_path=d / "server.log",
    )
    srv.wait_ready()
    srv.slow_endpoint = f"tcp/127.0.0.1:{slow_port}#so_rcvbuf=8192"
    yield srv
    rc = srv.terminate()
    assert rc == 0, srv.log_text()


@pytest.fixture(scope="module")
def healthy(server):
    with zenoh.open(client_config(server.endpoint)) as session:
        yield session


def _stream(session, scanner: str, uid: str, n_frames: int = N_FRAMES):
    header = small_header(uid)
    with Streamer(session, ScannerKeys("smart", scanner)) as st:
        assert st.wait_for_server(20)
        st.warm_up()
        st.publish_header(header)
        assert st.wait_configured(uid, 20)
        st.stream(synthetic_lines(header, n_frames), 3.0)
        return st.query_status()


def _staller(server, scanner: str, mode: str) -> Staller:
    """A second client on every output of ``scanner`` that stops reading, in a child process: a receive
    thread blocked in this process would also hold up the healthy session, which shares its runtime."""
    return Staller(mode, server.slow_endpoint, server.port, "smart", scanner)


@pytest.mark.zenoh
@pytest.mark.parametrize("mode", ["callback", "fifo"])
def test_fanout_stalled_subscriber_does_not_cost_a_healthy_one_a_pose(server, healthy, mode):
    scanner = f"fan-{mode}"
    staller = _staller(server, scanner, mode)
    col = OutputCollector(healthy, scanner=scanner, topics=("poses", "events"))
    got = []

    def named() -> bool:
        got.extend(col.take())
        return any(
            r.topic == "events" and r.message.code == "slow_consumer" and r.message.context.get("zid") == staller.zid
            for r in got
        )

    try:
        _stream(healthy, scanner, f"fan-{mode}-1")
        assert wait_for(lambda: col.counts["poses"] >= N_FRAMES, 20)
        # The staller really stalled: its link filled and the server named it (while it is still stuck).
        assert wait_for(named, 10), [r.message.message for r in got if r.topic == "events"]
        with Streamer(healthy, ScannerKeys("smart", scanner)) as st:
            (status,) = st.query_status()
    finally:
        col.close()
        staller.close()
    poses = sorted(r.message.frame for r in got if r.topic == "poses")
    assert poses == list(range(N_FRAMES))
    assert status.counters["slow_consumers_detected"] >= 1 and status.counters["slow_consumers_now"] >= 1
    assert status.counters["output_puts.poses"] >= N_FRAMES


@pytest.mark.zenoh
def test_fanout_slow_consumer_cleared_counts_what_it_missed(server, healthy):
    scanner = "fan-missed"
    staller = _staller(server, scanner, "callback")
    col = OutputCollector(healthy, scanner=scanner, topics=("events",))
    try:
        _stream(healthy, scanner, "fan-missed-1")
        assert wait_for(lambda: status_counter(healthy, scanner, "slow_consumers_now") >= 1, 10)
        staller.close()  # it disconnects: the server clears it and reports what it missed
        cleared = []

        def ours() -> list:
            cleared.extend(r.message for r in col.take() if r.message.code == "slow_consumer_cleared")
            return [e for e in cleared if e.context.get("zid") == staller.zid]

        assert wait_for(ours, 10), [e.message for e in cleared]
    finally:
        col.close()
        staller.close()
    (event,) = ours()
    assert event.context["reason"] == "disconnected"
    assert 0 < event.context["missed_poses"] <= N_FRAMES
    with Streamer(healthy, ScannerKeys("smart", scanner)) as st:
        (status,) = st.query_status()
    assert status.counters["slow_consumer_missed.poses"] >= event.context["missed_poses"]


def status_counter(session, scanner: str, name: str) -> int:
    with Streamer(session, ScannerKeys("smart", scanner)) as st:
        found = st.query_status()
    return found[0].counters.get(name, 0) if found else 0


@pytest.mark.zenoh
def test_fanout_status_flood_does_not_stop_poses(server, healthy):
    scanner = "fan-flood"
    col = OutputCollector(healthy, scanner=scanner, topics=("poses",))
    replies = {"ok": 0, "err": 0}
    done = threading.Event()

    def flood():
        with zenoh.open(client_config(server.endpoint)) as s:
            while not done.is_set():
                handlers = [s.get(f"smart/{scanner}/status", timeout=5.0) for _ in range(1000)]
                for h in handlers:
                    for r in h:
                        replies["ok" if r.ok is not None else "err"] += 1

    header = small_header("fan-flood-1")
    th = threading.Thread(target=flood, daemon=True)
    try:
        with Streamer(healthy, ScannerKeys("smart", scanner)) as st:
            assert st.wait_for_server(20)
            st.publish_header(header)
            assert st.wait_configured(header.measurement_uid, 20)
            th.start()  # 1000 queries in parallel, again and again, while the frames stream
            st.stream(synthetic_lines(header, N_FRAMES), 3.0)
        assert wait_for(lambda: col.counts["poses"] >= N_FRAMES, 20)
        got = col.take()
    finally:
        done.set()
        th.join(30)
        col.close()
    assert sorted(r.message.frame for r in got) == list(range(N_FRAMES))
    assert replies["ok"] > 0 and replies["err"] > 0  # answered, and the excess refused as rate limited
    limited = []
    assert wait_for(
        lambda: limited.append(status_counter(healthy, scanner, "status_queries_rate_limited")) or limited[-1] > 0, 10
    )
    assert limited[-1] + status_counter(healthy, scanner, "status_queries_refused") >= replies["err"]


def test_fanout_frame_dropped_while_publishing_blocks_names_the_cause(tmp_path):
    """A frame dropped while the worker waits in a publish says so, not ``pipeline behind``."""
    from server_helpers import anatomical_chain

    from smarttrack.server.events import EventLog
    from smarttrack.server.node import pipeline_processor
    from smarttrack.server.session import SessionManager, SessionSettings, State

    entered, gate = threading.Event(), threading.Event()

    def make_sink(_session):
        def sink(_p):
            entered.set()
            gate.wait(20)  # the first publish blocks, as a BLOCK put to a full queue does

        return sink

    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(
        pipeline_processor(anatomical_chain(), tmp_path), make_sink, events, SessionSettings(max_queued_frames=2)
    )
    header = small_header("blocked-1")
    lines = synthetic_lines(header, 6)
    per_frame = header.profiles_per_frame * header.n_echoes
    session = mgr.on_header("s0", header)
    try:
        assert wait_for(lambda: (mgr.poll(), session.state == State.STREAMING)[1], 20)
        for _, line in lines[:per_frame]:
            mgr.on_line("s0", line, 1)
        assert entered.wait(20)
        assert wait_for(lambda: session.worker.publish_ms > 60, 5)
        for _, line in lines[per_frame:]:
            mgr.on_line("s0", line, 1)
    finally:
        gate.set()
        mgr.close(5)
    dropped = [e for _, e in events.drain() if e.code == "frame_dropped"]
    assert len(dropped) == 3  # frames 1-5 wait behind the blocked publish; two fit, three are dropped
    assert all(e.message.startswith("publishing blocked") and e.context["publish_ms"] > 50 for e in dropped)


def test_fanout_consumer_monitor_reads_proc_tcp_addresses_and_zenoh_locators():
    from smarttrack.server.consumers import _decode_addr, parse_locator, tcp_send_queues

    assert _decode_addr("0100007F:1D17") == ("127.0.0.1", 7447)
    assert _decode_addr("00000000000000000000000001000000:1D17") == ("::1", 7447)
    assert _decode_addr("0000000000000000FFFF00000100007F:0050") == ("127.0.0.1", 80)
    assert parse_locator("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert parse_locator("tcp/[::1]:7447#so_sndbuf=32768") == ("::1", 7447)
    assert parse_locator("udp/127.0.0.1:7447") is None
    # This process's own connection shows up with the addresses the kernel reports.
    with socket.create_server(("127.0.0.1", 0)) as srv, socket.create_connection(srv.getsockname()) as cli:
        queues = tcp_send_queues()
        assert queues is not None and (cli.getsockname(), srv.getsockname()) in queues
