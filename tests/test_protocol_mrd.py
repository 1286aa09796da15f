"""MRD (ISMRMRD HDF5) files: our round trip, files written by the ismrmrd library, files from other tools."""

from __future__ import annotations

import dataclasses

import h5py
import ismrmrd
import ismrmrd.xsd as mrdxml
import numpy as np
import pytest
from foreign_mrd import write_acquisitions
from protocol_factories import OBLIQUE, SENT_NS0, make_header, make_lines

from smarttrack.protocol import mrd
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import CORONAL, AcqFlag, ReadoutLine

_F32 = dict(rtol=0, atol=1e-7)  # MRD stores line geometry and dwell time as float32


@pytest.fixture
def header():
    return make_header(n_planes=2)


@pytest.fixture
def lines(header):
    return make_lines(header, n_frames=6, rng=np.random.default_rng(11), with_traj=True)


def assert_lines_equal(got: list[ReadoutLine], want: list[ReadoutLine], sent_ns: bool = True) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g.data.dtype == np.complex64 and np.array_equal(g.data, w.data)
        if w.traj is None:
            assert g.traj is None
        else:
            assert g.traj.dtype == np.float32 and np.array_equal(g.traj, w.traj)
        for name in ("measurement_uid", "scan_counter", "acquisition_time_stamp", "flags", "idx", "center_sample"):
            assert getattr(g, name) == getattr(w, name), name
        assert g.sent_ns == (w.sent_ns if sent_ns else 0)
        for name in ("position", "read_dir", "phase_dir", "slice_dir", "sample_time_us"):
            np.testing.assert_allclose(getattr(g, name), getattr(w, name), **_F32, err_msg=name)


# --------------------------------------------------------------------------------------------- XML header
@pytest.mark.parametrize("n_planes", [1, 2])
def test_header_xml_round_trip_is_exact(n_planes):
    header = make_header(n_planes=n_planes)
    assert mrd.header_from_xml(mrd.header_to_xml(header)) == header


def test_header_xml_round_trip_of_an_oblique_plane_and_odd_values():
    header = dataclasses.replace(
        make_header(),
        planes=(OBLIQUE,),
        center_sample=29,
        white_marker_cycles=1 / 3,
        white_marker_first_echo=2,
        b0_dir=(0.0, 0.0, -1.0),
        flip_angle_deg=12.5,
    )
    assert mrd.header_from_xml(mrd.header_to_xml(header)) == header


def test_header_xml_uses_the_mrd_elements_of_the_mapping(header):
    doc = mrdxml.CreateFromDocument(mrd.header_to_xml(header, repetition_max=41))
    enc = doc.encoding[0]
    assert doc.measurementInformation.measurementID == header.measurement_uid
    assert doc.acquisitionSystemInformation.systemFieldStrength_T == 1.5
    assert doc.acquisitionSystemInformation.receiverChannels == header.n_coils
    assert (enc.encodedSpace.matrixSize.x, enc.encodedSpace.matrixSize.y) == (header.n_samples, header.n_profiles)
    assert (enc.reconSpace.matrixSize.x, enc.reconSpace.matrixSize.y) == header.matrix
    fov = enc.reconSpace.fieldOfView_mm
    assert (fov.x, fov.y, fov.z) == (*header.fov_mm, header.slice_thickness_mm)
    assert enc.encodedSpace.fieldOfView_mm.x == header.fov_mm[0] * header.oversampling
    assert enc.trajectory == mrdxml.trajectoryType.RADIAL
    assert enc.encodingLimits.contrast.maximum + 1 == header.n_echoes
    assert enc.encodingLimits.slice.maximum + 1 == 2
    assert enc.encodingLimits.kspace_encoding_step_1.maximum + 1 == header.n_profiles
    assert enc.encodingLimits.repetition.maximum == 41
    assert doc.sequenceParameters.TE == list(header.te_ms) and doc.sequenceParameters.TR == [header.tr_ms]
    assert doc.sequenceParameters.flipAngle_deg == [header.flip_angle_deg]
    desc = enc.trajectoryDescription
    assert desc.identifier == "smart_radial"
    longs = {p.name: p.value for p in desc.userParameterLong}
    doubles = {p.name: p.value for p in desc.userParameterDouble}
    assert longs == {
        "acceleration": 4,
        "oversampling": 2,
        "white_marker_first_echo": 1,
        "center_sample": -1,
        "center_sample_in_acquisition_order": 1,
    }
    assert doubles["white_marker_cycles"] == 1.0 and doubles["acquisition_tick_us"] == 2500.0
    assert [doubles[f"angle_{p}"] for p in range(header.n_profiles)] == list(header.angles_rad)
    assert [doubles[f"plane1_read_dir_{c}"] for c in "xyz"] == list(header.planes[1].read_dir)
    assert [doubles[f"b0_dir_{c}"] for c in "xyz"] == [0.0, 0.0, 1.0]


