"""Session state machine with the real (anatomical-only) pipeline and hand-built line streams, no Zenoh.

Cold starts are staged with :class:`GatedStart`: the real pipeline, configured when the test says so.
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from server_helpers import anatomical_chain, synthetic_lines, wait_for

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.protocol.messages import AcqFlag, Level
from smarttrack.server.events import EventLog
from smarttrack.server.node import pipeline_processor
from smarttrack.server.session import (
    BACKLOG_LINES_PER_POLL,
    SessionManager,
    SessionSettings,
    State,
    line_nbytes,
)
from smarttrack.simulation.sequence import small_header


class Collected:
    """The sink the tests read: every processed frame, per session."""

    def __init__(self):
        self.by_uid: dict[str, list] = {}

    def make_sink(self, session):
        out = self.by_uid.setdefault(session.measurement_uid, [])
        return out.append


def _manager(cache_dir, factory=None, **settings):
    sink = Collected()
    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(
        factory or pipeline_processor(anatomical_chain(), cache_dir),
        sink.make_sink,
        events,
        SessionSettings(**settings),
    )
    return mgr, sink, events


def _feed(mgr, scanner, lines, t0_ns=1_000):
    for i, (_, line) in enumerate(lines):
        mgr.on_line(scanner, line, t0_ns + i)


def _ended(line):
    return dataclasses.replace(line, flags=line.flags | AcqFlag.LAST_IN_MEASUREMENT.bit)


def _codes(events):
    return [e.code for _, e in events.drain()]


def test_session_header_then_lines_processes_every_frame_and_ends(tmp_path):
    mgr, sink, events = _manager(tmp_path, max_queued_frames=16)  # lines arrive at once here: queue them all
    header = small_header("m-a")
    lines = synthetic_lines(header, 5)
    lines[-1] = (lines[-1][0], _ended(lines[-1][1]))
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines)
    assert wait_for(lambda: (mgr.poll(), session.state == State.ENDED and not session.worker.alive)[1], 20)
    done = sink.by_uid["m-a"]
    assert [p.item.frame for p in done] == [0, 1, 2, 3, 4]
    assert all(p.item.complete for p in done)
    image = done[-1].complete().images[0]
    assert image.kind == "anatomical" and image.data.shape == (header.matrix[1], header.matrix[0])
    assert session.end_reason == "last_in_measurement"
    # Every line arrived while the pipeline was configuring, the last one ends the measurement: the session
    # ends while it catches up, and the worker still processes every frame of the backlog.
    drained = [e for _, e in events.drain()]
    codes = [e.code for e in drained]
    assert codes == [
        "session_started",
        "session_configuring",
        "session_catching_up",
        "session_ended",
        "measurement_lines",
    ]
    account = drained[-1].context
    assert account["lines_taken"] == len(lines) == account["lines_expected"] and account["lines_missing"] == 0


def test_session_end_names_the_frames_of_which_no_line_arrived(tmp_path):
    mgr, sink, events = _manager(tmp_path, max_queued_frames=16)
    header = small_header("m-gap")
    lines = synthetic_lines(header, 6)
    lines[-1] = (lines[-1][0], _ended(lines[-1][1]))
    kept = [(t, ln) for t, ln in lines if ln.idx.repetition not in (2, 3)]  # lost before the server
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", kept)
    assert wait_for(lambda: (mgr.poll(), session.state == State.ENDED and not session.worker.alive)[1], 20)
    (account,) = [e for _, e in events.drain() if e.code == "measurement_lines"]
    per_frame = len(lines) // 6
    assert account.level == Level.WARNING and "plane 0 frames 2-3" in account.message
    assert account.context["frames_unseen"] == 2 and account.context["lines_missing"] == 2 * per_frame
    assert account.context["lines_taken"] == len(kept) == account.context["lines_expected"] - 2 * per_frame


def test_session_lines_before_header_are_held_and_tracking_starts_at_next_full_frame(tmp_path):
    mgr, sink, _ = _manager(tmp_path, max_queued_frames=16)
    header = small_header("m-late")
    lines = synthetic_lines(header, 4)
    per_frame = header.profiles_per_frame * header.n_echoes
    joined = lines[per_frame + 5 :]  # joined mid-way through frame 1
    _feed(mgr, "s0", joined[:20])
    assert mgr.state_of("s0") == State.WAITING_FOR_HEADER
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", joined[20:])
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed >= 2)[1], 20)
    session.end("test")
    assert session.worker.join(10)
    assert [p.item.frame for p in sink.by_uid["m-late"]] == [2, 3]
    assert session.counters["lines_before_first_frame"] == per_frame - 5


def test_session_new_measurement_uid_ends_the_old_session_and_reconfigures(tmp_path):
    mgr, sink, events = _manager(tmp_path, max_queued_frames=16)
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


def test_session_lines_that_contradict_the_header_are_counted_and_tracking_goes_on(tmp_path):
    mgr, sink, events = _manager(tmp_path, max_queued_frames=16)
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


def test_session_header_the_pipeline_cannot_serve_fails_with_an_event(tmp_path):
    mgr, _, events = _manager(tmp_path)
    header = small_header("m-tiny", matrix=(4, 4), fov_mm=(4.8, 4.8), n_samples=8, sample_time_us=144.0)
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", synthetic_lines(header, 1))
    assert wait_for(lambda: (mgr.poll(), session.state == State.FAILED)[1], 20)
    codes = _codes(events)
    assert "configure_failed" in codes
    assert session.summary()["failure"] and "matrix" in session.summary()["failure"]


def test_session_stalled_stream_completes_the_open_frame_after_idle_flush(tmp_path):
    mgr, sink, _ = _manager(tmp_path, idle_flush_s=0.2, max_queued_frames=16)
    header = small_header("m-stall")
    lines = synthetic_lines(header, 2)
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines[:-3])  # the last frame stops three lines short
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == 2)[1], 20)
    assert sink.by_uid["m-stall"][-1].item.lines_missing == 3
    mgr.close()


class GatedStart:
    """The real anatomical pipeline, configured only once the test opens the gate: a cold start, whose
    template simulation takes seconds, at the moment the test chooses."""

    def __init__(self, cache_dir):
        self.factory = pipeline_processor(anatomical_chain(), cache_dir)
        self.gate = threading.Event()

    def estimate(self, header):
        return self.factory.estimate(header)

    def __call__(self, header):
        assert self.gate.wait(20), "the test never let the pipeline configure"
        return self.factory(header)


def _events(events):
    return [e for _, e in events.drain()]


def _session_codes(evs):
    lifecycle = {"session_started", "session_configuring", "session_catching_up", "session_streaming", "session_ended"}
    return [e.code for e in evs if e.code in lifecycle]


def test_session_cold_start_processes_the_whole_backlog_in_order_then_streams(tmp_path):
    start = GatedStart(tmp_path)
    mgr, sink, events = _manager(tmp_path, start, max_queued_frames=1)
    header = small_header("m-cold")
    per_frame = header.profiles_per_frame * header.n_echoes
    lines = synthetic_lines(header, 12)
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines[: 10 * per_frame])  # ten frames arrive while the pipeline configures
    mgr.poll()
    assert session.state == State.CONFIGURING and len(session.backlog) == 10 * per_frame
    assert session.summary()["backlog_lines"] == 10 * per_frame
    start.gate.set()
    assert wait_for(lambda: (mgr.poll(), session.state != State.CONFIGURING)[1], 20)
    # The scanner goes on meanwhile, a frame per frame time: behind the backlog while it lasts, then live (a
    # burst of two frames into the one-frame queue after the catch-up would be latest-frame-wins, by design).
    for f in (10, 11):
        _feed(mgr, "s0", lines[f * per_frame : (f + 1) * per_frame], t0_ns=10**6 * f)
        assert wait_for(lambda f=f: (mgr.poll(), session.worker.n_processed == f + 1)[1], 20)
    assert wait_for(lambda: (mgr.poll(), session.state == State.STREAMING)[1], 20)
    assert [p.item.frame for p in sink.by_uid["m-cold"]] == list(range(12))  # in order, none dropped
    assert session.worker.queue.n_dropped == 0 and not session.worker.queue.catching_up
    evs = _events(events)
    assert _session_codes(evs) == ["session_started", "session_configuring", "session_catching_up", "session_streaming"]
    by_code = {e.code: e for e in evs}
    assert by_code["session_configuring"].context["estimate_s"] > 0
    assert by_code["session_configuring"].context["templates"] == "none"  # the anatomical chain has none
    assert by_code["session_catching_up"].context["frames"] == 10
    summary = session.summary()
    assert summary["catch_up_frames"] == 10 and summary["catch_up_s"] >= 0 and summary["configure_s"] > 0
    mgr.close()


def test_session_lines_during_catch_up_queue_behind_the_backlog(tmp_path):
    start = GatedStart(tmp_path)
    mgr, sink, _ = _manager(tmp_path, start, max_queued_frames=1)
    header = small_header("m-behind")
    per_frame = header.profiles_per_frame * header.n_echoes
    n_backlog = BACKLOG_LINES_PER_POLL // per_frame + 8  # more than one dispatcher pass assembles
    lines = synthetic_lines(header, n_backlog + 3)
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines[: n_backlog * per_frame])
    start.gate.set()
    assert wait_for(lambda: session.pipeline_ready, 20)
    mgr.poll()  # configured: catching up, one pass of the backlog assembled
    assert session.state == State.CATCHING_UP and 0 < len(session.backlog) < n_backlog * per_frame
    held = len(session.backlog)
    _feed(mgr, "s0", lines[n_backlog * per_frame :], t0_ns=10**6)
    assert len(session.backlog) == held + 3 * per_frame  # behind the backlog, not around it
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == n_backlog + 3)[1], 30)
    assert [p.item.frame for p in sink.by_uid["m-behind"]] == list(range(n_backlog + 3))
    assert session.worker.queue.n_dropped == 0
    mgr.close()


def test_session_backlog_is_bounded_in_bytes_and_counts_what_it_discards(tmp_path):
    start = GatedStart(tmp_path)
    mgr, sink, events = _manager(tmp_path, start, max_buffered_mib=0.1)
    header = small_header("m-full")
    lines = synthetic_lines(header, 4)
    size = line_nbytes(lines[0][1])
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines)
    fits = int(0.1 * 2**20) // size
    assert len(session.backlog) == fits and session.backlog.nbytes <= 0.1 * 2**20
    assert session.counters["lines_dropped_configuring"] == len(lines) - fits
    full = [e for e in _events(events) if e.code == "configure_buffer_full"]
    assert full and full[0].context["lines_dropped"] >= 1
    start.gate.set()
    # The newest lines were kept; tracking starts at the first full frame among them.
    assert wait_for(lambda: (mgr.poll(), session.state == State.STREAMING)[1], 20)
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed >= 1)[1], 20)
    assert sink.by_uid["m-full"][-1].item.frame == 3
    mgr.close()


def test_session_header_without_tick_is_reported_when_it_starts(tmp_path):
    mgr, _, events = _manager(tmp_path)
    header = small_header("m-notick", tick_us=None)
    mgr.on_header("s0", header)
    unknown = [e for e in _events(events) if e.code == "tick_unknown"]
    assert len(unknown) == 1 and unknown[0].level == "warning" and "TR" in unknown[0].message
    assert mgr.current["s0"].summary()["tick_us"] is None
    mgr.close()


def _assembler_takes_notes(header) -> bool:
    assembler = FrameAssembler(header)
    return hasattr(assembler, "take_notes") or hasattr(assembler, "notes")


def _tick_stream(tick_us: float, n_frames: int):
    timed = small_header("m-tick", tick_us=tick_us)
    return timed, synthetic_lines(timed, n_frames)


@pytest.mark.skipif(
    not _assembler_takes_notes(small_header()),
    reason="FrameAssembler has no tick notes yet (pipelines/assembly.py, tick inference)",
)
def test_session_turns_the_assemblers_tick_notes_into_events(tmp_path):
    mgr, sink, events = _manager(tmp_path, max_queued_frames=16)
    timed, lines = _tick_stream(2500.0, 3)  # stamps in 2.5 ms ticks
    session = mgr.on_header("s0", dataclasses.replace(timed, tick_us=None))
    _feed(mgr, "s0", lines)
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == 3)[1], 20)
    inferred = [e for e in _events(events) if e.code == "tick_inferred"]
    assert inferred and abs(inferred[0].context["tick_us"] - 2500.0) < 250.0
    assert session.summary()["tick_us"] == pytest.approx(2500.0, rel=0.1)
    mgr.close()
    # A declared tick that the stamps contradict (25x off) is an event, not a silent time base.
    mgr, _, events = _manager(tmp_path, max_queued_frames=16)
    session = mgr.on_header("s0", dataclasses.replace(timed, tick_us=100.0))
    _feed(mgr, "s0", lines)
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == 3)[1], 20)
    assert [e for e in _events(events) if e.code == "tick_mismatch"]
    mgr.close()


def _shuffled_within_frames(lines, per_frame, seed):
    """Each frame's lines in a random order, flags on their original lines, at the original times."""
    rng = np.random.default_rng(seed)
    out = []
    for f in range(0, len(lines), per_frame):
        chunk = lines[f : f + per_frame]
        out += [(chunk[k][0], chunk[i][1]) for k, i in enumerate(rng.permutation(len(chunk)))]
    return out


