"""MRD files as vendors and Gadgetron tools write them, written with the ismrmrd library directly.

The conventions: profiles numbered by angle, ``traj`` on every line with the reversed echoes one oversampled
sample off centre, ``center_sample`` in acquisition order, 2.5 ms ticks without ``acquisition_tick_us``,
``channel_mask`` 0, noise acquisitions first, ``encodingLimits.contrast`` disagreeing with the TE list. The
data are random (these are reader tests; the accuracy tests replay simulated foreign files).
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import ismrmrd
import ismrmrd.xsd as mrdxml
import numpy as np
import pytest
from foreign_mrd import write_acquisitions

from smarttrack.protocol import mrd
from smarttrack.protocol.codec import decode, encode
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import CORONAL, SAGITTAL, Event, Level

TICK_US = 2500.0  # a vendor's acquisition_time_stamp tick
T0_US = 123_456.0  # the scanner clock at the first TR
GOLDEN_RAD = math.pi * (math.sqrt(5) - 1) / 2  # 111.25 degrees


@dataclasses.dataclass
class Vendor:
    """A radial multi-echo protocol as a vendor converter writes it."""

    n_samples: int = 64  # with oversampling 2
    n_profiles: int = 32  # angles pi * p / n_profiles, numbered by angle
    acceleration: int = 4  # frame r holds profiles p with p % acceleration == bitrev(r % acceleration)
    n_echoes: int = 4
    n_coils: int = 2
    n_frames: int = 8  # per plane
    planes: tuple = (CORONAL,)
    te_ms: tuple = (1.73, 3.18, 4.63, 6.08)
    tr_ms: float = 8.47
    sample_time_us: float = 3.9
    traj: bool = True
    off_centre: int = 1  # forward k = 0 of the reversed echoes sits this many samples past n_samples // 2
    golden: bool = False  # every frame new angles (golden angle), profile numbers 0..P-1 reused
    contrast_limit: int | None = 6  # encodingLimits.contrast.maximum + 1 (None: left out)
    tick_us: float | None = None  # acquisition_tick_us in the XML (None: left out)
    channel_mask: bool = False  # set channel_mask bits (False: all 0, as many converters leave it)
    noise: int = 2  # noise acquisitions before the first TR
    angle_table: bool = False  # give our angle_<p> user parameters (a tool that knows them, no traj needed)
    receiver_channels: int | None = None  # XML receiverChannels (None: n_coils)

    @property
    def per_frame(self) -> int:
        return self.n_profiles // self.acceleration

    def frame_profiles(self, r: int) -> np.ndarray:
        if self.golden:
            return np.arange(self.per_frame)
        bits = self.acceleration.bit_length() - 1
        offset = int(format(r % self.acceleration, f"0{bits}b")[::-1], 2) if bits else 0
        return np.arange(self.per_frame) * self.acceleration + offset

    def angle(self, r: int, p: int) -> float:
        """Forward direction of profile ``p`` in frame ``r`` (alternate profiles run the other way)."""
        if self.golden:
            return ((r * self.per_frame + p) * GOLDEN_RAD) % (2 * math.pi)
        return (math.pi * p / self.n_profiles + math.pi * (p % 2)) % (2 * math.pi)

    def center(self, e: int) -> int:
        """Forward k = 0 of echo ``e``; the odd echoes are reversed."""
        return self.n_samples // 2 + (self.off_centre if e % 2 else 0)

    def traj_of(self, r: int, p: int, e: int) -> np.ndarray:
        """(n_samples, 2) float32 in acquisition order."""
        s = np.arange(self.n_samples)
        a = self.angle(r, p)
        k = ((s - self.center(e)) / self.n_samples)[:, None] * np.array([math.cos(a), math.sin(a)])
        return np.ascontiguousarray((k[::-1] if e % 2 else k), dtype=np.float32)


def vendor_document(v: Vendor) -> mrdxml.ismrmrdHeader:
    nx = v.n_samples // 2
    fov, thickness = 230.0, 15.0
    space = mrdxml.encodingSpaceType
    limit = mrdxml.limitType
    desc = None
    if v.angle_table or v.tick_us is not None:
        doubles = {f"angle_{p}": v.angle(0, p) for p in range(v.n_profiles)} if v.angle_table else {}
        if v.tick_us is not None:
            doubles["acquisition_tick_us"] = v.tick_us
        desc = mrdxml.trajectoryDescriptionType(
            identifier="vendor_radial",
            userParameterDouble=[mrdxml.userParameterDoubleType(name=k, value=x) for k, x in doubles.items()],
        )
    enc = mrdxml.encodingType(
        encodedSpace=space(
            matrixSize=mrdxml.matrixSizeType(x=v.n_samples, y=v.n_profiles, z=1),
            fieldOfView_mm=mrdxml.fieldOfViewMm(x=2 * fov, y=fov, z=thickness),
        ),
        reconSpace=space(
            matrixSize=mrdxml.matrixSizeType(x=nx, y=nx, z=1),
            fieldOfView_mm=mrdxml.fieldOfViewMm(x=fov, y=fov, z=thickness),
        ),
        encodingLimits=mrdxml.encodingLimitsType(
            kspace_encoding_step_1=limit(minimum=0, maximum=v.n_profiles - 1, center=0),
            contrast=None if v.contrast_limit is None else limit(minimum=0, maximum=v.contrast_limit - 1, center=0),
            slice=limit(minimum=0, maximum=len(v.planes) - 1, center=0),
            repetition=limit(minimum=0, maximum=v.n_frames - 1, center=0),
        ),
        trajectory=mrdxml.trajectoryType("radial"),
        trajectoryDescription=desc,
    )
    return mrdxml.ismrmrdHeader(
        measurementInformation=mrdxml.measurementInformationType(
            measurementID="vendor-0042", patientPosition=mrdxml.patientPositionType.HFS
        ),
        acquisitionSystemInformation=mrdxml.acquisitionSystemInformationType(
            systemFieldStrength_T=1.5, receiverChannels=v.receiver_channels or v.n_coils
        ),
        experimentalConditions=mrdxml.experimentalConditionsType(H1resonanceFrequency_Hz=63_866_218),
        encoding=[enc],
        sequenceParameters=mrdxml.sequenceParametersType(TR=[v.tr_ms], TE=list(v.te_ms), flipAngle_deg=[10.0]),
    )


def _acquisition(
    v: Vendor, data: np.ndarray, traj: np.ndarray | None, plane, stamp: int, counter: int, flags: tuple[int, ...] = ()
) -> ismrmrd.Acquisition:
    acq = ismrmrd.Acquisition.from_array(data, traj)
    acq.version = 1
    acq.scan_counter = counter
    acq.acquisition_time_stamp = stamp
    acq.sample_time_us = v.sample_time_us
    acq.position[:] = plane.position_mm
    acq.read_dir[:] = plane.read_dir
    acq.phase_dir[:] = plane.phase_dir
    acq.slice_dir[:] = plane.slice_dir
    for f in flags:
        acq.set_flag(f)
    if v.channel_mask:
        for c in range(data.shape[0]):
            acq.setChannelActive(c)
    else:
        acq.setAllChannelsNotActive()
    return acq


def vendor_acquisitions(v: Vendor, rng: np.random.Generator) -> list[ismrmrd.Acquisition]:
    """Noise first, then the frames of every plane in turn, one TR per profile, the echoes of a TR together."""
    acqs = []
    for _ in range(v.noise):
        noise = rng.standard_normal((v.n_coils, 128)) + 1j * rng.standard_normal((v.n_coils, 128))
        acqs.append(
            _acquisition(v, noise.astype(np.complex64), None, v.planes[0], 0, 0, (ismrmrd.ACQ_IS_NOISE_MEASUREMENT,))
        )
    tr_index = 0
    for r in range(v.n_frames):
        for s, plane in enumerate(v.planes):
            profiles = v.frame_profiles(r)
            for j, p in enumerate(profiles):
                stamp = int((T0_US + tr_index * v.tr_ms * 1e3) // TICK_US)
                tr_index += 1
                for e in range(v.n_echoes):
                    shape = (v.n_coils, v.n_samples)
                    data = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
                    flags = [ismrmrd.ACQ_IS_REVERSE] if e % 2 else []
                    if j == 0 and e == 0:
                        flags.append(ismrmrd.ACQ_FIRST_IN_REPETITION)
                    if j == len(profiles) - 1 and e == v.n_echoes - 1:
                        flags.append(ismrmrd.ACQ_LAST_IN_REPETITION)
                    acq = _acquisition(
                        v, data, v.traj_of(r, p, e) if v.traj else None, plane, stamp, len(acqs), tuple(flags)
                    )
                    # MRD: the centre in acquisition order
                    acq.center_sample = v.n_samples - 1 - v.center(e) if e % 2 else v.center(e)
                    acq.idx.kspace_encode_step_1 = int(p)
                    acq.idx.contrast = e
                    acq.idx.repetition = r
                    acq.idx.slice = s
                    acqs.append(acq)
    acqs[-1].set_flag(ismrmrd.ACQ_LAST_IN_MEASUREMENT)
    return acqs


def write_vendor(path, v: Vendor, acqs: list[ismrmrd.Acquisition] | None = None, seed: int = 7) -> list:
    acqs = vendor_acquisitions(v, np.random.default_rng(seed)) if acqs is None else acqs
    write_acquisitions(path, mrdxml.ToXML(vendor_document(v)), acqs)
    return acqs


def codes(lines: mrd.MrdLines) -> dict[str, mrd.MrdNote]:
    return {n.code: n for n in lines.notes}


# ------------------------------------------------------------------------------------- the vendor file whole
def test_vendor_file_reads_into_the_right_header(tmp_path):
    v = Vendor()
    write_vendor(tmp_path / "vendor.h5", v)
    header, lines = mrd.read_mrd(tmp_path / "vendor.h5")
    with lines:
        np.testing.assert_allclose(header.angles_rad, [v.angle(0, p) for p in range(v.n_profiles)], atol=1e-6)
        assert header.echo_center_samples == (32.0, 33.0, 32.0, 33.0)  # forward order, from traj
        assert header.echo_reversed == (False, True, False, True)
        assert header.tick_us == pytest.approx(TICK_US, rel=0.01)
        assert header.n_coils == 2 and header.te_ms == v.te_ms and header.n_echoes == 4
        assert header.acceleration == 4 and header.profiles_per_frame == 8
        assert header.planes == (CORONAL,) and header.n_samples == 64 and header.oversampling == 2
        assert header.sample_time_us == v.sample_time_us
        notes = codes(lines)
        for code in (
            "tick_inferred",
            "channel_mask_empty",
            "acquisitions_skipped",
            "echo_count_mismatch",
            "angles_from_traj",
            "echo_centers_from_acquisitions",
            "echo_reversal_from_acquisitions",
            "acceleration_inferred",
            "foreign_file",
        ):
            assert code in notes, code
        assert "traj_governs" not in notes  # a profile number keeps its angle from frame to frame
        assert notes["tick_inferred"].context["tick_us"] == pytest.approx(TICK_US, rel=0.01)
        assert notes["acquisitions_skipped"].context == {"total": 2, "noise": 2}
        assert notes["echo_count_mismatch"].level == Level.WARNING
        assert "6 echoes" in notes["echo_count_mismatch"].message and "4" in notes["echo_count_mismatch"].message
        assert lines.skipped == {"noise": 2} and lines.n_skipped == 2


def test_vendor_file_reads_into_the_right_lines(tmp_path):
    v = Vendor()
    acqs = write_vendor(tmp_path / "vendor.h5", v)
    header, lines = mrd.read_mrd(tmp_path / "vendor.h5")
    got = list(lines)
    imaging = acqs[v.noise :]
    assert len(got) == len(imaging) == v.n_frames * v.per_frame * v.n_echoes  # no noise scan among them
    for line, acq in zip(got, imaging, strict=True):
        e = line.idx.contrast
        assert line.center_sample == v.center(e)  # forward order, converted from MRD's acquisition order
        assert np.array_equal(line.traj, acq.traj) and np.array_equal(line.data, acq.data)
        assert line.idx.kspace_encode_step_1 == acq.idx.kspace_encode_step_1  # angle-numbered, kept
        assert line.active_channels == header.n_coils
    assert [ln.idx.kspace_encode_step_1 for ln in got[: 4 * 8 : 4]] == [0, 4, 8, 12, 16, 20, 24, 28]


def test_reversed_echo_one_sample_off_centre_at_the_paper_readout(tmp_path):
    """384 samples: the reversed echoes' traj reach |k| = 193 / 384 = 0.5026, accepted and fitted."""
    v = Vendor(n_samples=384, n_frames=4, acceleration=4, n_profiles=16)
    write_vendor(tmp_path / "paper.h5", v)
    header, lines = mrd.read_mrd(tmp_path / "paper.h5")
    got = list(lines)
    assert max(float(np.abs(ln.traj).max()) for ln in got) == pytest.approx(193 / 384, abs=1e-6)
    assert header.echo_center_samples == (192.0, 193.0, 192.0, 193.0)
    assert header.center_sample == 192
    assert {ln.center_sample for ln in got if ln.idx.contrast == 1} == {193}