def test_header_from_xml_refuses_broken_xml():
    with pytest.raises(ProtocolError) as info:
        mrd.header_from_xml("<ismrmrdHeader><encoding>")
    assert info.value.field == "xml"


def test_header_from_xml_names_the_mrd_element_of_an_invalid_value(header):
    xml = mrd.header_to_xml(dataclasses.replace(header, te_ms=(1.73, 1.5, 4.62, 6.07)))
    with pytest.raises(ProtocolError) as info:
        mrd.header_from_xml(xml)
    assert info.value.field == "sequenceParameters.TE (te_ms)" and "increase" in info.value.reason


def test_header_from_xml_without_angles_points_to_read_mrd(header):
    doc = mrd._header_document(header, None)
    desc = doc.encoding[0].trajectoryDescription
    desc.userParameterDouble = [p for p in desc.userParameterDouble if not p.name.startswith("angle_")]
    with pytest.raises(ProtocolError) as info:
        mrd.header_from_xml(mrdxml.ToXML(doc))
    assert info.value.field == "angles_rad" and "traj" in info.value.reason


# --------------------------------------------------------------------------------------------- our files
def test_write_read_round_trip_is_identical(tmp_path, header, lines):
    path = tmp_path / "scan.h5"
    assert mrd.write_mrd(path, header, iter(lines), truth_json='{"devices": [1, 2]}') == len(lines)
    got_header, got = mrd.read_mrd(path)
    assert got_header == header
    got = list(got)
    assert_lines_equal(got, lines)
    assert got[0].sent_ns == SENT_NS0 > 2**32  # both 32-bit halves of user_int survive
    assert got[-1].has(AcqFlag.LAST_IN_MEASUREMENT)
    assert mrd.read_truth_json(path) == '{"devices": [1, 2]}'


def test_round_trip_without_traj_and_of_more_lines_than_one_batch(tmp_path):
    header = make_header(n_profiles=64, acceleration=8, n_echoes=4)
    lines = make_lines(header, n_frames=8, rng=np.random.default_rng(5))  # 512 lines + more than one batch below
    lines = lines + make_lines(header, n_frames=1, rng=np.random.default_rng(6))
    mrd.write_mrd(tmp_path / "a.h5", header, lines)
    got_header, got = mrd.read_mrd(tmp_path / "a.h5")
    assert got_header == header
    assert_lines_equal(list(got), lines)
    assert mrd.read_truth_json(tmp_path / "a.h5") is None


def test_files_we_write_read_with_the_ismrmrd_library(tmp_path, header, lines):
    """Gadgetron/BART users open our files with ismrmrd itself."""
    mrd.write_mrd(tmp_path / "scan.h5", header, lines)
    dset = ismrmrd.Dataset(str(tmp_path / "scan.h5"), mode="r")
    try:
        doc = mrdxml.CreateFromDocument(dset.read_xml_header())
        assert doc.encoding[0].encodingLimits.repetition.maximum == 5
        assert dset.number_of_acquisitions() == len(lines)
        acq = dset.read_acquisition(7)
    finally:
        dset.close()
    want = lines[7]
    assert np.array_equal(acq.data, want.data) and np.array_equal(acq.traj, want.traj)
    assert acq.trajectory_dimensions == 2
    assert (acq.idx.kspace_encode_step_1, acq.idx.contrast, acq.idx.repetition, acq.idx.slice) == (
        want.idx.kspace_encode_step_1,
        want.idx.contrast,
        want.idx.repetition,
        want.idx.slice,
    )
    assert acq.is_flag_set(ismrmrd.ACQ_IS_REVERSE) == want.has(AcqFlag.IS_REVERSE)
    assert acq.scan_counter == want.scan_counter
    assert want.has(AcqFlag.IS_REVERSE)
    assert acq.center_sample == header.n_samples - 1 - want.center_sample  # MRD's acquisition order
    assert all(acq.isChannelActive(c) for c in range(header.n_coils))


