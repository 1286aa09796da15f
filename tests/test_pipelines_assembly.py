"""Frame assembly against hand-built line streams: order, gaps, duplicates, stale and foreign lines."""

from __future__ import annotations

import numpy as np
import pytest

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import (
    CORONAL,
    SAGITTAL,
    AcqFlag,
    EncodingIdx,
    ReadoutLine,
    SequenceHeader,
    flags_of,
)
from smarttrack.protocol.trajectory import radial_angles, radial_trajectory

N_PROFILES, ACCEL, N_SAMPLES, N_COILS = 16, 4, 32, 2


def _header(planes=(CORONAL,)) -> SequenceHeader:
    return SequenceHeader(
        measurement_uid="m-test", matrix=(16, 16), fov_mm=(100.0, 100.0), slice_thickness_mm=10.0,
        field_strength_t=1.5, te_ms=(1.0, 2.0, 3.0), tr_ms=5.0, n_samples=N_SAMPLES, oversampling=2,
        sample_time_us=4.0, n_profiles=N_PROFILES, acceleration=ACCEL, n_coils=N_COILS,
        angles_rad=tuple(radial_angles(N_PROFILES, ACCEL)), planes=planes,
    )


def _line(header: SequenceHeader, rep: int, profile: int, echo: int, plane: int = 0, last: bool = False,
          with_traj: bool = False) -> ReadoutLine:
    """A line whose data encodes its own (rep, profile, echo) so placement can be checked exactly."""
    value = rep * 10000 + profile * 10 + echo
    data = np.full((N_COILS, N_SAMPLES), value, np.complex64)
    data[1] *= 1j
    reverse = echo % 2 == 1
    data[:, 0] += 0.5 if reverse else 0.0  # marks the time-first sample
    flags = flags_of(AcqFlag.IS_REVERSE) if reverse else 0
    if last:
        flags |= flags_of(AcqFlag.LAST_IN_REPETITION)
    traj = None
    if with_traj:
        traj = radial_trajectory(np.asarray(header.angles_rad[profile:profile + 1]), N_SAMPLES)[0]
        traj = traj[::-1] if reverse else traj
        traj = traj.astype(np.float32)
    g = header.planes[plane]
    return ReadoutLine(
        measurement_uid=header.measurement_uid, scan_counter=value, acquisition_time_stamp=rep * 100 + profile,
        sent_ns=0, flags=flags, idx=EncodingIdx(profile, echo, rep, plane), data=data,
        center_sample=N_SAMPLES // 2, read_dir=g.read_dir, phase_dir=g.phase_dir, slice_dir=g.slice_dir, traj=traj,
    )


def _frame_lines(header: SequenceHeader, rep: int, plane: int = 0, **kw) -> list[ReadoutLine]:
    per = header.profiles_per_frame
    first = (rep % header.acceleration) * per
    lines = [_line(header, rep, p, e, plane, **kw) for p in range(first, first + per) for e in range(header.n_echoes)]
    last = lines[-1]
    lines[-1] = _line(header, rep, last.idx.kspace_encode_step_1, last.idx.contrast, plane, last=True, **kw)
    return lines


def test_assembler_places_every_line_and_completes_on_last_flag():
    header = _header()
    asm = FrameAssembler(header)
    rng = np.random.default_rng(0)
    lines = _frame_lines(header, rep=5)
    body, last = lines[:-1], lines[-1]
    order = rng.permutation(len(body))
    for i in order:
        assert asm.add(body[i], received_ns=1000 + int(i)) == []
    (frame,) = asm.add(last, received_ns=5000)
    assert frame.complete and frame.frame == 5 and frame.plane == 0
    assert frame.profiles.tolist() == [4, 5, 6, 7]  # segment 5 % 4 = 1
    for e in range(header.n_echoes):
        for j, p in enumerate(frame.profiles):
            expected = 5 * 10000 + p * 10 + e
            assert frame.kspace[e, 0, j, 1] == expected
            assert frame.kspace[e, 1, j, 1] == 1j * expected
            assert frame.reversed[e, j] == (e % 2 == 1)
    assert frame.last_line_ns == 5000
    assert frame.time_s == pytest.approx(0.5 * (504 + 507) * header.tick_us * 1e-6)
    assert asm.counters["lines_accepted"] == len(lines)


def test_assembler_counts_missing_and_duplicate_lines():
    header = _header()
    asm = FrameAssembler(header)
    lines = _frame_lines(header, rep=0)
    dropped = lines.pop(3)
    lines.insert(5, lines[1])  # duplicate
    frames = [f for line in lines for f in asm.add(line, received_ns=1)]
    (frame,) = frames
    assert frame.lines_missing == 1 and frame.lines_duplicate == 1
    j = dropped.idx.kspace_encode_step_1 - frame.profiles[0]
    assert not frame.received[dropped.idx.contrast, j]
    assert np.all(frame.kspace[dropped.idx.contrast, :, j] == 0)
    assert asm.counters["frames_incomplete"] == 1


def test_assembler_next_frame_completes_a_frame_without_last_line():
    header = _header()
    asm = FrameAssembler(header)
    lines0 = _frame_lines(header, rep=0)[:-1]  # the LAST_IN_REPETITION line is lost
    for line in lines0:
        assert asm.add(line, 1) == []
    done = asm.add(_frame_lines(header, rep=1)[0], 2)
    assert [f.frame for f in done] == [0]
    assert done[0].lines_missing == 1
    assert asm.open_frame == (0, 1)


def test_assembler_rejects_stale_and_foreign_lines_and_keeps_going():
    header = _header()
    asm = FrameAssembler(header)
    for line in _frame_lines(header, rep=0):
        asm.add(line, 1)
    with pytest.raises(ProtocolError, match="already completed") as err:
        asm.add(_frame_lines(header, rep=0)[0], 2)
    assert err.value.field == "idx.repetition"
    wrong_profile = _line(header, rep=1, profile=0, echo=0)  # profile 0 belongs to segment 0, not 1
    with pytest.raises(ProtocolError) as err:
        asm.add(wrong_profile, 3)
    assert err.value.field == "idx.kspace_encode_step_1"
    assert asm.counters["lines_stale"] == 1 and asm.counters["lines_rejected"] == 1
    frames = [f for line in _frame_lines(header, rep=1) for f in asm.add(line, 4)]
    assert len(frames) == 1 and frames[0].complete


def test_assembler_interleaved_planes_give_one_frame_each():
    header = _header(planes=(CORONAL, SAGITTAL))
    asm = FrameAssembler(header)
    stream = _frame_lines(header, 0, plane=0) + _frame_lines(header, 0, plane=1) + _frame_lines(header, 1, plane=0)
    frames = [f for line in stream for f in asm.add(line, 1)]
    assert [(f.plane, f.frame) for f in frames] == [(0, 0), (1, 0), (0, 1)]
    assert all(f.complete for f in frames)


def test_assembler_traj_is_stored_in_forward_order():
    header = _header()
    asm = FrameAssembler(header)
    frames = [f for line in _frame_lines(header, 2, with_traj=True) for f in asm.add(line, 1)]
    (frame,) = frames
    expected = radial_trajectory(np.asarray(header.angles_rad)[frame.profiles], N_SAMPLES)
    np.testing.assert_allclose(frame.traj, expected, atol=1e-7)
