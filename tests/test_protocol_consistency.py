"""check_line: a decoded line against the SequenceHeader of its measurement."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from protocol_factories import make_header, make_line, make_lines

from smarttrack.protocol.consistency import check_line, line_checker
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import AcqFlag, EncodingIdx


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


CONTRADICTIONS = [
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
    (lambda ln: {"flags": ln.flags | AcqFlag.IS_REVERSE.bit}, "flags"),  # echo 2 runs forwards
]


@pytest.mark.parametrize("change, field", CONTRADICTIONS)
def test_contradictions_name_the_field(header, line, change, field):
    check_line(line, header)
    with pytest.raises(ProtocolError) as info:
        check_line(dataclasses.replace(line, **change(line)), header)
    assert info.value.field == field


def test_line_checker_says_what_check_line_says(header, line):
    """The per-header checker (the assembler's) accepts and refuses the same lines, with the same field."""
    check = line_checker(header)
    near = tuple(float(np.float32(v) + 1e-4) for v in line.read_dir)  # within the tolerance, not equal
    for change, field in [*CONTRADICTIONS, (lambda ln: {"read_dir": near}, None), (lambda ln: {}, None)]:
        bad = dataclasses.replace(line, **change(line))
        if field is None:
            check_line(bad, header)
            check(bad)
            continue
        with pytest.raises(ProtocolError) as ref:
            check_line(bad, header)
        with pytest.raises(ProtocolError) as got:
            check(bad)
        assert (got.value.field, str(got.value)) == (ref.value.field, str(ref.value)) and ref.value.field == field


def test_direction_tolerance_accepts_float32_rounding(header, line):
    jitter = tuple(float(np.float32(x + 1e-7)) for x in line.read_dir)
    check_line(dataclasses.replace(line, read_dir=jitter), header)


def test_centre_is_checked_per_echo_and_a_fractional_one_within_a_sample(header, line):
    """``line`` is echo 2; echo 3 (reversed) sits off centre: 33.5 in forward order."""
    per_echo = dataclasses.replace(header, echo_center_samples=(32.0, 33.0, 32.0, 33.5))
    check_line(line, per_echo)  # echo 2: 32
    rev = make_line(per_echo, frame=6, j=3, echo=3, plane=1, rng=np.random.default_rng(3))
    for center in (33, 34):
        check_line(dataclasses.replace(rev, center_sample=center), per_echo)
    for center in (32, 35):
        with pytest.raises(ProtocolError) as info:
            check_line(dataclasses.replace(rev, center_sample=center), per_echo)
        assert info.value.field == "center_sample" and "33.5 for echo 3" in info.value.reason
    with pytest.raises(ProtocolError):  # an integer header centre must match exactly
        check_line(dataclasses.replace(line, center_sample=33), per_echo)


def test_a_line_with_traj_is_placed_by_its_traj_not_its_center_sample(header):
    line = make_line(header, frame=1, j=2, echo=1, plane=0, rng=np.random.default_rng(5), with_traj=True)
    check_line(dataclasses.replace(line, center_sample=0), header)  # informational when traj is given
    with pytest.raises(ProtocolError):
        check_line(dataclasses.replace(line, center_sample=0, traj=None), header)


def test_readout_direction_must_match_the_header(header, line):
    flipped = dataclasses.replace(line, flags=line.flags | AcqFlag.IS_REVERSE.bit)  # echo 2 is forward
    with pytest.raises(ProtocolError) as info:
        check_line(flipped, header)
    assert info.value.field == "flags" and "echo_reversed" in info.value.reason
    monopolar = dataclasses.replace(header, echo_reversed=(False,) * header.n_echoes)
    rev = make_line(header, frame=0, j=0, echo=1, plane=0, rng=np.random.default_rng(6))
    with pytest.raises(ProtocolError):
        check_line(rev, monopolar)
    check_line(dataclasses.replace(rev, flags=rev.flags & ~AcqFlag.IS_REVERSE.bit), monopolar)


def test_the_readme_rules_table_names_what_check_line_checks():
    text = (Path(__file__).parents[1] / "protocol" / "README.md").read_text()
    table = text.split("| rule | field |")[1].split("\n\n")[0].strip().splitlines()[1:]
    fields = {f.strip(" `") for row in table for f in row.rstrip("|").rsplit("|", 1)[1].split(",")}
    assert fields == {field for _, field in CONTRADICTIONS}