def test_lines_stream_lazily_and_close(tmp_path, header, lines):
    mrd.write_mrd(tmp_path / "scan.h5", header, lines)
    _, stream = mrd.read_mrd(tmp_path / "scan.h5")
    first = [next(stream) for _ in range(3)]
    assert_lines_equal(first, lines[:3])
    stream.close()
    assert list(stream) == []
    with mrd.read_mrd(tmp_path / "scan.h5")[1] as again:
        assert next(again).scan_counter == 0


def test_write_refuses_a_line_that_contradicts_the_header(tmp_path, header, lines):
    bad = list(lines)
    bad[3] = dataclasses.replace(bad[3], data=bad[3].data[:1])
    with pytest.raises(ProtocolError) as info:
        mrd.write_mrd(tmp_path / "bad.h5", header, bad)
    assert info.value.field == "lines[3].active_channels"


def test_write_refuses_a_line_with_nan(tmp_path, header, lines):
    data = lines[0].data.copy()
    data[0, 0] = np.nan
    with pytest.raises(ProtocolError) as info:
        mrd.write_mrd(tmp_path / "bad.h5", header, [dataclasses.replace(lines[0], data=data)])
    assert info.value.field == "lines[0].data"


def test_write_refuses_a_repetition_beyond_mrds_uint16(tmp_path):
    header = make_header(acceleration=1, n_profiles=8)
    line = make_lines(header, 1, np.random.default_rng(0))[0]
    line = dataclasses.replace(line, idx=dataclasses.replace(line.idx, repetition=70_000))
    with pytest.raises(ProtocolError) as info:
        mrd.write_mrd(tmp_path / "long.h5", header, [line])
    assert info.value.field == "lines[0].idx.repetition" and "65535" in info.value.reason


def test_write_refuses_an_invalid_header(tmp_path, header):
    with pytest.raises(ProtocolError) as info:
        mrd.write_mrd(tmp_path / "h.h5", dataclasses.replace(header, acceleration=5), [])
    assert info.value.field == "acceleration"


# ------------------------------------------------------------------------- files from the ismrmrd library
def _document(
    header, *, ours: bool, field_strength: bool = True, trajectory: str = "radial", slice_limit: bool = True
) -> mrdxml.ismrmrdHeader:
    """An XML header built with ismrmrd.xsd by hand; ``ours`` adds our trajectoryDescription parameters."""
    nx, ny = header.matrix
    space = mrdxml.encodingSpaceType
    enc = mrdxml.encodingType(
        encodedSpace=space(
            matrixSize=mrdxml.matrixSizeType(x=header.n_samples, y=header.n_profiles, z=1),
            fieldOfView_mm=mrdxml.fieldOfViewMm(
                x=2 * header.fov_mm[0], y=header.fov_mm[1], z=header.slice_thickness_mm
            ),
        ),
        reconSpace=space(
            matrixSize=mrdxml.matrixSizeType(x=nx, y=ny, z=1),
            fieldOfView_mm=mrdxml.fieldOfViewMm(x=header.fov_mm[0], y=header.fov_mm[1], z=header.slice_thickness_mm),
        ),
        encodingLimits=mrdxml.encodingLimitsType(
            contrast=mrdxml.limitType(minimum=0, maximum=header.n_echoes - 1, center=0),
            slice=mrdxml.limitType(minimum=0, maximum=len(header.planes) - 1, center=0) if slice_limit else None,
        ),
        trajectory=mrdxml.trajectoryType(trajectory),
    )
    if ours:
        longs = {
            "acceleration": header.acceleration,
            "white_marker_first_echo": header.white_marker_first_echo,
            "center_sample": header.center_sample,
        }
        doubles = {"white_marker_cycles": header.white_marker_cycles, "acquisition_tick_us": header.tick_us}
        doubles |= {f"angle_{p}": a for p, a in enumerate(header.angles_rad)}
        for i, g in enumerate(header.planes):
            for name, vec in (
                ("position", g.position_mm),
                ("read_dir", g.read_dir),
                ("phase_dir", g.phase_dir),
                ("slice_dir", g.slice_dir),
            ):
                doubles |= {f"plane{i}_{name}_{c}": x for c, x in zip("xyz", vec, strict=True)}
        enc.trajectoryDescription = mrdxml.trajectoryDescriptionType(
            identifier="smart_radial",
            userParameterLong=[mrdxml.userParameterLongType(name=k, value=v) for k, v in longs.items()],
            userParameterDouble=[mrdxml.userParameterDoubleType(name=k, value=v) for k, v in doubles.items()],
        )
    return mrdxml.ismrmrdHeader(
        measurementInformation=mrdxml.measurementInformationType(
            measurementID=header.measurement_uid, patientPosition=mrdxml.patientPositionType.HFS
        ),
        acquisitionSystemInformation=mrdxml.acquisitionSystemInformationType(
            systemFieldStrength_T=header.field_strength_t if field_strength else None, receiverChannels=header.n_coils
        ),
        experimentalConditions=mrdxml.experimentalConditionsType(H1resonanceFrequency_Hz=63_866_218),
        encoding=[enc],
        sequenceParameters=mrdxml.sequenceParametersType(
            TR=[header.tr_ms], TE=list(header.te_ms), flipAngle_deg=[header.flip_angle_deg]
        ),
    )


