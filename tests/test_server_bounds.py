"""Bounded resources: held bytes, sessions and scanner ids, memory and compute budgets, idle cleanup, and
ended sessions that free their pipelines. Real pipelines (anatomical-only chain, or the shipped spheres chain
for estimates), hand-built line streams, no Zenoh."""

from __future__ import annotations

import tracemalloc
import weakref

import numpy as np
import pytest
from server_helpers import anatomical_chain, synthetic_lines, wait_for

from smarttrack.client.attack_bench import limits_header
from smarttrack.pipelines.chain import load_chain
from smarttrack.protocol.codec import encode
from smarttrack.protocol.messages import EncodingIdx, ReadoutLine
from smarttrack.server.configure import PipelineFactory
from smarttrack.server.events import EventLog
from smarttrack.server.ingest import Ingest
from smarttrack.server.metrics import Counters
from smarttrack.server.session import SessionManager, SessionSettings, State
from smarttrack.simulation.sequence import small_header


class TrackedFactory(PipelineFactory):
    """The real factory, keeping a weak reference to every pipeline it configured and counting them."""

    def __init__(self, chain, cache_dir):
        super().__init__(chain, cache_dir)
        self.pipelines: list[weakref.ref] = []

    def configure(self, header):
        pipeline, seconds = super().configure(header)
        self.pipelines.append(weakref.ref(pipeline))
        return pipeline, seconds


def _manager(factory, **settings):
    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(factory, lambda session: lambda processed: None, events, SessionSettings(**settings))
    return mgr, events


def _big_line(uid: str, i: int, n_coils: int = 8, n_samples: int = 4096) -> ReadoutLine:
    """A valid line of ``n_coils * n_samples * 8`` bytes (256 KiB by default)."""
    return ReadoutLine(
        measurement_uid=uid,
        scan_counter=i,
        acquisition_time_stamp=i,
        sent_ns=0,
        flags=0,
        idx=EncodingIdx(i, 0, 0, 0),
        data=np.ones((n_coils, n_samples), np.complex64),
        center_sample=n_samples // 2,
    )


def _refusals(events):
    return [e for _, e in events.drain() if e.code == "session_refused"]


def test_ingest_fifo_is_bounded_in_bytes_and_counts_the_overflow():
    ing = Ingest("smart", Counters(), EventLog(min_interval_s=0.0), capacity=8192, capacity_mib=1.0)
    payload = encode(_big_line("m", 0))  # 256 KiB and a little: three fit in 1 MiB, the fourth does not
    accepted = [ing.accept("smart/s1/lines", payload, "lines", i) for i in range(6)]
    assert accepted == [True, True, True, False, False, False]
    assert ing.fifo.qsize() == 3 and ing.fifo.nbytes == 3 * len(payload) <= 2**20
    assert ing.counters["inbound_overflow"] == 3 and ing.counters["inbound_overflow_bytes"] == 3
    overflow = [e for _, e in ing.events.drain() if e.code == "inbound_overflow"]
    assert len(overflow) == 3 and overflow[0].context["bound"] == "bytes"
    ing.fifo.get_nowait()  # the dispatcher takes one: its bytes are free again
    assert ing.fifo.nbytes == 2 * len(payload)
    assert ing.accept("smart/s1/lines", payload, "lines", 9)