def test_session_joining_a_shuffled_stream_mid_frame_starts_at_the_next_whole_frame(tmp_path):
    mgr, sink, _ = _manager(tmp_path, max_queued_frames=16)
    header = small_header("m-join-shuffled")
    per_frame = header.profiles_per_frame * header.n_echoes
    lines = _shuffled_within_frames(synthetic_lines(header, 4), per_frame, seed=2)
    joined = lines[per_frame + 5 :]  # joined mid-way through frame 1: the frame-start line may be anywhere
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", joined)
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed >= 2)[1], 20)
    session.end("test")
    assert session.worker.join(10)
    done = sink.by_uid["m-join-shuffled"]
    assert [p.item.frame for p in done] == [2, 3] and all(p.item.complete for p in done)
    assert session.counters["lines_before_first_frame"] == per_frame - 5


def test_session_shuffled_stream_uses_every_line_and_ends_after_its_last_frame(tmp_path):
    mgr, sink, events = _manager(tmp_path, max_queued_frames=16)
    header = small_header("m-shuffled")
    per_frame = header.profiles_per_frame * header.n_echoes
    lines = synthetic_lines(header, 4)
    lines[-1] = (lines[-1][0], _ended(lines[-1][1]))
    lines = _shuffled_within_frames(lines, per_frame, seed=3)
    assert not lines[-1][1].has(AcqFlag.LAST_IN_MEASUREMENT)  # the end flag arrives before the frame's last line
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines)
    assert wait_for(lambda: (mgr.poll(), session.state == State.ENDED and not session.worker.alive)[1], 20)
    done = sink.by_uid["m-shuffled"]
    assert [p.item.frame for p in done] == [0, 1, 2, 3] and all(p.item.complete for p in done)
    assert session.end_reason == "last_in_measurement" and session.counters["lines_while_ended"] == 0
    summary = session.summary()["counters"]
    assert summary["assembler_lines_accepted"] == 4 * per_frame and "assembler_lines_stale" not in summary
    assert "line_rejected" not in _codes(events)