def _acquisition(line: ReadoutLine, traj_dims: int, ours: bool) -> ismrmrd.Acquisition:
    traj = None
    if traj_dims and line.traj is not None:
        traj = np.zeros((line.number_of_samples, traj_dims), np.float32)
        traj[:, :2] = line.traj
        if traj_dims > 2:
            traj[:, 2] = 0.5  # e.g. a density weight, as some tools store a third column
    acq = ismrmrd.Acquisition.from_array(line.data, traj)
    acq.version = 1
    acq.flags = line.flags
    acq.scan_counter = line.scan_counter
    acq.acquisition_time_stamp = line.acquisition_time_stamp
    # MRD counts the centre in acquisition order; our files from before that convention (ours) did not
    reverse = line.has(AcqFlag.IS_REVERSE)
    acq.center_sample = line.number_of_samples - 1 - line.center_sample if reverse and not ours else line.center_sample
    acq.sample_time_us = line.sample_time_us
    acq.position[:] = line.position
    acq.read_dir[:] = line.read_dir
    acq.phase_dir[:] = line.phase_dir
    acq.slice_dir[:] = line.slice_dir
    acq.idx.kspace_encode_step_1 = line.idx.kspace_encode_step_1
    acq.idx.contrast = line.idx.contrast
    acq.idx.repetition = line.idx.repetition
    acq.idx.slice = line.idx.slice
    if ours:
        acq.user_int[0] = np.array(line.sent_ns & 0xFFFFFFFF, np.uint32).view(np.int32)
        acq.user_int[1] = np.array(line.sent_ns >> 32, np.uint32).view(np.int32)
    return acq


def _write_with_ismrmrd(
    path, doc, lines, *, traj_dims: int = 2, ours: bool = True, noise: bool = False, batch: bool = True
) -> None:
    """Through the ismrmrd library: in one batch (``ismrmrd.File``), or line by line as a streaming converter
    writes (``Dataset.append_acquisition``, ~10 ms a line)."""
    acqs = [_acquisition(line, traj_dims, ours) for line in lines]
    if noise:
        acq = ismrmrd.Acquisition.from_array(np.ones((lines[0].active_channels, 16), np.complex64))
        acq.set_flag(ismrmrd.ACQ_IS_NOISE_MEASUREMENT)
        acqs.insert(0, acq)
    if batch:
        write_acquisitions(path, mrdxml.ToXML(doc), acqs)
        return
    dset = ismrmrd.Dataset(str(path), create_if_needed=True)
    try:
        dset.write_xml_header(mrdxml.ToXML(doc))
        for acq in acqs:
            dset.append_acquisition(acq)
    finally:
        dset.close()