def test_traj_that_is_not_a_radial_line_is_refused_naming_the_acquisition(tmp_path):
    v = Vendor(n_frames=2)
    acqs = vendor_acquisitions(v, np.random.default_rng(1))
    i = v.noise + 4 * 3  # profile 12 of frame 0, echo 0: the first traj of its profile
    bent = acqs[i].traj.copy()
    bent[:, 1] += 0.02 * np.sin(np.linspace(0, np.pi, v.n_samples))  # a curved spoke
    acqs[i].traj[:] = bent
    write_vendor(tmp_path / "bent.h5", v, acqs)
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(tmp_path / "bent.h5")
    assert info.value.field == f"acquisition[{i}].traj" and "radial line" in info.value.reason


# ------------------------------------------------------------------------------------------------ profiles
def test_golden_angle_file_reusing_profile_numbers_lets_traj_govern(tmp_path):
    v = Vendor(golden=True, n_profiles=8, acceleration=1)
    write_vendor(tmp_path / "golden.h5", v)
    header, lines = mrd.read_mrd(tmp_path / "golden.h5")
    np.testing.assert_allclose(header.angles_rad, [v.angle(0, p) for p in range(8)], atol=1e-6)  # first seen
    note = codes(lines)["traj_governs"]
    assert note.context == {"profiles_varying": 8, "profiles_compared": 8}
    got = list(lines)
    assert len(got) == v.n_frames * 8 * v.n_echoes
    line = got[-4]  # frame 7, profile 7, echo 0: its own angle, in its traj
    assert line.idx.kspace_encode_step_1 == 7
    np.testing.assert_array_equal(line.traj, v.traj_of(7, 7, 0))