def test_session_line_late_for_a_processed_frame_is_an_event_and_not_used(tmp_path):
    mgr, sink, events = _manager(tmp_path, max_queued_frames=16)
    header = small_header("m-late-line")
    per_frame = header.profiles_per_frame * header.n_echoes
    lines = synthetic_lines(header, 3)
    straggler = lines.pop(per_frame + 4)  # a line of frame 1, arriving after frame 2 ...
    lines.append(straggler)
    lines.append(lines[3])  # ... and a copy of a line frame 0 had
    session = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines)
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == 3)[1], 20)
    assert [(p.item.frame, p.item.lines_missing) for p in sink.by_uid["m-late-line"]] == [(0, 0), (1, 1), (2, 0)]
    evs = _events(events)
    (late,) = [e for e in evs if e.code == "line_late"]
    assert late.context["repetition"] == 1 and late.context["field"] == "idx.repetition"
    (resent,) = [e for e in evs if e.code == "line_rejected"]
    assert "resent" in resent.message and resent.context["repetition"] == 0
    counters = session.summary()["counters"]
    assert counters["assembler_lines_stale"] == 2 and counters["assembler_lines_late"] == 1
    mgr.close()


class SessionSink:
    """Processed frames per session: a bridged header change runs two sessions of one measurement_uid."""

    def __init__(self):
        self.by_session: dict[int, list] = {}

    def make_sink(self, session):
        return self.by_session.setdefault(id(session), []).append

    def frames(self, session) -> list[int]:
        return [p.item.frame for p in self.by_session.get(id(session), [])]