@pytest.mark.parametrize("batch", [False, True])
def test_file_written_with_ismrmrd_reads_into_header_and_lines(tmp_path, header, lines, batch):
    path = tmp_path / "direct.h5"
    _write_with_ismrmrd(path, _document(header, ours=True), lines, batch=batch)
    got_header, got = mrd.read_mrd(path)
    assert got_header == header
    assert_lines_equal(list(got), lines)


def test_file_from_another_tool_takes_angles_from_traj(tmp_path, header, lines, caplog):
    path = tmp_path / "foreign.h5"
    _write_with_ismrmrd(path, _document(header, ours=False), lines, traj_dims=3, ours=False, noise=True)
    got_header, got = mrd.read_mrd(path)
    np.testing.assert_allclose(got_header.angles_rad, header.angles_rad, atol=1e-6)
    assert got_header.acceleration == header.acceleration  # from the 8 of 32 profiles in every frame
    assert got_header.white_marker_cycles == 1.0 and got_header.white_marker_first_echo == 1
    assert got_header.sample_time_us == header.sample_time_us and got_header.center_sample == header.readout_center
    assert (got_header.n_coils, got_header.oversampling, got_header.te_ms) == (2, 2, header.te_ms)
    assert got_header.planes == header.planes  # from the first acquisition of each slice
    lines_read = list(got)
    assert_lines_equal(lines_read, lines, sent_ns=False)  # the noise scan is skipped
    assert got.n_skipped == 1 and got.n_acquisitions == len(lines) + 1
    assert any("white_marker_cycles" in r.message for r in caplog.records)


def test_file_from_another_tool_without_traj_or_angles_is_refused(tmp_path, header, lines):
    path = tmp_path / "noangles.h5"
    _write_with_ismrmrd(path, _document(header, ours=False), lines[:20], traj_dims=0, ours=False)
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(path)
    assert info.value.field == "angles_rad" and "no traj" in info.value.reason


def test_file_from_another_tool_missing_profiles_is_refused(tmp_path, header, lines):
    path = tmp_path / "partial.h5"
    _write_with_ismrmrd(path, _document(header, ours=False), lines[:40], ours=False)  # 2.5 frames of 4 planes*echoes
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(path)
    assert info.value.field == "angles_rad" and "no traj for profiles" in info.value.reason


def test_file_without_field_strength_is_refused(tmp_path, header, lines):
    path = tmp_path / "nob0.h5"
    _write_with_ismrmrd(path, _document(header, ours=True, field_strength=False), lines[:8])
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(path)
    assert info.value.field == "acquisitionSystemInformation.systemFieldStrength_T"


def test_cartesian_file_is_refused(tmp_path, header, lines):
    path = tmp_path / "cart.h5"
    _write_with_ismrmrd(path, _document(header, ours=True, trajectory="cartesian"), lines[:8])
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(path)
    assert info.value.field == "encoding.trajectory" and "radial" in info.value.reason


def test_traj_that_is_not_radial_is_refused(tmp_path, header, lines):
    bent = list(lines)
    assert bent[4].idx.kspace_encode_step_1 == 1 and bent[4].idx.contrast == 0  # first traj of profile 1
    traj = bent[4].traj.copy()
    traj[:10] += 0.01
    bent[4] = dataclasses.replace(bent[4], traj=traj)
    path = tmp_path / "bent.h5"
    _write_with_ismrmrd(path, _document(header, ours=False), bent, ours=False)
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(path)
    assert info.value.field == "acquisition[4].traj" and "radial line" in info.value.reason


def test_line_that_contradicts_the_header_fails_while_iterating(tmp_path, header, lines):
    odd = list(lines)
    odd[9] = dataclasses.replace(odd[9], idx=dataclasses.replace(odd[9].idx, contrast=7))
    path = tmp_path / "odd.h5"
    _write_with_ismrmrd(path, _document(header, ours=True), odd)
    _, stream = mrd.read_mrd(path)
    assert len([next(stream) for _ in range(9)]) == 9
    with pytest.raises(ProtocolError) as info:
        next(stream)
    assert info.value.field == "acquisition[9].idx.contrast"


def test_corrupt_acquisition_is_refused_with_its_index(tmp_path, header, lines):
    path = tmp_path / "corrupt.h5"
    mrd.write_mrd(path, header, lines[:6])
    with h5py.File(path, "a") as h5:
        row = h5["dataset/data"][4]
        row["data"] = row["data"][:-6]
        h5["dataset/data"][4] = row
    _, stream = mrd.read_mrd(path)
    with pytest.raises(ProtocolError) as info:
        list(stream)
    assert info.value.field == "acquisition[4].data"