def test_file_without_angle_table_or_traj_is_refused(tmp_path):
    write_vendor(tmp_path / "blind.h5", Vendor(traj=False))
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(tmp_path / "blind.h5")
    assert info.value.field == "angles_rad" and "no traj" in info.value.reason


def test_file_with_angle_table_and_no_traj_takes_echo_centres_from_center_sample(tmp_path):
    v = Vendor(traj=False, angle_table=True)
    write_vendor(tmp_path / "table.h5", v)
    header, lines = mrd.read_mrd(tmp_path / "table.h5")
    assert header.angles_rad == tuple(v.angle(0, p) for p in range(v.n_profiles))
    assert header.echo_center_samples == (32.0, 33.0, 32.0, 33.0)  # MRD's acquisition order converted
    assert codes(lines)["echo_centers_from_acquisitions"].context["source"] == "center_sample"
    got = list(lines)  # lines without traj are checked against the per-echo centre
    assert {(ln.idx.contrast, ln.center_sample) for ln in got} == {(0, 32), (1, 33), (2, 32), (3, 33)}


# ---------------------------------------------------------------------------------------------------- time
def test_declared_tick_that_contradicts_the_stamps_is_reported_and_kept(tmp_path):
    write_vendor(tmp_path / "tick.h5", Vendor(tick_us=100.0))
    header, lines = mrd.read_mrd(tmp_path / "tick.h5")
    assert header.tick_us == 100.0
    note = codes(lines)["tick_mismatch"]
    assert note.level == Level.WARNING
    assert note.context["inferred_tick_us"] == pytest.approx(TICK_US, rel=0.01)
    assert note.context["relative_error"] == pytest.approx(100.0 / TICK_US - 1, abs=0.01)
    assert "tick_inferred" not in codes(lines)