def test_bridgeable_changes_are_contrast_only():
    from smarttrack.server.session import BRIDGE_MAX_TE_CHANGE_MS, bridgeable_changes

    h = small_header("m-b")
    te = dataclasses.replace(h, te_ms=tuple(t + 0.05 for t in h.te_ms))
    assert bridgeable_changes(h, te) == ("te_ms",)
    assert bridgeable_changes(h, dataclasses.replace(te, flip_angle_deg=h.flip_angle_deg + 5)) == (
        "te_ms",
        "flip_angle_deg",
    )
    assert bridgeable_changes(h, h) == ()
    far = dataclasses.replace(h, te_ms=tuple(t + 2 * BRIDGE_MAX_TE_CHANGE_MS for t in h.te_ms))
    for other in (
        far,
        dataclasses.replace(te, measurement_uid="m-other"),
        dataclasses.replace(te, fov_mm=(h.fov_mm[0] + 10, h.fov_mm[1])),
        dataclasses.replace(te, n_coils=h.n_coils + 1),
        dataclasses.replace(te, tr_ms=h.tr_ms + 1),
        dataclasses.replace(te, te_ms=h.te_ms[:-1]),
    ):
        assert bridgeable_changes(h, other) is None


def test_a_changed_header_is_bridged_by_the_running_pipeline_until_its_own_is_configured(tmp_path):
    start = GatedStart(tmp_path)
    sink = SessionSink()
    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(start, sink.make_sink, events, SessionSettings(max_queued_frames=16))
    header = small_header("m-bridge")
    changed = dataclasses.replace(header, te_ms=tuple(t + 0.05 for t in header.te_ms))
    per_frame = header.profiles_per_frame * header.n_echoes
    lines = synthetic_lines(header, 10)
    start.gate.set()
    old = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines[: 2 * per_frame])
    assert wait_for(lambda: (mgr.poll(), old.worker.n_processed == 2)[1], 20)
    start.gate.clear()  # the new header's pipeline configures only when the test says (a cold cache)
    new = mgr.on_header("s0", changed)
    assert mgr.current["s0"] is new and new.state == State.CONFIGURING and old.state == State.STREAMING
    for f in range(2, 6):  # four frames while the new pipeline configures: the old one poses them
        _feed(mgr, "s0", lines[f * per_frame : (f + 1) * per_frame], t0_ns=10**6 * f)
        mgr.poll()
    assert wait_for(lambda: (mgr.poll(), old.worker.n_processed == 6)[1], 20)
    assert len(new.backlog) == 0 and new.counters["lines_bridged"] == 4 * per_frame
    start.gate.set()
    assert wait_for(lambda: (mgr.poll(), new.state == State.STREAMING)[1], 20)
    assert old.state == State.ENDED and old.end_reason == "header_changed" and not old.worker.alive
    for f in range(6, 10):
        _feed(mgr, "s0", lines[f * per_frame : (f + 1) * per_frame], t0_ns=10**6 * f)
        mgr.poll()
    assert wait_for(lambda: (mgr.poll(), new.worker.n_processed == 4)[1], 20)
    # Every frame posed once: by the old pipeline up to the handover, by the new one after it.
    assert sink.frames(old) == list(range(6)) and sink.frames(new) == list(range(6, 10))
    # The frames of the new header that the old pipeline posed are marked bridged (their PoseFrame says so).
    assert [p.item.bridged for p in sink.by_session[id(old)]] == [False] * 2 + [True] * 4
    assert not any(p.item.bridged for p in sink.by_session[id(new)])
    evs = _events(events)
    codes = [e.code for e in evs]
    assert codes.count("session_bridged") == 1 and codes.count("session_handed_over") == 1
    bridged = next(e for e in evs if e.code == "session_bridged")
    assert bridged.context["changed"] == "te_ms" and bridged.context["te_ms_after"].startswith(f"{changed.te_ms[0]:g}")
    handed = next(e for e in evs if e.code == "session_handed_over")
    assert handed.context["frames_bridged"] == 4 and handed.context["lines_bridged"] == 4 * per_frame
    assert new.counters["frames_bridged"] == 4 and new.counters["sessions_bridged"] == 1
    assert "lines_dropped_configuring" not in new.counters.snapshot()
    mgr.close()


