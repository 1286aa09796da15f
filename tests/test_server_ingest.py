"""Ingest: decode + validate + hand over; garbage and overflow are counted and reported, never queued."""

from __future__ import annotations

import numpy as np
from server_helpers import synthetic_lines

from smarttrack.protocol.codec import encode
from smarttrack.server.events import EventLog
from smarttrack.server.ingest import UNKNOWN_SCANNER, Ingest
from smarttrack.server.metrics import Counters
from smarttrack.simulation.sequence import small_header


def _ingest(capacity: int = 16) -> Ingest:
    return Ingest("smart", Counters(), EventLog(min_interval_s=0.0), capacity=capacity)


def test_ingest_queues_valid_line_and_header_with_their_scanner():
    ing = _ingest()
    header = small_header("m-1")
    _, line = synthetic_lines(header, 1)[0]
    assert ing.accept("smart/s7/header", encode(header), "header", 5)
    assert ing.accept("smart/s7/lines", encode(line), "lines", 6)
    a, b = ing.fifo.get_nowait(), ing.fifo.get_nowait()
    assert (a.scanner, a.message, a.received_ns) == ("s7", header, 5)
    assert b.scanner == "s7" and b.received_ns == 6
    np.testing.assert_array_equal(b.message.data, line.data)
    assert ing.counters["s7.lines_received"] == 1 and ing.counters["lines_malformed"] == 0


def test_ingest_garbage_is_counted_and_reported_not_queued():
    ing = _ingest()
    header = small_header("m-1")
    bad = [b"\x00\xffnot msgpack", encode(header)]  # bytes, and a header on the lines key
    for payload in bad:
        assert not ing.accept("smart/s1/lines", payload, "lines", 1)
    assert ing.fifo.empty()
    assert ing.counters["lines_malformed"] == 2 and ing.counters["s1.lines_malformed"] == 2
    events = ing.events.drain()
    assert [(s, e.code) for s, e in events] == [("s1", "malformed_line")] * 2
    assert events[1][1].context["field"] == "type"  # names what was wrong


def test_ingest_key_outside_the_namespace_is_a_bad_key_event():
    ing = _ingest()
    header = small_header("m-1")
    assert not ing.accept("other/s1/lines", encode(header), "lines", 1)
    assert ing.counters["bad_keys"] == 1
    ((scanner, event),) = ing.events.drain()
    assert scanner == UNKNOWN_SCANNER and event.code == "bad_key"


def test_ingest_full_fifo_counts_overflow_instead_of_blocking():
    ing = _ingest(capacity=2)
    header = small_header("m-1")
    lines = synthetic_lines(header, 1)[:3]
    results = [ing.accept("smart/s1/lines", encode(line), "lines", 1) for _, line in lines]
    assert results == [True, True, False]
    assert ing.counters["inbound_overflow"] == 1
    assert any(e.code == "inbound_overflow" for _, e in ing.events.drain())