def test_declared_tick_that_fits_the_stamps_says_nothing(tmp_path):
    write_vendor(tmp_path / "tick.h5", Vendor(tick_us=TICK_US))
    header, lines = mrd.read_mrd(tmp_path / "tick.h5")
    assert header.tick_us == TICK_US
    assert not {"tick_mismatch", "tick_inferred", "tick_unknown"} & set(codes(lines))


def test_too_few_trs_leave_the_tick_unknown_not_defaulted(tmp_path):
    v = Vendor(n_frames=1, n_profiles=4, acceleration=1)  # 4 TRs: fewer than the fit needs
    write_vendor(tmp_path / "short.h5", v)
    header, lines = mrd.read_mrd(tmp_path / "short.h5")
    assert header.tick_us is None
    assert codes(lines)["tick_unknown"].level == Level.WARNING


def test_tick_of_two_interleaved_planes(tmp_path):
    v = Vendor(planes=(CORONAL, SAGITTAL), n_frames=4)
    write_vendor(tmp_path / "two.h5", v)
    header, lines = mrd.read_mrd(tmp_path / "two.h5")
    assert header.tick_us == pytest.approx(TICK_US, rel=0.01)
    assert header.planes == (CORONAL, SAGITTAL)
    assert codes(lines)["tick_inferred"].context["n_trs"] == 2 * 4 * 8