def test_a_header_change_of_the_reconstruction_waits_for_its_pipeline(tmp_path):
    start = GatedStart(tmp_path)
    sink = SessionSink()
    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(start, sink.make_sink, events, SessionSettings(max_queued_frames=16))
    header = small_header("m-nobridge")
    changed = dataclasses.replace(header, fov_mm=(header.fov_mm[0] + 10, header.fov_mm[1]))
    per_frame = header.profiles_per_frame * header.n_echoes
    lines = synthetic_lines(header, 4)
    start.gate.set()
    old = mgr.on_header("s0", header)
    _feed(mgr, "s0", lines[:per_frame])
    assert wait_for(lambda: (mgr.poll(), old.worker.n_processed == 1)[1], 20)
    start.gate.clear()
    new = mgr.on_header("s0", changed)
    assert old.state == State.ENDED and old.end_reason == "header_changed"
    _feed(mgr, "s0", lines[per_frame:], t0_ns=10**6)
    assert len(new.backlog) == 3 * per_frame and "lines_bridged" not in new.counters.snapshot()
    start.gate.set()
    assert wait_for(lambda: (mgr.poll(), new.worker.n_processed == 3)[1], 20)
    assert sink.frames(old) == [0] and sink.frames(new) == [1, 2, 3]
    assert "session_bridged" not in _codes(events)
    mgr.close()


