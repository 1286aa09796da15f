"""EventLog: rate limiting per (scanner, code) that still accounts for every suppressed event."""

from __future__ import annotations

import time

import pytest

from smarttrack.protocol.messages import Event, Level
from smarttrack.server.events import EventLog


def test_event_log_rate_limits_per_scanner_and_code_and_reports_suppressed():
    log = EventLog(min_interval_s=0.2)
    assert log.emit("a", Level.WARNING, "x", "first")
    assert not log.emit("a", Level.WARNING, "x", "again")
    assert not log.emit("a", Level.WARNING, "x", "again")
    assert log.emit("b", Level.WARNING, "x", "other scanner")
    assert log.emit("a", Level.WARNING, "y", "other code")
    time.sleep(0.25)
    assert log.emit("a", Level.WARNING, "x", "after the interval")
    events = log.drain()
    assert [(s, e.code) for s, e in events] == [("a", "x"), ("b", "x"), ("a", "y"), ("a", "x")]
    assert events[-1][1].context["suppressed_since_last"] == 2
    assert log.n_suppressed == 2 and log.drain() == []


def test_event_log_rejects_unknown_level_and_stamps_foreign_events():
    log = EventLog()
    with pytest.raises(ValueError, match="level"):
        log.emit("a", "fatal", "x", "no such level")
    log.add("a", Event(Level.INFO, "stage_note", "from a stage", 0))
    ((_, e),) = log.drain()
    assert e.time_ns > 0


def test_event_log_bounds_long_messages_so_they_still_encode():
    from smarttrack.protocol.codec import decode, encode
    from smarttrack.protocol.limits import MAX_STRING_CHARS

    log = EventLog(min_interval_s=0.0)
    assert log.emit("s0", Level.WARNING, "malformed_line", "x" * (3 * MAX_STRING_CHARS), detail="y" * 10_000)
    log.add("s0", Event(level=Level.ERROR, code="stage", message="z" * (2 * MAX_STRING_CHARS), time_ns=5))
    for _, event in log.drain():
        assert len(event.message) == MAX_STRING_CHARS and event.message.endswith("(truncated)")
        assert decode(encode(event), Event) == event