def test_not_mrd_files_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError):
        mrd.read_mrd(tmp_path / "missing.h5")
    text = tmp_path / "text.h5"
    text.write_text("not hdf5")
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(text)
    assert info.value.field == "<file>"
    empty = tmp_path / "empty.h5"
    h5py.File(empty, "w").close()
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(empty)
    assert info.value.field == "<file>" and "dataset" in info.value.reason
    no_xml = tmp_path / "noxml.h5"
    with h5py.File(no_xml, "w") as h5:
        h5.create_group("dataset")
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(no_xml)
    assert info.value.field == "xml"


def test_single_plane_foreign_file_without_slice_limit(tmp_path):
    header = make_header(planes=(CORONAL,))
    lines = make_lines(header, 4, np.random.default_rng(2), with_traj=True)
    path = tmp_path / "one.h5"
    _write_with_ismrmrd(path, _document(header, ours=False, slice_limit=False), lines, ours=False)
    got_header, got = mrd.read_mrd(path)
    assert got_header.planes == (CORONAL,)
    assert len(list(got)) == len(lines)


def test_round_trip_of_an_oblique_plane_keeps_geometry_to_float32(tmp_path):
    header = make_header(planes=(OBLIQUE,))
    lines = make_lines(header, 2, np.random.default_rng(8), with_traj=True)
    mrd.write_mrd(tmp_path / "oblique.h5", header, lines)
    got_header, got = mrd.read_mrd(tmp_path / "oblique.h5")
    assert got_header == header  # the XML keeps doubles exactly
    got = list(got)
    assert_lines_equal(got, lines)
    assert got[0].position == OBLIQUE.position_mm  # exact in float32, so exact back


def _acquisitions(path) -> list[ismrmrd.Acquisition]:
    dset = ismrmrd.Dataset(str(path), mode="r")
    try:
        return [dset.read_acquisition(i) for i in range(dset.number_of_acquisitions())]
    finally:
        dset.close()


@pytest.mark.slow  # a full paper-protocol stream written and read back twice
def test_ismrmrd_file_read_and_written_back_keeps_data_and_header_fields(tmp_path, header, lines):
    """ismrmrd writes -> read_mrd -> write_mrd -> ismrmrd reads: the same acquisitions and XML fields.

    The original is one of our files from before MRD's centre convention (forward order on reversed lines, no
    ``center_sample_in_acquisition_order``); the copy has it in acquisition order."""
    original, copy = tmp_path / "original.h5", tmp_path / "copy.h5"
    doc = _document(header, ours=True)
    _write_with_ismrmrd(original, doc, lines)
    got_header, got = mrd.read_mrd(original)
    assert mrd.write_mrd(copy, got_header, got) == len(lines)
    for a, b in zip(_acquisitions(original), _acquisitions(copy), strict=True):
        assert np.array_equal(a.data, b.data) and np.array_equal(a.traj, b.traj)
        for name in (
            "flags",
            "scan_counter",
            "acquisition_time_stamp",
            "number_of_samples",
            "active_channels",
            "sample_time_us",
            "trajectory_dimensions",
        ):
            assert getattr(a, name) == getattr(b, name), name
        reverse = a.is_flag_set(ismrmrd.ACQ_IS_REVERSE)
        assert b.center_sample == (a.number_of_samples - 1 - a.center_sample if reverse else a.center_sample)
        for name in ("position", "read_dir", "phase_dir", "slice_dir"):
            assert list(getattr(a, name)) == list(getattr(b, name)), name  # float32 -> decimal -> same float32
        for name in ("kspace_encode_step_1", "contrast", "repetition", "slice"):
            assert getattr(a.idx, name) == getattr(b.idx, name), name
        assert list(a.user_int[:2]) == list(b.user_int[:2])  # sent_ns
    with h5py.File(copy, "r") as h5:
        back = mrdxml.CreateFromDocument(h5["dataset/xml"][0])
    for get in (
        lambda d: d.measurementInformation.measurementID,
        lambda d: d.acquisitionSystemInformation.systemFieldStrength_T,
        lambda d: d.acquisitionSystemInformation.receiverChannels,
        lambda d: d.encoding[0].encodedSpace,
        lambda d: d.encoding[0].reconSpace,
        lambda d: d.encoding[0].trajectory,
        lambda d: d.encoding[0].encodingLimits.contrast,
        lambda d: d.encoding[0].encodingLimits.slice,
        lambda d: d.sequenceParameters.TR,
        lambda d: d.sequenceParameters.TE,
        lambda d: d.sequenceParameters.flipAngle_deg,
    ):
        assert get(back) == get(doc)
    want = {p.name: p.value for p in doc.encoding[0].trajectoryDescription.userParameterDouble}
    have = {p.name: p.value for p in back.encoding[0].trajectoryDescription.userParameterDouble}
    assert want.items() <= have.items()