def test_a_frame_with_too_few_profiles_is_counted_and_not_processed(tmp_path):
    mgr, sink, events = _manager(tmp_path, idle_flush_s=0.05, min_frame_profiles_fraction=0.5)
    header = small_header("m-sparse")
    per_frame = header.profiles_per_frame * header.n_echoes
    minimum = SessionSettings(min_frame_profiles_fraction=0.5).min_frame_profiles(header)
    assert minimum == header.profiles_per_frame // 2
    assert SessionSettings(min_frame_profiles_fraction=0.0).min_frame_profiles(header) == 2  # the tracker's floor
    lines = synthetic_lines(header, 4)
    session = mgr.on_header("s0", header)
    assert wait_for(lambda: (mgr.poll(), session.state == State.STREAMING)[1], 20)
    _feed(mgr, "s0", lines[:per_frame])  # frame 0 whole
    # frame 1: every echo of one profile fewer than the minimum, then the stream stalls (the idle flush)
    _feed(mgr, "s0", lines[per_frame : per_frame + (minimum - 1) * header.n_echoes], t0_ns=10**6)
    assert wait_for(lambda: (mgr.poll(), session.counters["frames_too_sparse"] == 1)[1], 20)
    # frame 2 with exactly the minimum is processed (lines missing, said as before)
    _feed(mgr, "s0", lines[2 * per_frame : 2 * per_frame + minimum * header.n_echoes], t0_ns=2 * 10**6)
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == 2)[1], 20)
    assert [p.item.frame for p in sink.by_uid["m-sparse"]] == [0, 2]
    evs = _events(events)
    sparse = [e for e in evs if e.code == "frame_too_sparse"]
    assert len(sparse) == 1 and sparse[0].context["frame"] == 1
    assert sparse[0].context["profiles"] == minimum - 1 and sparse[0].context["min_profiles"] == minimum
    assert sparse[0].context["lines_received"] == (minimum - 1) * header.n_echoes
    assert [e.context["frame"] for e in evs if e.code == "lines_missing"] == [2]
    assert not [e for e in evs if e.code in ("frame_failed", "stage_failed")]
    assert session.summary()["counters"]["frames_too_sparse"] == 1
    mgr.close()