# ------------------------------------------------------------------------------------------------ channels
def test_channel_mask_that_disagrees_with_active_channels_is_said(tmp_path):
    v = Vendor(channel_mask=True, n_frames=4)
    acqs = vendor_acquisitions(v, np.random.default_rng(2))
    for acq in acqs[v.noise :]:
        acq.setChannelActive(5)  # 3 channels flagged, 2 in the data
    write_vendor(tmp_path / "mask.h5", v, acqs)
    header, lines = mrd.read_mrd(tmp_path / "mask.h5")
    assert header.n_coils == 2
    note = codes(lines)["channel_mask_mismatch"]
    assert note.level == Level.WARNING and "3 channels" in note.message and "active_channels is 2" in note.message
    assert "channel_mask_empty" not in codes(lines)
    assert len(list(lines)) == len(acqs) - v.noise


def test_channel_mask_set_says_nothing(tmp_path):
    write_vendor(tmp_path / "mask.h5", Vendor(channel_mask=True, n_frames=4))
    _, lines = mrd.read_mrd(tmp_path / "mask.h5")
    assert not {"channel_mask_mismatch", "channel_mask_empty"} & set(codes(lines))


def test_channel_mask_that_changes_between_lines_is_refused(tmp_path):
    v = Vendor(channel_mask=True, n_frames=4)
    acqs = vendor_acquisitions(v, np.random.default_rng(3))
    i = v.noise + 9
    acqs[i].setAllChannelsNotActive()
    acqs[i].setChannelActive(2)
    acqs[i].setChannelActive(3)  # two channels still, but other coils
    write_vendor(tmp_path / "mixed.h5", v, acqs)
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(tmp_path / "mixed.h5")
    assert info.value.field == f"acquisition[{i}].channel_mask" and f"acquisition[{v.noise}]" in info.value.reason


def test_receiver_channels_that_disagree_with_the_data_are_said(tmp_path):
    write_vendor(tmp_path / "rx.h5", Vendor(receiver_channels=32, n_frames=4))
    header, lines = mrd.read_mrd(tmp_path / "rx.h5")
    assert header.n_coils == 2
    assert codes(lines)["receiver_channels_mismatch"].context == {"receiver_channels": 32, "active_channels": 2}
    assert len(list(lines)) == 4 * 8 * 4


# ----------------------------------------------------------------------------------------- skipped and echoes
def test_every_kind_of_non_imaging_acquisition_is_skipped_and_counted(tmp_path):
    v = Vendor(n_frames=4, noise=0)
    acqs = vendor_acquisitions(v, np.random.default_rng(4))
    kinds = {
        "noise": ismrmrd.ACQ_IS_NOISE_MEASUREMENT,
        "calibration": ismrmrd.ACQ_IS_PARALLEL_CALIBRATION,
        "navigator": ismrmrd.ACQ_IS_NAVIGATION_DATA,
        "phase_correction": ismrmrd.ACQ_IS_PHASECORR_DATA,
        "dummy": ismrmrd.ACQ_IS_DUMMYSCAN_DATA,
        "feedback": ismrmrd.ACQ_IS_RTFEEDBACK_DATA,
        "surface_coil_correction": ismrmrd.ACQ_IS_SURFACECOILCORRECTIONSCAN_DATA,
        "phase_stabilization": ismrmrd.ACQ_IS_PHASE_STABILIZATION_REFERENCE,
    }
    extra = []
    for n, flag in enumerate(kinds.values()):
        # other sizes and contents than the imaging lines: never read as one
        acq = _acquisition(v, np.ones((1, 16), np.complex64), None, CORONAL, 0, 0, (flag,))
        acq.idx.contrast = 9
        extra += [acq] * (n + 1)
    other_space = _acquisition(v, np.ones((1, 16), np.complex64), None, CORONAL, 0, 0)
    other_space.encoding_space_ref = 1
    extra.append(other_space)
    mixed = acqs[:40] + extra + acqs[40:]
    write_vendor(tmp_path / "mixed.h5", v, mixed)
    header, lines = mrd.read_mrd(tmp_path / "mixed.h5")
    want = {kind: n + 1 for n, kind in enumerate(kinds)} | {"other_encoding_space": 1}
    assert lines.skipped == want and lines.n_skipped == sum(want.values())
    assert codes(lines)["acquisitions_skipped"].context == {"total": sum(want.values()), **want}
    got = list(lines)
    assert len(got) == len(acqs) and all(ln.idx.contrast < 4 for ln in got)
    assert header.tick_us == pytest.approx(TICK_US, rel=0.01)  # the skipped ones are not TRs


