"""The scanner side's functional core: frame limits, looping as one measurement, pacing; no Zenoh."""

from __future__ import annotations

import os

import numpy as np
import pytest
from server_helpers import synthetic_lines

from smarttrack.client.report import end_to_end_latency_ms, read_rss_kb, rss_growth
from smarttrack.client.streamer import LineSource, limit_frames, loop_period_repetitions, looped
from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.protocol.consistency import check_line
from smarttrack.protocol.messages import AcqFlag
from smarttrack.simulation.sequence import small_header


def _source(n_frames: int) -> LineSource:
    header = small_header("m-loop")
    return LineSource(header, synthetic_lines(header, n_frames), name="synthetic")


def test_limit_frames_keeps_whole_frames_and_marks_the_end():
    src = limit_frames(_source(5), 3)
    assert {ln.idx.repetition for _, ln in src.lines} == {0, 1, 2}
    assert src.lines[-1][1].has(AcqFlag.LAST_IN_MEASUREMENT)
    assert not any(ln.has(AcqFlag.LAST_IN_MEASUREMENT) for _, ln in src.lines[:-1])
    with pytest.raises(ValueError, match="frames"):
        limit_frames(src, 0)


def test_looped_stream_is_one_valid_measurement_with_continuing_counters():
    src = limit_frames(_source(5), 5)  # 5 frames, acceleration 8: a loop period of 8 repetitions
    assert loop_period_repetitions(src) == 8
    out = list(looped(src, 3))
    assert len(out) == 3 * len(src.lines)
    times = np.array([t for t, _ in out])
    assert np.all(np.diff(times) > 0)  # time keeps running across loops
    reps = sorted({ln.idx.repetition for _, ln in out})
    assert reps == [0, 1, 2, 3, 4, 8, 9, 10, 11, 12, 16, 17, 18, 19, 20]
    ends = [i for i, (_, ln) in enumerate(out) if ln.has(AcqFlag.LAST_IN_MEASUREMENT)]
    assert ends == [len(out) - 1]
    stamps = [ln.acquisition_time_stamp for _, ln in out]
    assert stamps == sorted(stamps)
    asm = FrameAssembler(src.header)  # every shifted line still fits its header and completes its frame
    frames = []
    for _, ln in out:
        check_line(ln, src.header)
        frames += asm.add(ln, 0)
    assert [f.frame for f in frames] == reps and all(f.complete for f in frames)
    np.testing.assert_array_equal(out[len(src.lines)][1].data, src.lines[0][1].data)


def test_looped_forever_keeps_going():
    src = _source(1)
    it = looped(src, None)
    n = 5 * len(src.lines)
    got = [next(it) for _ in range(n)]
    assert got[-1][1].idx.repetition == 4 * loop_period_repetitions(src)


def test_report_reads_rss_and_growth_and_latency():
    assert read_rss_kb(os.getpid()) > 1000
    assert read_rss_kb(2**22 + 12345) is None
    samples = [(float(t), 100_000 + (t >= 10) * 1000) for t in range(20)]
    g = rss_growth(samples, warmup_s=5)
    assert g["rss_warm_kb"] == 100_000 and g["rss_end_kb"] == 101_000 and g["growth_pct"] == pytest.approx(1.0)
    assert end_to_end_latency_ms([], {}).size == 0


def test_stamps_give_the_tick_of_a_header_without_one_and_looping_uses_it():
    import dataclasses

    from smarttrack.client.streamer import stamps_tick_us

    timed = small_header("no-tick", tick_us=2500.0)  # stamps in 2.5 ms ticks, coarser than TR
    lines = synthetic_lines(timed, 2)
    untimed = dataclasses.replace(timed, tick_us=None)
    tick = stamps_tick_us(untimed, [ln for _, ln in lines], "test")
    assert tick == pytest.approx(2500.0, rel=0.05)
    with pytest.raises(ValueError, match="no tick_us"):
        stamps_tick_us(untimed, [ln for _, ln in lines[:8]], "test")  # two TRs only
    source = LineSource(untimed, lines, name="no-tick", stamp_tick_us=tick)
    second = [ln for _, ln in looped(source, 2)][len(lines)]
    shift = second.acquisition_time_stamp - lines[0][1].acquisition_time_stamp
    assert shift * tick * 1e-6 == pytest.approx(source.duration_s, rel=0.05)


def test_looped_as_new_measurements_starts_each_loop_with_its_own_header():
    from smarttrack.client.streamer import loop_uid
    from smarttrack.protocol.messages import SequenceHeader

    src = limit_frames(_source(3), 3)
    out = list(looped(src, 3, new_measurements=True))
    headers = [(i, item) for i, (_, item) in enumerate(out) if isinstance(item, SequenceHeader)]
    n = len(src.lines)
    assert [i for i, _ in headers] == [n, 2 * n + 1]  # loop 0 goes under the header sent before the stream
    assert [h.measurement_uid for _, h in headers] == [loop_uid("m-loop", 1), loop_uid("m-loop", 2)]
    assert all(h.matrix == src.header.matrix and h.angles_rad == src.header.angles_rad for _, h in headers)
    lines = [(t, ln) for t, ln in out if not isinstance(ln, SequenceHeader)]
    ends = [i for i, (_, ln) in enumerate(lines) if ln.has(AcqFlag.LAST_IN_MEASUREMENT)]
    assert ends == [n - 1, 2 * n - 1, 3 * n - 1]  # every loop ends its measurement
    uids = [ln.measurement_uid for _, ln in lines]
    assert uids == ["m-loop"] * n + [loop_uid("m-loop", 1)] * n + [loop_uid("m-loop", 2)] * n
    times = np.array([t for t, _ in out])
    assert np.all(np.diff(times) >= 0)  # a header comes at its loop's first line's time
    # Each loop is a valid measurement under its own header; repetitions and clock keep running.
    for k, (_, header) in enumerate([(0, src.header)] + headers):
        asm = FrameAssembler(header)
        frames = []
        for _, ln in lines[k * n : (k + 1) * n]:
            check_line(ln, header)
            frames += asm.add(ln, 0)
        assert [f.frame for f in frames] == [8 * k + r for r in range(3)] and all(f.complete for f in frames)