@pytest.mark.slow  # the templates of both headers are simulated (a cold cache): 20-60 s on a loaded machine
def test_a_bridged_header_change_keeps_tracking_and_identities_with_a_cold_template_cache(tmp_path):
    """The shipped spheres chain, the small protocol: TE + 0.05 ms at frame 8, whose templates are not
    cached; the old pipeline poses every frame while the new one configures (a frame a second, so that
    any configure time up to 40 s is bridged), then the new one takes over with the tracker's state."""
    from pathlib import Path

    from smarttrack.pipelines.chain import load_chain
    from smarttrack.pipelines.evaluation import evaluate_integrity
    from smarttrack.pipelines.replay import pose_record
    from smarttrack.pipelines.result import pose_frame
    from smarttrack.server.configure import PipelineFactory
    from smarttrack.simulation.scenarios import SCENARIOS, make_scenario

    n_frames = 60
    chain = load_chain(str(Path(__file__).resolve().parents[1] / "configs" / "spheres.toml"))
    sc = make_scenario(
        "spheres-linear",
        n_frames=n_frames,
        seed=2,
        header=small_header("m-te", planes=SCENARIOS["spheres-linear"].planes),
    )
    header = sc.header
    changed = dataclasses.replace(header, te_ms=tuple(t + 0.05 for t in header.te_ms))
    lines = [line for _, line in sc.lines()]
    per_frame = header.profiles_per_frame * header.n_echoes
    sink = SessionSink()
    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(
        PipelineFactory(chain, tmp_path / "cache"), sink.make_sink, events, SessionSettings(max_queued_frames=64)
    )

    def feed(frames):
        for f in frames:
            for i, line in enumerate(lines[f * per_frame : (f + 1) * per_frame]):
                mgr.on_line("s0", line, 10**9 * f + i)
            mgr.poll()

    def feed_paced(frames, worker):
        # A frame once the previous one is processed, as a scanner's pace allows: fed all at once, a slow
        # machine's worker falls behind and drops frames by latest-frame-wins, which is not what this tests.
        for f in frames:
            done = worker.n_processed
            feed([f])
            assert wait_for(lambda done=done: (mgr.poll(), worker.n_processed > done)[1], 30), f"frame {f} unprocessed"

    old = mgr.on_header("s0", header)
    assert wait_for(lambda: (mgr.poll(), old.state == State.STREAMING)[1], 120)
    feed_paced(range(8), old.worker)
    assert old.worker.n_processed == 8
    new = mgr.on_header("s0", changed)
    f = 8
    while new.state == State.CONFIGURING and f < n_frames - 10:
        feed([f])
        f += 1
        wait_for(lambda: (mgr.poll(), new.state != State.CONFIGURING)[1], 1.0)
    assert wait_for(lambda: (mgr.poll(), new.state == State.STREAMING)[1], 60)
    feed_paced(range(f, n_frames), new.worker)
    mgr.close()
    evs = _events(events)
    configuring = [e for e in evs if e.code == "session_configuring"]
    assert [e.context["templates"] for e in configuring] == ["miss", "miss"]  # a cold cache for each header
    handed = [e for e in evs if e.code == "session_handed_over"]
    assert len(handed) == 1
    # The last frame fed while the loop saw the new session configuring went to the old one, or (when it
    # became ready between the loop's look and the frame's lines) to the new one: either way, exactly once.
    handed_over_at = 8 + handed[0].context["frames_bridged"]
    assert handed_over_at in (f - 1, f)
    assert new.worker.n_processed == n_frames - handed_over_at
    # Every frame posed once: by the old pipeline up to the handover, by the new one after it.
    assert sink.frames(old) == list(range(handed_over_at))
    assert sink.frames(new) == list(range(handed_over_at, n_frames))
    processed = sink.by_session[id(old)] + sink.by_session[id(new)]
    first_new = sink.by_session[id(new)][0].result
    new_codes = [e.code for e in first_new.events]
    assert "tracking_resumed" in new_codes and "tracking_initialized" not in new_codes
    last_old = sink.by_session[id(old)][-1].result
    assert len(first_new.poses) == len(last_old.poses) == 5  # no re-initialization
    codes = [e.code for p in processed for e in p.complete().events]
    assert {d.id for d in first_new.poses} == {d.id for d in last_old.poses} or "identity_reset" in codes
    ig = evaluate_integrity(sc.truth, [pose_record(pose_frame(p.item, p.result)) for p in processed], codes)
    assert ig.silent_swaps == 0 and ig.tracking_off == 0, ig.text()


