"""Frame assembly against hand-built line streams: numbering, order, gaps, duplicates, traj, the time base."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from smarttrack.pipelines.assembly import MAX_HELD_FRAMES, MIN_STRAGGLE_MS, STRAGGLE_TRS, FrameAssembler, LateLine
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import (
    CORONAL,
    SAGITTAL,
    AcqFlag,
    EncodingIdx,
    Level,
    ReadoutLine,
    SequenceHeader,
    flags_of,
)
from smarttrack.protocol.trajectory import radial_angles

N_PROFILES, ACCEL, N_SAMPLES, N_COILS = 48, 4, 32, 2
P = N_PROFILES // ACCEL  # 12 profiles per frame: one frame holds enough TRs to infer a tick
TR_MS = 5.0


def _header(planes=(CORONAL,), **kw) -> SequenceHeader:
    header = SequenceHeader(
        measurement_uid="m-test",
        matrix=(16, 16),
        fov_mm=(100.0, 100.0),
        slice_thickness_mm=10.0,
        field_strength_t=1.5,
        te_ms=(1.0, 2.0, 3.0),
        tr_ms=TR_MS,
        n_samples=N_SAMPLES,
        oversampling=2,
        sample_time_us=4.0,
        n_profiles=N_PROFILES,
        acceleration=ACCEL,
        n_coils=N_COILS,
        angles_rad=tuple(radial_angles(N_PROFILES, ACCEL)),
        planes=planes,
    )
    return dataclasses.replace(header, **kw)


def _traj(angle: float, center: float, reverse: bool) -> np.ndarray:
    """A line's traj in acquisition order: forward-order k[s] = (s - center) / n (cos, sin), flipped if reversed."""
    s = np.arange(N_SAMPLES)
    k = ((s - center) / N_SAMPLES)[:, None] * np.array([np.cos(angle), np.sin(angle)])[None]
    return (k[::-1] if reverse else k).astype(np.float32)


def _line(
    header: SequenceHeader,
    rep: int,
    profile: int,
    echo: int,
    plane: int = 0,
    last: bool = False,
    tr: int | None = None,
    tick_us: float = 100.0,
    traj: np.ndarray | None = None,
) -> ReadoutLine:
    """A line whose data encodes (rep, profile, echo); stamped at TR ``tr`` (default: its slot) + TE."""
    value = rep * 10000 + profile * 10 + echo
    data = np.full((N_COILS, N_SAMPLES), value, np.complex64)
    data[1] *= 1j
    reverse = echo % 2 == 1
    data[:, 0] += 0.5 if reverse else 0.0  # marks the time-first sample
    flags = flags_of(AcqFlag.IS_REVERSE) if reverse else 0
    if last:
        flags |= flags_of(AcqFlag.LAST_IN_REPETITION)
    tr = rep * P + profile % P if tr is None else tr
    stamp = int(round((tr * header.tr_ms + header.te_ms[echo]) * 1000 / tick_us))
    g = header.planes[plane]
    return ReadoutLine(
        measurement_uid=header.measurement_uid,
        scan_counter=value,
        acquisition_time_stamp=stamp,
        sent_ns=0,
        flags=flags,
        idx=EncodingIdx(profile, echo, rep, plane),
        data=data,
        center_sample=N_SAMPLES // 2,
        read_dir=g.read_dir,
        phase_dir=g.phase_dir,
        slice_dir=g.slice_dir,
        traj=traj,
    )


def _frame_lines(header: SequenceHeader, rep: int, plane: int = 0, profiles=None, last=True, **kw):
    """All lines of a frame in acquisition order (``profiles``: default the simulator's numbering)."""
    if profiles is None:
        first = (rep % header.acceleration) * P
        profiles = range(first, first + P)
    lines = [
        _line(header, rep, p, e, plane, tr=rep * P + j, **kw)
        for j, p in enumerate(profiles)
        for e in range(header.n_echoes)
    ]
    if last:
        ln = lines[-1]
        lines[-1] = dataclasses.replace(ln, flags=ln.flags | flags_of(AcqFlag.LAST_IN_REPETITION))
    return lines


def _feed(asm, lines, ns=1):
    return [f for line in lines for f in asm.add(line, ns)]