def test_parallel_calibration_and_imaging_lines_are_imaging_lines(tmp_path):
    v = Vendor(n_frames=4)
    acqs = vendor_acquisitions(v, np.random.default_rng(5))
    for acq in acqs[v.noise :]:
        acq.set_flag(ismrmrd.ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING)
    write_vendor(tmp_path / "pat.h5", v, acqs)
    _, lines = mrd.read_mrd(tmp_path / "pat.h5")
    assert len(list(lines)) == len(acqs) - v.noise


def test_lines_beyond_the_te_list_with_a_disagreeing_limit_are_refused_naming_both(tmp_path):
    v = Vendor(te_ms=(1.73, 3.18, 4.63), contrast_limit=4)  # the lines have 4 echoes, TE only 3
    write_vendor(tmp_path / "echoes.h5", v)
    with pytest.raises(ProtocolError) as info:
        mrd.read_mrd(tmp_path / "echoes.h5")
    assert info.value.field == "sequenceParameters.TE"
    assert "3 echo times" in info.value.reason and "4 echoes" in info.value.reason and "echo 3" in info.value.reason


def test_a_contrast_limit_below_the_te_list_uses_the_te_list_when_the_lines_fit_it(tmp_path):
    write_vendor(tmp_path / "low.h5", Vendor(contrast_limit=2))
    header, lines = mrd.read_mrd(tmp_path / "low.h5")
    assert header.n_echoes == 4
    assert codes(lines)["echo_count_mismatch"].context == {"n_echoes_te": 4, "n_echoes_limit": 2}
    assert {ln.idx.contrast for ln in lines} == {0, 1, 2, 3}


def test_without_a_contrast_limit_the_te_list_says_it_all(tmp_path):
    write_vendor(tmp_path / "nolimit.h5", Vendor(contrast_limit=None))
    _, lines = mrd.read_mrd(tmp_path / "nolimit.h5")
    assert "echo_count_mismatch" not in codes(lines)


def test_echoes_of_the_te_list_without_lines_get_the_defaults_and_are_said(tmp_path):
    write_vendor(tmp_path / "two.h5", Vendor(n_echoes=2, contrast_limit=4))
    header, lines = mrd.read_mrd(tmp_path / "two.h5")
    assert header.n_echoes == 4 and header.echo_reversed == (False, True, False, True)
    assert header.echo_center_samples == (32.0, 33.0, 32.0, 32.0)  # echo 3: the header's centre
    note = codes(lines)["echoes_without_lines"]
    assert note.level == Level.WARNING and note.context == {"echoes": "2,3"}


# ----------------------------------------------------------------------------------------------- the notes
def test_notes_become_valid_events(tmp_path):
    write_vendor(tmp_path / "vendor.h5", Vendor())
    _, lines = mrd.read_mrd(tmp_path / "vendor.h5")
    lines.close()
    assert lines.notes
    for note in lines.notes:
        event = note.to_event(time_ns=1_700_000_000_000_000_000)
        assert decode(encode(event), Event) == event
        assert event.code == note.code and event.level in Level.ALL


def test_notes_are_logged(tmp_path, caplog):
    write_vendor(tmp_path / "vendor.h5", Vendor())
    with caplog.at_level("INFO", logger="smarttrack.protocol.mrd"):
        _, lines = mrd.read_mrd(tmp_path / "vendor.h5")
    lines.close()
    text = caplog.text
    assert "inferred from the time stamps" in text and "channel_mask is 0" in text


def test_the_readme_lists_every_note_code():
    root = Path(__file__).parents[1] / "protocol"
    emitted = set(re.findall(r'notes\.add\(\s*"(\w+)"', (root / "mrd.py").read_text()))
    section = (root / "README.md").read_text().split("### Notes of the reader")[1].split("\n## ")[0]
    listed = set(re.findall(r"^\| `(\w+)`(?:, `(\w+)`)?", section, flags=re.M))
    assert emitted == {c for pair in listed for c in pair if c} and len(emitted) > 10