def test_a_plane_moved_mid_measurement_keeps_the_session_and_its_tracks(tmp_path):
    """The small spheres stream; at frame 10 the scanner moves the coronal plane 3 mm along read and 2 mm
    through-plane and sends the header again with the moved plane: the same session goes on (no
    reconfiguration), the frames map through the plane their lines carry, and the five tracks keep their ids
    and their accuracy."""
    from pathlib import Path

    from smarttrack.forward.spins import SimulationGrid
    from smarttrack.pipelines.chain import parse_chain, read_chain_data
    from smarttrack.server.configure import PipelineFactory
    from smarttrack.simulation.scenarios import make_scenario

    n_frames, moved_at = 24, 10
    data = read_chain_data(Path(__file__).resolve().parents[1] / "configs" / "spheres.toml")
    data["template"]["spacing_mm"] = 0.3  # coarser templates and stream than shipped: a quarter of the time
    chain = parse_chain(data, "spheres-coarse.toml")
    grid = SimulationGrid(spacing_mm=0.4, box_mm=(12.0, 12.0))
    sc = make_scenario("spheres-linear", n_frames=n_frames, seed=5, header=small_header("m-move"), grid=grid)
    header = sc.header
    moved = dataclasses.replace(header.planes[0], position_mm=(3.0, 2.0, 0.0))
    sc.simulator.request_plane(0, moved, latency_frames=moved_at)
    lines = [line for _, line in sc.lines()]
    assert lines[-1].position == moved.position_mm
    per_frame = header.profiles_per_frame * header.n_echoes
    sink = SessionSink()
    events = EventLog(min_interval_s=0.0)
    mgr = SessionManager(
        PipelineFactory(chain, tmp_path / "cache"), sink.make_sink, events, SessionSettings(max_queued_frames=64)
    )
    session = mgr.on_header("s0", header)
    assert wait_for(lambda: (mgr.poll(), session.state == State.STREAMING)[1], 120)
    for f in range(n_frames):
        if f == moved_at:
            assert mgr.on_header("s0", dataclasses.replace(header, planes=(moved,))) is None
        for i, line in enumerate(lines[f * per_frame : (f + 1) * per_frame]):
            mgr.on_line("s0", line, 10**9 * f + i)
        mgr.poll()
    assert wait_for(lambda: (mgr.poll(), session.worker.n_processed == n_frames)[1], 60)
    mgr.close()
    assert mgr.current["s0"] is session and mgr.counters["sessions_started"] == 1
    assert mgr.counters["headers_planes_moved"] == 1
    evs = _events(events)
    assert [e.context["planes"] for e in evs if e.code == "header_planes_moved"] == ["0"]
    done = sink.by_session[id(session)]
    assert [p.item.frame for p in done] == list(range(n_frames))
    assert [p.item.geometry for p in done] == [header.planes[0]] * moved_at + [moved] * (n_frames - moved_at)
    assert done[-1].complete().images[0].geometry == moved
    ids = {tuple(sorted(d.id for d in p.result.poses)) for p in done}
    assert len(ids) == 1 and len(next(iter(ids))) == 5  # initialized once, the same five tracks throughout
    codes = {e.code for p in done for e in p.complete().events}
    assert sum(e.code == "tracking_initialized" for p in done for e in p.complete().events) == 1
    assert not codes & {"identity_reset", "track_lost", "track_diverged"}, codes
    # Accuracy after the move, in-plane (x, z of the coronal plane): each track on its nearest true marker.
    for p in done[moved_at:]:
        true = sc.truth.position_at(p.item.time_s)
        for d in p.result.poses:
            err = np.linalg.norm(np.subtract(d.position_mm, true)[:, [0, 2]], axis=1)  # y: not measured
            assert err.min() < 1.0, (p.item.frame, d.id, err.min())