def test_assembler_places_every_line_and_completes_on_last_flag():
    header = _header()
    asm = FrameAssembler(header)
    rng = np.random.default_rng(0)
    lines = _frame_lines(header, rep=5)
    body, last = lines[:-1], lines[-1]
    for i in rng.permutation(len(body)):
        assert asm.add(body[i], received_ns=1000 + int(i)) == []
    (frame,) = asm.add(last, received_ns=5000)
    assert frame.complete and frame.frame == 5 and frame.plane == 0
    assert frame.profiles.tolist() == list(range(12, 24))  # frame 5 of 4 patterns: the second
    for e in range(header.n_echoes):
        for j, p in enumerate(frame.profiles):
            expected = 5 * 10000 + p * 10 + e
            assert frame.kspace[e, 0, j, 1] == expected
            assert frame.kspace[e, 1, j, 1] == 1j * expected
            assert frame.reversed[e, j] == (e % 2 == 1)
    # Without traj the spokes are the header table's, at the header's centre for every echo.
    np.testing.assert_array_equal(frame.angles_rad, np.asarray(header.angles_rad)[12:24])
    assert frame.centers.shape == (3, P) and np.all(frame.centers == N_SAMPLES // 2)
    assert frame.tr_index.tolist() == list(range(P))  # from the stamps, whatever the arrival order
    assert frame.last_line_ns == 5000
    first, final = 5 * P * TR_MS + 1.0, (5 * P + P - 1) * TR_MS + 3.0  # ms: first and last line's stamp
    assert frame.time_s == pytest.approx(0.5 * (first + final) * 1e-3)
    assert asm.counters["lines_accepted"] == len(lines)


def test_assembler_takes_any_profile_numbering_in_acquisition_order():
    header = _header()
    asm = FrameAssembler(header)
    # Angle-numbered profiles, acquired out of numerical order (40, 4, 36, ...), their lines arriving
    # in any order: the frame lists them as acquired.
    profiles = [40, 4, 36, 8, 32, 12, 28, 16, 24, 20, 44, 0]
    lines = _frame_lines(header, rep=0, profiles=profiles, last=False)
    (frame,) = _feed(asm, [lines[i] for i in np.random.default_rng(1).permutation(len(lines))])
    assert frame.complete and frame.profiles.tolist() == profiles
    np.testing.assert_array_equal(frame.angles_rad, np.asarray(header.angles_rad)[profiles])
    assert frame.tr_index.tolist() == list(range(P))
    assert frame.kspace[2, 0, 1, 1] == 4 * 10 + 2  # profile 4 sits in the second column
    # The same acquisition numbered the simulator's way gives the same spokes in the same order.
    asm = FrameAssembler(header)
    (native,) = _feed(
        asm,
        [
            dataclasses.replace(
                ln, idx=dataclasses.replace(ln.idx, kspace_encode_step_1=profiles.index(ln.idx.kspace_encode_step_1))
            )
            for ln in lines
        ],
    )
    assert native.profiles.tolist() == list(range(P))


def test_assembler_refuses_one_profile_too_many_and_counts_it():
    header = _header()
    asm = FrameAssembler(header)
    lines = _frame_lines(header, rep=0, last=False)
    _feed(asm, lines[:-3])  # 11 profiles and ...
    _feed(asm, [_line(header, 0, 40, 0, tr=11)])  # ... a 12th one: fine
    with pytest.raises(ProtocolError, match="profiles_per_frame = 12") as err:
        asm.add(_line(header, 0, 41, 0, tr=12), 1)
    assert err.value.field == "idx.kspace_encode_step_1"
    assert asm.counters["lines_rejected"] == 1
    with pytest.raises(ProtocolError) as err:
        asm.add(_line(header, 0, N_PROFILES, 0), 1)  # out of range: the header check names it
    assert err.value.field == "idx.kspace_encode_step_1" and asm.counters["lines_rejected"] == 2
    (frame,) = asm.flush()
    assert frame.n_profiles == 12 and 40 in frame.profiles and 41 not in frame.profiles


def test_assembler_counts_missing_and_duplicate_lines_and_missing_profiles():
    header = _header()
    asm = FrameAssembler(header)
    lines = _frame_lines(header, rep=0)
    dropped = lines.pop(3)  # one line
    lines.insert(5, lines[1])  # duplicate
    assert _feed(asm, lines) == []  # flagged but short of a line: it may still be in flight
    frame1 = _frame_lines(header, rep=1)
    (frame,) = asm.add(frame1[0], 1)  # the next frame started: the flag's frame is done
    assert frame.lines_missing == 1 and frame.lines_duplicate == 1
    j = frame.profiles.tolist().index(dropped.idx.kspace_encode_step_1)
    assert not frame.received[dropped.idx.contrast, j]
    assert np.all(frame.kspace[dropped.idx.contrast, :, j] == 0)
    assert asm.counters["frames_incomplete"] == 1 and asm.counters["lines_duplicate"] == 1
    # A wholly missing profile: the frame has 11 profiles, and its 3 lines count as missing.
    lines = [ln for ln in frame1[1:] if ln.idx.kspace_encode_step_1 != 15]
    assert _feed(asm, lines) == []
    (frame,) = asm.flush()
    assert frame.n_profiles == 11 and 15 not in frame.profiles
    assert frame.lines_expected == 36 and frame.lines_missing == 3
    assert frame.tr_index.tolist() == [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11]  # the stamps keep the gap


def test_assembler_completes_as_soon_as_every_line_is_in():
    header = _header()
    asm = FrameAssembler(header)
    lines = _frame_lines(header, rep=0, last=False)
    assert _feed(asm, lines[:-1]) == []
    (frame,) = asm.add(lines[-1], 1)
    assert frame.complete and asm.open_frame is None


def test_assembler_frame_after_next_completes_a_frame_without_last_line():
    header = _header()
    asm = FrameAssembler(header)
    for line in _frame_lines(header, rep=0)[:-1]:  # the LAST_IN_REPETITION line is lost
        assert asm.add(line, 1) == []
    # Frame 1 may still bring frame 0's last line (reordered across the boundary): frame 0 stays open, and
    # frame 1, whole, waits behind it so that frames leave in acquisition order.
    assert _feed(asm, _frame_lines(header, rep=1), 2) == []
    assert asm.open_frames == [(0, 0), (0, 1)]
    done = asm.add(_frame_lines(header, rep=2)[0], 3)
    assert [(f.frame, f.lines_missing) for f in done] == [(0, 1), (1, 0)]
    assert asm.open_frame == (0, 2)


def test_assembler_next_frame_completes_a_frame_without_last_line_when_reordering_is_off():
    header = _header()
    asm = FrameAssembler(header, reorder_frames=0)
    assert _feed(asm, _frame_lines(header, rep=0)[:-1]) == []
    done = asm.add(_frame_lines(header, rep=1)[0], 2)
    assert [(f.frame, f.lines_missing) for f in done] == [(0, 1)]
    assert asm.open_frame == (0, 1)
    with pytest.raises(ValueError, match="reorder_frames"):
        FrameAssembler(header, reorder_frames=-1)


def test_assembler_rejects_stale_and_foreign_lines_and_keeps_going():
    header = _header()
    asm = FrameAssembler(header)
    _feed(asm, _frame_lines(header, rep=0))
    with pytest.raises(ProtocolError, match="already completed") as err:
        asm.add(_frame_lines(header, rep=0)[0], 2)
    assert err.value.field == "idx.repetition"
    foreign = dataclasses.replace(_line(header, 1, 0, 0), measurement_uid="other")
    with pytest.raises(ProtocolError) as err:
        asm.add(foreign, 3)
    assert err.value.field == "measurement_uid"
    assert asm.counters["lines_stale"] == 1 and asm.counters["lines_rejected"] == 1
    frames = _feed(asm, _frame_lines(header, rep=1), 4)
    assert len(frames) == 1 and frames[0].complete


def test_assembler_interleaved_planes_give_one_frame_each():
    header = _header(planes=(CORONAL, SAGITTAL))
    asm = FrameAssembler(header)
    stream = _frame_lines(header, 0, plane=0) + _frame_lines(header, 0, plane=1) + _frame_lines(header, 1, plane=0)
    frames = _feed(asm, stream)
    assert [(f.plane, f.frame) for f in frames] == [(0, 0), (1, 0), (0, 1)]
    assert all(f.complete for f in frames)


def test_assembler_takes_each_lines_spoke_from_its_traj():
    header = _header()
    asm = FrameAssembler(header)
    rng = np.random.default_rng(3)
    angles = rng.uniform(0, 2 * np.pi, P)  # not the header's table
    centers = {0: 16.0, 1: 17.0, 2: 16.0}  # bipolar: the reversed echo one raw sample off centre
    lines = []
    for j in range(P):
        for e in range(3):
            traj = _traj(angles[j], centers[e], reverse=e % 2 == 1)
            lines.append(_line(header, 0, j, e, tr=j, traj=traj))
    (frame,) = _feed(asm, lines)
    np.testing.assert_allclose(frame.angles_rad, angles % (2 * np.pi), atol=1e-5)
    np.testing.assert_allclose(frame.centers, np.array([[centers[e]] * P for e in range(3)]), atol=1e-3)


def test_assembler_gives_a_missing_line_its_echos_measured_centre():
    header = _header()
    asm = FrameAssembler(header)
    lines = [
        _line(header, 0, j, e, tr=j, traj=_traj(header.angles_rad[j], 15.5 + e, e % 2 == 1))
        for j in range(P)
        for e in range(3)
    ]
    del lines[4]  # profile 1, echo 1
    assert _feed(asm, lines) == []  # one line short of complete, no LAST flag
    (frame,) = asm.flush()
    assert not frame.received[1, 1]
    assert frame.centers[1, 1] == pytest.approx(16.5, abs=1e-3)


@pytest.mark.parametrize(
    "bad, reason",
    [
        (lambda t: t + np.float32(0.01) * np.sin(np.arange(N_SAMPLES))[:, None].astype(np.float32), "not a straight"),
        (lambda t: t * np.float32(1.5), "not a straight"),  # steps of 1.5 / n_samples: no spoke of this readout
    ],
)
def test_assembler_refuses_a_traj_that_is_no_radial_line(bad, reason):
    header = _header()
    asm = FrameAssembler(header)
    traj = bad(_traj(0.3, 16.0, False))
    with pytest.raises(ProtocolError, match=reason) as err:
        asm.add(_line(header, 0, 0, 0, traj=traj), 1)
    assert err.value.field == "traj" and asm.counters["lines_rejected"] == 1
    assert asm.open_frame is None  # nothing was opened for the refused line


def test_assembler_refuses_echoes_of_one_profile_on_different_spokes():
    header = _header()
    asm = FrameAssembler(header)
    asm.add(_line(header, 0, 0, 0, traj=_traj(0.3, 16.0, False)), 1)
    asm.add(_line(header, 0, 0, 1, traj=_traj(0.3 + 1e-4, 17.0, True)), 1)  # within the tolerance
    with pytest.raises(ProtocolError, match="differs from") as err:
        asm.add(_line(header, 0, 0, 2, traj=_traj(0.35, 16.0, False)), 1)
    assert err.value.field == "traj"
    with pytest.raises(ProtocolError, match="differs from"):  # no traj: the header's angle, also not this spoke
        asm.add(_line(header, 0, 0, 2), 1)
    assert asm.counters["lines_rejected"] == 2 and asm.counters["lines_accepted"] == 2


def test_assembler_infers_a_missing_tick_from_the_first_frame():
    header = _header(tick_us=None)
    asm = FrameAssembler(header)
    assert asm.tick_us is None and asm.tick_source == "pending"
    frames = _feed(asm, _frame_lines(header, 0, tick_us=2500.0) + _frame_lines(header, 1, tick_us=2500.0))
    assert [f.frame for f in frames] == [0, 1]
    assert asm.tick_source == "inferred" and asm.tick_us == pytest.approx(2500.0, rel=0.03)
    (note,) = asm.take_notes()
    assert note.code == "tick_inferred" and note.level == Level.INFO and "2500 us per tick" in note.message
    assert note.context["n_trs"] == P and note.to_event(7).time_ns == 7
    assert asm.take_notes() == []  # taken once
    # Frame times on the inferred tick: 12 TRs of 5 ms apart.
    assert frames[1].time_s - frames[0].time_s == pytest.approx(P * TR_MS * 1e-3, rel=0.05)


def test_assembler_holds_frames_until_enough_trs_are_in():
    header = _header(tick_us=None, n_profiles=16, acceleration=4, angles_rad=tuple(radial_angles(16, 4)))
    asm = FrameAssembler(header)
    lines = [
        _line(header, r, r * 4 + j, e, tr=r * 4 + j, tick_us=2500.0)
        for r in range(3)
        for j in range(4)
        for e in range(3)
    ]
    done = []
    for i, line in enumerate(lines):
        done += asm.add(line, 1)
        if i == 11:
            assert done == [] and asm.held_frames == 1  # 4 TRs are too few to fit a tick
    assert [f.frame for f in done] == [0, 1, 2]  # released together once 8 TRs were in
    assert asm.tick_us == pytest.approx(2500.0, rel=0.05)


def test_assembler_without_any_usable_stamp_counts_trs_and_says_so():
    header = _header(tick_us=None)
    asm = FrameAssembler(header)
    lines = [
        dataclasses.replace(ln, acquisition_time_stamp=0)
        for r in range(MAX_HELD_FRAMES + 1)
        for ln in _frame_lines(header, r)
    ]
    frames = _feed(asm, lines)
    assert len(frames) == MAX_HELD_FRAMES + 1 and asm.tick_source == "tr_count"
    (note,) = asm.take_notes()
    assert note.code == "tick_unknown" and note.level == Level.WARNING
    assert frames[1].time_s - frames[0].time_s == pytest.approx(P * TR_MS * 1e-3)


def test_assembler_notes_a_declared_tick_that_contradicts_the_stamps_once():
    header = _header(tick_us=100.0)  # declared 100 us, stamped in 2.5 ms ticks: 25x wrong
    asm = FrameAssembler(header)
    _feed(asm, [ln for r in range(3) for ln in _frame_lines(header, r, tick_us=2500.0)])
    (note,) = asm.take_notes()
    assert note.code == "tick_mismatch" and note.level == Level.WARNING
    assert note.context["implied_tick_us"] == pytest.approx(2500.0, rel=0.05)
    assert asm.counters["frames_tick_mismatch"] == 3
    good = FrameAssembler(header)
    _feed(good, _frame_lines(header, 0, tick_us=100.0))
    assert good.take_notes() == [] and good.counters["frames_tick_mismatch"] == 0


# -- reordered streams: lines of a frame in any order, a few frames open ---------------------------------------
def _shuffled(lines_per_frame, seed):
    """Each frame's lines in a random order; flags stay on their original lines (the last may come first)."""
    rng = np.random.default_rng(seed)
    return [[lines[i] for i in rng.permutation(len(lines))] for lines in lines_per_frame]


def _same_frames(a, b):
    assert [(f.plane, f.frame) for f in a] == [(f.plane, f.frame) for f in b]
    for x, y in zip(a, b, strict=True):
        assert x.profiles.tolist() == y.profiles.tolist() and x.time_s == y.time_s
        np.testing.assert_array_equal(x.kspace, y.kspace)
        np.testing.assert_array_equal(x.received, y.received)
        np.testing.assert_array_equal(x.tr_index, y.tr_index)


def test_assembler_shuffled_frames_complete_whole_at_their_last_line_like_ordered_ones():
    header = _header()
    ordered = [_frame_lines(header, r) for r in range(8)]
    asm = FrameAssembler(header)
    shuffled, streams = [], _shuffled(ordered, seed=4)
    assert sum(not lines[-1].has(AcqFlag.LAST_IN_REPETITION) for lines in streams) == 8  # every flag moved
    for lines in streams:
        assert _feed(asm, lines[:-1]) == []  # the flag, wherever it came, closes nothing by itself
        (frame,) = asm.add(lines[-1], 1)  # complete at the frame's last arriving line: no wait
        shuffled.append(frame)
    ref = FrameAssembler(header)
    _same_frames(shuffled, _feed(ref, [ln for lines in ordered for ln in lines]))
    assert all(f.complete for f in shuffled) and asm.counters["lines_stale"] == 0
    assert asm.counters["frames_incomplete"] == 0 and asm.counters["lines_accepted"] == 8 * P * 3


def test_assembler_shuffled_interleaved_planes_leave_in_acquisition_order():
    header = _header(planes=(CORONAL, SAGITTAL))
    # The simulator's order: planes interleaved frame by frame, repetition counted per plane.
    ordered = [_frame_lines(header, r, plane=p) for r in range(4) for p in range(2)]
    asm = FrameAssembler(header)
    frames = _feed(asm, [ln for lines in _shuffled(ordered, seed=5) for ln in lines])
    assert [(f.plane, f.frame) for f in frames] == [(p, r) for r in range(4) for p in range(2)]
    _same_frames(frames, _feed(FrameAssembler(header), [ln for lines in ordered for ln in lines]))


def test_assembler_shuffled_frame_with_a_dropped_line_completes_when_the_next_frame_starts():
    header = _header()
    (f0, f1, f2, f3) = _shuffled([_frame_lines(header, r) for r in range(4)], seed=6)
    flagged = next(i for i, ln in enumerate(f0) if ln.has(AcqFlag.LAST_IN_REPETITION))
    dropped = f0.pop(flagged + 1 if flagged + 1 < len(f0) else 0)  # a line other than the flagged one
    asm = FrameAssembler(header)
    assert _feed(asm, f0) == []
    (frame,) = asm.add(f1[0], 2)  # the flag's hint: done once a newer frame opened
    assert frame.frame == 0 and frame.lines_missing == 1
    assert not frame.received[dropped.idx.contrast, frame.profiles.tolist().index(dropped.idx.kspace_encode_step_1)]
    # Frame 1 loses its flagged line: it waits for the frame after next (its lines might still come), and
    # frame 2, whole, waits behind it; then both leave, in order.
    f1 = [ln for ln in f1[1:] if not ln.has(AcqFlag.LAST_IN_REPETITION)]
    assert len(f1) == P * 3 - 2 and _feed(asm, f1 + f2) == []
    done = asm.add(f3[0], 3)
    assert [(f.frame, f.lines_missing) for f in done] == [(1, 1), (2, 0)]
    assert asm.counters["frames_incomplete"] == 2 and asm.counters["lines_stale"] == 0


def test_assembler_duplicates_in_a_shuffled_frame_are_counted_and_not_used():
    header = _header()
    (lines,) = _shuffled([_frame_lines(header, 0)], seed=7)
    copy = dataclasses.replace(lines[3], data=np.zeros_like(lines[3].data))  # a resent line, other samples
    lines.insert(10, copy)
    asm = FrameAssembler(header)
    (frame,) = _feed(asm, lines)
    assert frame.complete and frame.lines_duplicate == 1 and asm.counters["lines_duplicate"] == 1
    j = frame.profiles.tolist().index(copy.idx.kspace_encode_step_1)
    assert frame.kspace[copy.idx.contrast, 0, j, 1] != 0  # the first copy's samples


def test_assembler_a_frame_that_lost_its_flagged_line_completes_once_its_stragglers_are_due():
    """Not at the frame after the next: at the first line of a newer frame ``straggle_ms`` after its own last
    line; a straggler within that time is still its own."""
    header = _header()
    ms = 1_000_000
    asm = FrameAssembler(header)
    assert asm.straggle_ns == int(max(MIN_STRAGGLE_MS, STRAGGLE_TRS * header.tr_ms) * ms)
    f0, f1 = _frame_lines(header, 0), _frame_lines(header, 1)
    f0.pop()  # the flagged line is lost
    straggler = f0.pop(3)
    t0 = 1000 * ms
    assert _feed(asm, f0, t0) == []
    assert asm.add(f1[0], t0 + asm.straggle_ns // 2) == []  # frame 1 began; frame 0's lines may be in flight
    assert asm.add(straggler, t0 + asm.straggle_ns // 2) == []  # and one was: frame 0's own, and a new last
    t1 = t0 + asm.straggle_ns // 2
    assert asm.add(f1[1], t1 + asm.straggle_ns) == []  # not yet past the straggler's own time
    (frame0,) = asm.add(f1[2], t1 + asm.straggle_ns + 1)
    assert frame0.frame == 0 and frame0.lines_missing == 1
    assert asm.open_frames == [(0, 1)]
    # 0: only the frame after the next completes it, as before
    asm = FrameAssembler(header, straggle_ms=0)
    assert _feed(asm, f0, t0) == [] and _feed(asm, f1, t0 + 1000 * ms) == []
    with pytest.raises(ValueError, match="straggle_ms"):
        FrameAssembler(header, straggle_ms=-1.0)


def test_assembler_takes_a_line_late_by_one_frame_and_refuses_one_later_without_folding_it():
    header = _header()
    f0, f1, f2, f3 = (_frame_lines(header, r) for r in range(4))
    straggler, lost = f0.pop(), f1.pop(4)
    asm = FrameAssembler(header)
    assert _feed(asm, f0 + f1[:5]) == []  # frame 0 is short of a line: still open while frame 1 comes in
    (frame0,) = asm.add(straggler, 2)  # frame 0's (flagged) last line after frame 1 started: still its own
    assert frame0.frame == 0 and frame0.complete
    (frame1,) = _feed(asm, f1[5:] + [f2[0]])  # frame 1's flag and the next frame: done, a line short
    assert frame1.frame == 1 and frame1.lines_missing == 1
    with pytest.raises(LateLine, match="without this line") as err:  # frame 1's line after it completed
        asm.add(lost, 3)
    assert err.value.late and err.value.field == "idx.repetition"
    with pytest.raises(LateLine, match="resent") as err:  # a copy of a line frame 0 had
        asm.add(f0[0], 4)
    assert not err.value.late
    (frame2,) = _feed(asm, f2[1:])
    assert frame2.complete and frame2.lines_duplicate == 0  # nothing of frame 1 folded into it
    assert asm.counters["lines_stale"] == 2 and asm.counters["lines_late"] == 1
    _feed(asm, f3)
    assert asm.counters["lines_accepted"] == 4 * P * 3 - 1


def test_assembler_refuses_a_frame_that_would_start_after_a_newer_frame_of_its_plane():
    header = _header()
    asm = FrameAssembler(header)
    _feed(asm, _frame_lines(header, 0) + _frame_lines(header, 2)[:4])  # frame 1 never came
    with pytest.raises(LateLine, match="out of acquisition order") as err:
        asm.add(_frame_lines(header, 1)[0], 2)
    assert err.value.late and asm.counters["lines_late"] == 1
    assert asm.open_frames == [(0, 2)]


def test_assembler_keeps_at_most_reorder_frames_plus_one_open():
    header = _header(planes=(CORONAL, SAGITTAL))
    for reorder in (0, 1, 3):
        asm = FrameAssembler(header, reorder_frames=reorder)
        frames, most = [], 0
        for r in range(6):
            for p in range(2):
                lines = [ln for ln in _frame_lines(header, r, plane=p) if not ln.has(AcqFlag.LAST_IN_REPETITION)]
                for ln in lines[1:]:  # every frame short of two lines, its flag among them
                    frames += asm.add(ln, 1)
                    most = max(most, len(asm.open_frames))
        frames += asm.flush()
        assert most == reorder + 1
        assert [(f.plane, f.frame) for f in frames] == [(p, r) for r in range(6) for p in range(2)]
        assert all(f.lines_missing == 2 for f in frames)


def test_assembler_last_in_measurement_on_a_shuffled_frame_waits_for_the_frames_lines():
    header = _header()
    (lines,) = _shuffled([_frame_lines(header, 0)], seed=8)
    i = next(i for i, ln in enumerate(lines) if ln.has(AcqFlag.LAST_IN_REPETITION))
    lines[i] = dataclasses.replace(lines[i], flags=lines[i].flags | AcqFlag.LAST_IN_MEASUREMENT.bit)
    assert i < len(lines) - 1
    asm = FrameAssembler(header)
    assert _feed(asm, lines[:-1]) == []
    (frame,) = asm.add(lines[-1], 1)
    assert frame.complete


def test_assembler_last_flag_on_a_wrong_line_closes_nothing_early():
    header = _header()
    lines = _frame_lines(header, 0, last=False) + _frame_lines(header, 1, last=False)
    lines[2] = dataclasses.replace(lines[2], flags=lines[2].flags | AcqFlag.LAST_IN_REPETITION.bit)  # frame 0's
    asm = FrameAssembler(header)
    done = [(i, f.frame) for i, line in enumerate(lines) for f in asm.add(line, 1)]
    assert done == [(P * 3 - 1, 0), (2 * P * 3 - 1, 1)]  # each at its own last line, whole
    assert asm.counters["frames_incomplete"] == 0 and asm.counters["lines_stale"] == 0


def test_assembler_line_account_names_frames_of_which_no_line_arrived():
    header = _header()
    asm = FrameAssembler(header)
    per_frame = P * header.n_echoes
    for rep in (2, 3, 7, 8, 9, 12):  # joined at frame 2; frames 4-6 and 10-11 never reached it
        lines = _frame_lines(header, rep)
        if rep == 8:
            lines = lines[2:]  # two lines of a frame that did arrive
        _feed(asm, lines)
    asm.flush()
    account = asm.line_account()
    assert account["frames_spanned"] == 11 and account["frames_unseen"] == 5
    assert account["lines_expected"] == 11 * per_frame
    assert account["lines_missing_in_frames"] == 2 and account["lines_missing_unseen"] == 5 * per_frame
    assert account["lines_missing"] == account["lines_expected"] - account["lines_accepted"]
    assert asm.gaps == [(0, 4, 6), (0, 10, 11)]
