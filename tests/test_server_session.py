"""Session state machine with the real (anatomical-only) pipeline and hand-built line streams, no Zenoh."""

from __future__ import annotations

import dataclasses

import numpy as np
from server_helpers import anatomical_chain, synthetic_lines, wait_for

from smarttrack.protocol.messages import AcqFlag
from smarttrack.server.events import EventLog
from smarttrack.server.node import pipeline_processor
from smarttrack.server.session import SessionManager, SessionSettings, State
from smarttrack.simulation.sequence import small_header


class Collected:
    """The sink the tests read: every processed frame, per session."""

    def __init__(self):
        self.by_uid: dict[str, list] = {}

    def make_sink(self, session):
        out = self.by_uid.setdefault(session.measurement_uid, [])
        return out.append


def _manager(**settings):
    sink = Collected()
    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(pipeline_processor(anatomical_chain()), sink.make_sink, events,
                         SessionSettings(**settings))
    return mgr, sink, events


def _feed(mgr, scanner, lines, t0_ns=1_000):
    for i, (_, line) in enumerate(lines):
        mgr.on_line(scanner, line, t0_ns + i)


def _ended(line):
    return dataclasses.replace(line, flags=line.flags | AcqFlag.LAST_IN_MEASUREMENT.bit)


def _codes(events):
    return [e.code for _, e in events.drain()]


def test_session_header_then_lines_processes_every_frame_and_ends():
    mgr, sink, events = _manager(max_queued_frames=16)  # lines arrive at once here: queue them all
    header = small_header("m-a")
    lines = synthetic_lines(header, 5)
    lines[-1] = (lines[-1][0], _ended(lines[-1][1]))
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines)
    assert wait_for(lambda: (mgr.poll(), session.state == State.ENDED and not session.worker.alive)[1], 20)
    done = sink.by_uid["m-a"]
    assert [p.item.frame for p in done] == [0, 1, 2, 3, 4]
    assert all(p.item.complete for p in done)
    image = done[-1].result.images[0]
    assert image.kind == "anatomical" and image.data.shape == (header.matrix[1], header.matrix[0])
    assert session.end_reason == "last_in_measurement"
    codes = _codes(events)
    assert codes[0] == "session_started" and "session_streaming" in codes and codes[-1] == "session_ended"


def test_session_lines_before_header_are_held_and_tracking_starts_at_next_full_frame():
    mgr, sink, _ = _manager(max_queued_frames=16)
    header = small_header("m-late")
    lines = synthetic_lines(header, 4)
    per_frame = header.profiles_per_frame * header.n_echoes
    joined = lines[per_frame + 5:]  # joined mid-way through frame 1
    _feed(mgr, "s0", joined[:20])
    assert mgr.state_of("s0") == State.WAITING_FOR_HEADER
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", joined[20:])
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed >= 2)[1], 20)
    session.end("test")
    assert session.worker.join(10)
    assert [p.item.frame for p in sink.by_uid["m-late"]] == [2, 3]
    assert session.counters["lines_before_first_frame"] == per_frame - 5


def test_session_new_measurement_uid_ends_the_old_session_and_reconfigures():
    mgr, sink, events = _manager(max_queued_frames=16)
    first, second = small_header("m-1"), small_header("m-2")
    s1 = mgr.on_header("s0", first)
    _feed(mgr, "s0", synthetic_lines(first, 2))
    assert wait_for(lambda: (mgr.poll(), s1.worker.n_processed == 2)[1], 20)
    s2 = mgr.on_header("s0", second)
    assert s1.state == State.ENDED and s1.end_reason == "new_measurement"
    assert mgr.on_header("s0", second) is None  # the same header again is not a new session
    _feed(mgr, "s0", synthetic_lines(second, 2, seed=1))
    assert wait_for(lambda: (mgr.poll(), s2.worker.n_processed == 2)[1], 20)
    assert len(sink.by_uid["m-1"]) == 2 and len(sink.by_uid["m-2"]) == 2
    assert mgr.counters["headers_repeated"] == 1 and mgr.counters["sessions_started"] == 2
    mgr.close()
    assert not s2.worker.alive
    assert "session_ended" in _codes(events)


def test_session_lines_that_contradict_the_header_are_counted_and_tracking_goes_on():
    mgr, sink, events = _manager(max_queued_frames=16)
    header = small_header("m-bad")
    lines = synthetic_lines(header, 3)
    t, victim = lines[10]
    lines.insert(11, (t, dataclasses.replace(victim, data=np.zeros((3, header.n_samples), np.complex64))))
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines)
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == 3)[1], 20)
    assert session.assembler.counters["lines_rejected"] == 1
    assert "line_rejected" in _codes(events)
    mgr.close()


def test_session_header_the_pipeline_cannot_serve_fails_with_an_event():
    mgr, _, events = _manager()
    header = small_header("m-tiny", matrix=(4, 4), fov_mm=(4.8, 4.8), n_samples=8, sample_time_us=144.0)
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", synthetic_lines(header, 1))
    assert wait_for(lambda: (mgr.poll(), session.state == State.FAILED)[1], 20)
    codes = _codes(events)
    assert "configure_failed" in codes
    assert session.summary()["failure"] and "matrix" in session.summary()["failure"]


def test_session_stalled_stream_completes_the_open_frame_after_idle_flush():
    mgr, sink, _ = _manager(idle_flush_s=0.2, max_queued_frames=16)
    header = small_header("m-stall")
    lines = synthetic_lines(header, 2)
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines[:-3])  # the last frame stops three lines short
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == 2)[1], 20)
    assert sink.by_uid["m-stall"][-1].item.lines_missing == 3
    mgr.close()