def test_lines_waiting_for_headers_are_bounded_over_every_scanner(tmp_path):
    mgr, events = _manager(PipelineFactory(anatomical_chain(), tmp_path), max_waiting_mib=1.0)
    per_line = 0
    for i in range(6):
        for scanner in ("a", "b", "c"):
            line = _big_line(f"m-{scanner}", i)
            mgr.on_line(scanner, line, i)
            per_line = line.data.nbytes
    lines, mib = mgr.backlog()
    assert mib <= 1.0 and lines == int(2**20 // (per_line + 512))  # every byte of the bound used, not more
    assert mgr.counters["lines_without_header"] == 18 - lines
    assert any(e.code == "waiting_buffer_full" for _, e in events.drain())


def test_sessions_beyond_the_bound_are_refused_with_an_event(tmp_path):
    mgr, events = _manager(PipelineFactory(anatomical_chain(), tmp_path), max_sessions=2)
    try:
        assert mgr.on_header("s0", small_header("m-0")) is not None
        assert mgr.on_header("s1", small_header("m-1")) is not None
        assert mgr.on_header("s2", small_header("m-2")) is None
        (refused,) = _refusals(events)
        assert refused.context["bound"] == "max_sessions" and refused.context["limit"] == 2
        assert mgr.counters["sessions_refused_max_sessions"] == 1 and mgr.counters["sessions_started"] == 2
        # Its lines are counted as refused, not held.
        _, line = synthetic_lines(small_header("m-2"), 1)[0]
        mgr.on_line("s2", line, 1)
        assert mgr.counters["lines_refused"] == 1 and mgr.backlog()[0] == 0
        # A running scanner's new measurement replaces its session: not a session more.
        assert mgr.on_header("s1", small_header("m-1b")) is not None
        # Once a session has ended, the refused header sent again is served.
        mgr.current["s0"].end("test")
        assert mgr.on_header("s2", small_header("m-2")) is not None
    finally:
        mgr.close()


def test_scanner_ids_beyond_the_bound_are_refused(tmp_path):
    mgr, events = _manager(PipelineFactory(anatomical_chain(), tmp_path), max_scanners=2)
    try:
        assert mgr.on_header("s0", small_header("m-0")) is not None
        _, line = synthetic_lines(small_header("m-w"), 1)[0]
        mgr.on_line("waiting", line, 1)  # lines held for a header hold a scanner id too
        assert mgr.on_header("s2", small_header("m-2")) is None
        mgr.on_line("s3", line, 2)
        refusals = _refusals(events)
        assert [e.context["bound"] for e in refusals] == ["max_scanners", "max_scanners"]
        assert mgr.counters["sessions_refused_max_scanners"] == 1 and mgr.counters["lines_refused"] == 1
        # The scanners that hold their ids go on: a new measurement, and the header of the held lines.
        assert mgr.on_header("s0", small_header("m-0b")) is not None
        assert mgr.on_header("waiting", small_header("m-w")) is not None
    finally:
        mgr.close()


def test_header_at_the_protocol_limits_is_refused_before_allocating(tmp_path):
    factory = TrackedFactory(load_chain("spheres"), tmp_path)
    mgr, events = _manager(factory, memory_budget_mib=2048.0)
    header = limits_header("at-the-limits")
    tracemalloc.start()
    try:
        assert mgr.on_header("big", header) is None
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20  # the estimate reads shapes; the pipeline would need gigabytes
    assert factory.pipelines == [] and mgr.state_of("big") == State.WAITING_FOR_HEADER
    (refused,) = _refusals(events)
    assert refused.context["bound"] == "memory_budget" and refused.context["limit"] == 2048.0
    assert refused.context["estimate_mib"] > 8192  # k-space frames, patterns, plans of a 2048 matrix
    assert mgr.counters["sessions_refused_memory_budget"] == 1


def test_header_beyond_the_compute_budget_is_refused(tmp_path):
    mgr, events = _manager(PipelineFactory(load_chain("spheres"), tmp_path), max_compute_ratio=0.01)
    assert mgr.on_header("s0", small_header("m-0")) is None
    (refused,) = _refusals(events)
    assert refused.context["bound"] == "compute_budget"
    assert refused.context["estimate_ms_per_frame"] > 0.01 * refused.context["frame_ms"]


def test_estimate_grows_with_the_shapes_and_the_paper_protocol_fits_the_default_budget():
    from smarttrack.server.budget import estimate_resources
    from smarttrack.simulation.sequence import paper_header

    chain = load_chain("spheres")
    small, paper = estimate_resources(chain, small_header("s")), estimate_resources(chain, paper_header("p"))
    big = estimate_resources(chain, limits_header("l"))
    assert small.memory_mib < paper.memory_mib < 256 < 8192 < big.memory_mib
    assert paper.compute_ratio < 1 and SessionSettings().memory_budget_mib >= 512


def test_idle_session_ends_and_frees_its_pipeline(tmp_path):
    factory = TrackedFactory(anatomical_chain(), tmp_path)
    mgr, events = _manager(factory, idle_timeout_s=0.3, max_queued_frames=16)
    header = small_header("m-idle")
    session = mgr.on_header("s0", header)
    for i, (_, line) in enumerate(synthetic_lines(header, 2)):
        mgr.on_line("s0", line, i)
    assert wait_for(lambda: (mgr.poll(), session.state == State.ENDED and not session.worker.alive)[1], 20)
    assert session.end_reason == "idle" and mgr.counters["sessions_idle"] == 1
    assert "session_idle" in [e.code for _, e in events.drain()]
    assert wait_for(lambda: (mgr.poll(), factory.pipelines[0]() is None)[1], 5)


def test_lines_held_for_a_header_that_never_comes_expire(tmp_path):
    mgr, events = _manager(PipelineFactory(anatomical_chain(), tmp_path), idle_timeout_s=0.2)
    for i, (_, line) in enumerate(synthetic_lines(small_header("m-never"), 1)):
        mgr.on_line("ghost", line, i)
    held = mgr.backlog()[0]
    assert held > 0
    assert wait_for(lambda: (mgr.poll(), mgr.backlog()[0] == 0)[1], 5)
    assert mgr.counters["lines_without_header"] == held and mgr.counters["waiting_expired"] == 1
    assert "waiting_expired" in [e.code for _, e in events.drain()]


def test_ended_sessions_do_not_keep_their_pipelines_alive(tmp_path):
    factory = TrackedFactory(anatomical_chain(), tmp_path)
    mgr, _ = _manager(factory, history=4, max_queued_frames=16)
    for m in range(6):
        header = small_header(f"m-{m}")
        session = mgr.on_header("s0", header)
        lines = synthetic_lines(header, 2)
        for i, (_, line) in enumerate(lines):
            mgr.on_line("s0", line, i)
        assert wait_for(lambda s=session: (mgr.poll(), s.pipeline_ready)[1], 20)
    session.end("test")
    assert wait_for(lambda: (mgr.poll(), not session.worker.alive)[1], 20)
    mgr.poll()
    assert len(factory.pipelines) == 6
    assert [ref() for ref in factory.pipelines] == [None] * 6  # no explicit gc here: the manager collected
    assert len(mgr.summaries()) == 5  # 4 summaries kept (history), plus the current, ended session
    assert mgr.counters["memory_releases"] >= 1


@pytest.mark.zenoh
def test_server_flags_bound_sessions_over_zenoh(tmp_path):
    import subprocess
    import sys

    from server_helpers import REPO, ServerProcess, free_port, write_anatomical_chain

    from smarttrack.client.attack_bench import Client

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
            "--max-sessions",
            "0",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "invalid session settings" in r.stderr
    server = ServerProcess(chain, "--max-sessions", "1", "--memory-budget-mib", "512", log_path=tmp_path / "log")
    client = None
    try:
        server.wait_ready()
        client = Client(server.endpoint)
        assert client.streamer("s0").wait_for_server(10)
        client.streamer("s0").publish_header(small_header("m-0"))
        assert client.streamer("s0").wait_configured("m-0", 30)
        client.streamer("s1").publish_header(small_header("m-1"))

        def refused():
            return [ev for _, ev in client.event_log if ev.code == "session_refused"]

        assert wait_for(lambda: refused(), 10), server.log_text()
        (ev,) = refused()
        assert ev.context["bound"] == "max_sessions" and ev.context["limit"] == 1
        assert ev.context["measurement_uid"] == "m-1"
    finally:
        if client is not None:
            client.close()
        assert server.terminate() == 0


@pytest.mark.zenoh
def test_events_of_scanner_ids_beyond_the_bound_share_one_namespace(tmp_path):
    """Refused scanner ids get no publishers of their own: their events go to <prefix>/_server/events."""
    from server_helpers import ServerProcess, write_anatomical_chain

    from smarttrack.client.attack_bench import Client

    server = ServerProcess(write_anatomical_chain(tmp_path), "--max-scanners", "1", log_path=tmp_path / "log")
    client = None
    try:
        server.wait_ready()
        client = Client(server.endpoint)
        assert client.streamer("s0").wait_for_server(10)
        client.streamer("s0").publish_header(small_header("m-0"))
        assert client.streamer("s0").wait_configured("m-0", 30)
        strangers = [f"x{i}" for i in range(3)]
        for scanner in strangers:
            client.streamer(scanner).publish_header(small_header(f"m-{scanner}"))

        def refused():
            return [(key, ev) for key, ev in client.event_log if ev.code == "session_refused"]

        assert wait_for(lambda: len(refused()) == 3, 15), server.log_text()
        assert {key for key, _ in refused()} == {"smart/_server/events"}
        assert sorted(ev.context["scanner"] for _, ev in refused()) == strangers
        assert all(ev.context["bound"] == "max_scanners" for _, ev in refused())
        own = {key for key, ev in client.event_log if ev.code == "session_streaming"}
        assert own == {"smart/s0/events"}
        (status,) = client.streamer("s0").query_status()
        assert status.counters["events_shared_namespace"] >= 3
        assert status.counters["namespaces_refused"] >= 3
    finally:
        if client is not None:
            client.close()
        assert server.terminate() == 0


def test_a_session_is_paced_to_its_real_time_rate_only_while_another_scanner_is_streaming(tmp_path):
    mgr, _ = _manager(PipelineFactory(anatomical_chain(), tmp_path), max_shared_speed=1.5)
    header = small_header("m-0")
    frame_s = header.tr_ms * header.profiles_per_frame * 1e-3
    try:
        assert mgr.on_header("s0", header) is not None
        assert mgr.frame_pace_s("s0", header) == 0.0  # alone: as fast as the CPU allows
        assert mgr.on_header("s1", small_header("m-1")) is not None
        assert mgr.frame_pace_s("s0", header) == pytest.approx(frame_s / 1.5)
        assert mgr.current["s0"].worker.pace_s() == pytest.approx(frame_s / 1.5)  # what its worker asks
        mgr.current["s1"].last_line_perf -= 5.0  # s1 has sent nothing for 5 s: it no longer streams
        assert mgr.frame_pace_s("s0", header) == 0.0
    finally:
        mgr.close()
    off, _ = _manager(PipelineFactory(anatomical_chain(), tmp_path), max_shared_speed=0.0)
    try:
        off.on_header("s0", header)
        off.on_header("s1", small_header("m-1"))
        assert off.frame_pace_s("s0", header) == 0.0
    finally:
        off.close()
    with pytest.raises(ValueError, match="invalid session settings"):
        SessionSettings(max_shared_speed=-1.0)
