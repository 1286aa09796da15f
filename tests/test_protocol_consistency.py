"""check_line: a decoded line against the SequenceHeader of its measurement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from protocol_factories import make_header, make_line, make_lines

from smarttrack.protocol.consistency import check_line
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import EncodingIdx


@pytest.fixture
def header():
    return make_header(n_planes=2)


@pytest.fixture
def line(header):
    return make_line(header, frame=6, j=3, echo=2, plane=1, rng=np.random.default_rng(3))


def test_every_line_of_a_valid_stream_passes(header):
    for line in make_lines(header, n_frames=header.acceleration + 1, rng=np.random.default_rng(4)):
        check_line(line, header)


def test_any_profile_in_range_belongs_to_any_frame(header):
    """MRD ties no profile numbering to the repetition: angle-numbered profiles are as valid as ours."""
    for frame in range(2):
        for profile in range(header.n_profiles):
            line = make_line(header, frame, 0, 0, 0, np.random.default_rng(0))
            check_line(dataclasses.replace(line, idx=EncodingIdx(profile, 0, frame, 0)), header)


def _idx(line, **kw):
    return dataclasses.replace(line.idx, **kw)


@pytest.mark.parametrize("change, field", [
    (lambda ln: {"measurement_uid": "other"}, "measurement_uid"),
    (lambda ln: {"data": ln.data[:1]}, "active_channels"),
    (lambda ln: {"data": ln.data[:, :-2]}, "number_of_samples"),
    (lambda ln: {"center_sample": 31}, "center_sample"),
    (lambda ln: {"idx": _idx(ln, kspace_encode_step_1=32)}, "idx.kspace_encode_step_1"),
    (lambda ln: {"idx": _idx(ln, contrast=4)}, "idx.contrast"),
    (lambda ln: {"idx": _idx(ln, slice=2)}, "idx.slice"),
    (lambda ln: {"read_dir": (1.0, 0.0, 0.0)}, "read_dir"),  # plane 1 is sagittal: read along y
    (lambda ln: {"phase_dir": (0.0, 1.0, 0.0)}, "phase_dir"),
    (lambda ln: {"slice_dir": (-1.0, 0.0, 0.0)}, "slice_dir"),
])
def test_contradictions_name_the_field(header, line, change, field):
    check_line(line, header)
    with pytest.raises(ProtocolError) as info:
        check_line(dataclasses.replace(line, **change(line)), header)
    assert info.value.field == field


def test_direction_tolerance_accepts_float32_rounding(header, line):
    jitter = tuple(float(np.float32(x + 1e-7)) for x in line.read_dir)
    check_line(dataclasses.replace(line, read_dir=jitter), header)