# ------------------------------------------------------------------------ per-echo centres, direction, tick
def test_header_xml_round_trip_of_per_echo_centres_directions_and_unknown_tick():
    header = dataclasses.replace(
        make_header(),
        echo_center_samples=(32.0, 33.0, 32.0, 33.5),
        echo_reversed=(False, True, False, True),
        tick_us=None,
    )
    doc = mrdxml.CreateFromDocument(mrd.header_to_xml(header))
    desc = doc.encoding[0].trajectoryDescription
    longs = {p.name: p.value for p in desc.userParameterLong}
    doubles = {p.name: p.value for p in desc.userParameterDouble}
    assert [doubles[f"echo_center_sample_{e}"] for e in range(4)] == [32.0, 33.0, 32.0, 33.5]
    assert [longs[f"echo_reversed_{e}"] for e in range(4)] == [0, 1, 0, 1]
    assert "acquisition_tick_us" not in doubles  # unknown: left for a reader to infer
    assert mrd.header_from_xml(mrd.header_to_xml(header)) == header


def test_header_xml_with_centres_for_some_echoes_only_is_refused(header):
    doc = mrd._header_document(dataclasses.replace(header, echo_center_samples=(32.0, 33.0, 32.0, 33.0)), None)
    desc = doc.encoding[0].trajectoryDescription
    desc.userParameterDouble = [p for p in desc.userParameterDouble if p.name != "echo_center_sample_2"]
    with pytest.raises(ProtocolError) as info:
        mrd.header_from_xml(mrdxml.ToXML(doc))
    assert info.value.field == "trajectoryDescription.echo_center_sample_2"


def test_our_files_store_mrds_acquisition_order_centre_and_read_back_forward(tmp_path):
    header = dataclasses.replace(make_header(), echo_center_samples=(32.0, 33.0, 32.0, 33.0))
    lines = [
        dataclasses.replace(ln, center_sample=int(header.echo_center(ln.idx.contrast)))
        for ln in make_lines(header, 4, np.random.default_rng(9))
    ]
    mrd.write_mrd(tmp_path / "c.h5", header, lines)
    raw = _acquisitions(tmp_path / "c.h5")
    assert [a.center_sample for a in raw[:4]] == [32, 64 - 1 - 33, 32, 64 - 1 - 33]  # MRD: acquisition order
    got_header, got = mrd.read_mrd(tmp_path / "c.h5")
    assert got_header == header
    assert_lines_equal(list(got), lines)


def test_a_file_without_a_tick_gets_it_from_its_stamps(tmp_path, header, lines):
    mrd.write_mrd(tmp_path / "t.h5", dataclasses.replace(header, tick_us=None), lines)
    got_header, got = mrd.read_mrd(tmp_path / "t.h5")
    ticks_per_tr = 3 * header.n_echoes  # make_lines stamps 3 ticks a line
    assert got_header.tick_us == pytest.approx(header.tr_ms * 1e3 / ticks_per_tr, rel=1e-6)
    assert {n.code for n in got.notes} == {"tick_inferred"}
    got.close()


def test_our_file_says_when_its_declared_tick_contradicts_its_stamps(tmp_path, header, lines):
    mrd.write_mrd(tmp_path / "t.h5", header, lines)  # 2500 us declared, the stamps say 706 us
    _, got = mrd.read_mrd(tmp_path / "t.h5")
    assert [n.code for n in got.notes] == ["tick_mismatch"]
    got.close()
