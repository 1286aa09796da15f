"""ISMRMRD (MRD) HDF5 files <-> SequenceHeader + ReadoutLines, so recorded streams replay and travel to Gadgetron/BART.

The mapping (protocol/README.md, "MRD files", is the table):

- XML header: ``measurementInformation/measurementID`` = measurement_uid; ``acquisitionSystemInformation``
  ``systemFieldStrength_T`` and ``receiverChannels``; ``encoding[0]``: ``encodedSpace/matrixSize`` x = readout
  samples incl. oversampling, y = n_profiles; ``reconSpace`` matrix (nx, ny) and ``fieldOfView_mm`` (read, phase,
  z = slice thickness); ``encodedSpace/fieldOfView_mm/x`` = read FOV x oversampling; ``trajectory`` radial;
  ``encodingLimits`` (kspace_encoding_step_1, contrast, slice, repetition); ``sequenceParameters`` TR, TE (one per
  echo), flipAngle_deg; ``trajectoryDescription`` with identifier ``smart_radial`` and our user parameters:
  Long ``acceleration``, ``oversampling``, ``white_marker_first_echo``, ``center_sample``,
  ``center_sample_in_acquisition_order``, ``echo_reversed_<e>``; Double ``white_marker_cycles``,
  ``acquisition_tick_us``, ``sample_time_us``, ``echo_center_sample_<e>``, ``angle_<p>``, ``b0_dir_<c>``,
  ``plane<i>_<vector>_<c>``.
- Acquisitions: one per ReadoutLine, header fields by their MRD names; ``traj`` (trajectory_dimensions = 2)
  when the line has one; ``sent_ns`` in ``user_int[0]`` (low 32 bits) and ``user_int[1]`` (high 32 bits).
  MRD's ``center_sample`` counts in acquisition order: a reversed line's is ``number_of_samples - 1 -`` our
  (forward-order) ``ReadoutLine.center_sample``; the writer and the reader convert.

Files from other tools read too (the reader takes them as vendors and Gadgetron write them): what our user
parameters would give is taken from the acquisitions (angles, per-echo centres and reversal, the tick, the
acceleration, plane geometry, coils, dwell time), ``traj`` is the truth where present, counters and flags are
hints, and what cannot be known is a :class:`ProtocolError` naming it. Everything the reader infers, defaults
or tolerates is a :class:`MrdNote` on :attr:`MrdLines.notes` (and a log line).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import os
import time
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import h5py
import ismrmrd
import ismrmrd.xsd as mrdxml
import numpy as np
from ismrmrd.hdf5 import acquisition_header_dtype

from . import limits
from .codec import from_dict, header_from_dict, to_dict
from .consistency import CENTER_TOLERANCE, DIRECTION_TOLERANCE, check_line
from .errors import ProtocolError
from .messages import AcqFlag, EncodingIdx, Event, Level, PlaneGeometry, ReadoutLine, SequenceHeader
from .timebase import TICK_TOLERANCE, infer_tick_us, tick_error
from .trajectory import RADIAL_FIT_TOLERANCE, RadialLine, fit_radial_line

__all__ = [
    "TRAJECTORY_ID",
    "SKIPPED_KINDS",
    "header_to_xml",
    "header_from_xml",
    "write_mrd",
    "read_mrd",
    "read_truth_json",
    "MrdLines",
    "MrdNote",
]

logger = logging.getLogger(__name__)

TRAJECTORY_ID = "smart_radial"
DATASET = "dataset"  # the HDF5 group ismrmrd tools read by default
TRUTH_GROUP, TRUTH_NAME = "smarttrack", "truth_json"  # outside the MRD group, so MRD readers never see it
PLANE_VECTORS = (
    ("position", "position_mm"),
    ("read_dir", "read_dir"),
    ("phase_dir", "phase_dir"),
    ("slice_dir", "slice_dir"),
)
SENT_NS_USER_INT = (0, 1)  # user_int indices of sent_ns' low and high 32-bit halves
# Our files from before this parameter existed stored the forward-order centre on reversed lines too.
CENTER_ORDER_PARAMETER = "center_sample_in_acquisition_order"
# Proton gyromagnetic ratio / 2 pi, CODATA 2018: 42.577 478 518 MHz/T (for the required H1resonanceFrequency_Hz).
GAMMA_H1_HZ_PER_T = 42.577478518e6
# Acquisitions that are not imaging readouts of the tracking sequence, by kind: read_mrd skips them and counts
# each kind (``MrdLines.skipped``). An acquisition counts under the first kind whose flags it carries; those of
# another encoding space (``encoding_space_ref != 0``) count as ``other_encoding_space``.
OTHER_ENCODING_SPACE = "other_encoding_space"
SKIPPED_KINDS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("noise", (ismrmrd.ACQ_IS_NOISE_MEASUREMENT,)),
    ("calibration", (ismrmrd.ACQ_IS_PARALLEL_CALIBRATION,)),
    ("navigator", (ismrmrd.ACQ_IS_NAVIGATION_DATA,)),
    ("phase_correction", (ismrmrd.ACQ_IS_PHASECORR_DATA,)),
    ("dummy", (ismrmrd.ACQ_IS_DUMMYSCAN_DATA,)),
    ("feedback", (ismrmrd.ACQ_IS_HPFEEDBACK_DATA, ismrmrd.ACQ_IS_RTFEEDBACK_DATA)),
    ("surface_coil_correction", (ismrmrd.ACQ_IS_SURFACECOILCORRECTIONSCAN_DATA,)),
    ("phase_stabilization", (ismrmrd.ACQ_IS_PHASE_STABILIZATION_REFERENCE, ismrmrd.ACQ_IS_PHASE_STABILIZATION)),
)
SKIPPED_FLAGS = tuple(f for _, flags in SKIPPED_KINDS for f in flags)
# Two traj of one profile number whose angles differ by more than this are different spokes (the fit of a
# float32 traj is good to ~1e-6 rad).
ANGLE_TOLERANCE_RAD = 1e-3
CENTER_DECIMALS = 3  # a fitted k = 0 position is kept to 1/1000 sample
_U16 = 2**16 - 1
_BATCH = 512  # acquisitions per HDF5 read/write: bounded memory, few HDF5 calls
_SURVEY_BATCH = 16384  # acquisition headers per read when a file opens
_REVERSE_BIT = AcqFlag.IS_REVERSE.bit
# bytes of an acquisition header from sample_time_us to slice_dir: 13 float32, contiguous in MRD's layout
_GEOMETRY = slice(
    acquisition_header_dtype.fields["sample_time_us"][1], acquisition_header_dtype.fields["slice_dir"][1] + 12
)
_XML_PATHS = {  # codec field -> where it comes from in MRD, for error messages
    "measurement_uid": "measurementInformation.measurementID",
    "matrix": "encoding.reconSpace.matrixSize",
    "fov_mm": "encoding.reconSpace.fieldOfView_mm",
    "slice_thickness_mm": "encoding.reconSpace.fieldOfView_mm.z",
    "field_strength_t": "acquisitionSystemInformation.systemFieldStrength_T",
    "te_ms": "sequenceParameters.TE",
    "tr_ms": "sequenceParameters.TR",
    "flip_angle_deg": "sequenceParameters.flipAngle_deg",
    "n_samples": "encoding.encodedSpace.matrixSize.x",
    "n_profiles": "encoding.encodedSpace.matrixSize.y",
    "n_coils": "acquisitionSystemInformation.receiverChannels",
    "oversampling": "trajectoryDescription.oversampling",
    "acceleration": "trajectoryDescription.acceleration",
    "white_marker_first_echo": "trajectoryDescription.white_marker_first_echo",
    "white_marker_cycles": "trajectoryDescription.white_marker_cycles",
    "center_sample": "trajectoryDescription.center_sample",
    "sample_time_us": "trajectoryDescription.sample_time_us",
    "tick_us": "trajectoryDescription.acquisition_tick_us",
    "angles_rad": "trajectoryDescription.angle_<p>",
    "b0_dir": "trajectoryDescription.b0_dir_<c>",
    "planes": "trajectoryDescription.plane<i>_<vector>_<c>",
    "echo_center_samples": "trajectoryDescription.echo_center_sample_<e>",
    "echo_reversed": "trajectoryDescription.echo_reversed_<e>",
}


# ---------------------------------------------------------------------------------------------------- notes
@dataclass(frozen=True)
class MrdNote:
    """Something the reader inferred, defaulted, skipped or tolerated in a file: a printable Event to be.

    ``code`` is a snake_case Event code (protocol/README.md, "MRD files", lists them), ``level`` one of
    :class:`~smarttrack.protocol.messages.Level`, ``context`` scalars only (it becomes ``Event.context``).
    """

    code: str
    level: str
    message: str
    context: dict[str, str | int | float | bool] = field(default_factory=dict)

    def to_event(self, time_ns: int | None = None) -> Event:
        """This note as an :class:`~smarttrack.protocol.messages.Event` stamped ``time_ns`` (now if None)."""
        return Event(
            level=self.level,
            code=self.code,
            message=self.message,
            time_ns=time.time_ns() if time_ns is None else time_ns,
            context=dict(self.context),
        )


class _Notes(list):
    """The notes of one file: each is logged as it is added."""

    def __init__(self, source: str):
        super().__init__()
        self.source = source

    def add(self, code: str, level: str, message: str, **context: str | int | float | bool) -> None:
        note = MrdNote(code, level, message, context)
        self.append(note)
        logger.log(logging.WARNING if level == Level.WARNING else logging.INFO, "%s: %s", self.source, message)


# ----------------------------------------------------------------------------------------------- XML header
def _limit(maximum: int, center: int = 0) -> mrdxml.limitType:
    return mrdxml.limitType(minimum=0, maximum=maximum, center=center)


def _header_document(header: SequenceHeader, repetition_max: int | None) -> mrdxml.ismrmrdHeader:
    longs = {
        "acceleration": header.acceleration,
        "oversampling": header.oversampling,
        "white_marker_first_echo": header.white_marker_first_echo,
        "center_sample": header.center_sample,
        CENTER_ORDER_PARAMETER: 1,
    }
    longs.update({f"echo_reversed_{e}": int(r) for e, r in enumerate(header.echo_reversed)})
    doubles: dict[str, float] = {
        "white_marker_cycles": header.white_marker_cycles,
        "sample_time_us": header.sample_time_us,
    }
    if header.tick_us is not None:  # unknown: left out, so a reader infers it as we would
        doubles["acquisition_tick_us"] = header.tick_us
    doubles.update({f"echo_center_sample_{e}": c for e, c in enumerate(header.echo_center_samples)})
    doubles.update({f"b0_dir_{c}": v for c, v in zip("xyz", header.b0_dir, strict=True)})
    for i, plane in enumerate(header.planes):
        for name, attr in PLANE_VECTORS:
            doubles.update({f"plane{i}_{name}_{c}": v for c, v in zip("xyz", getattr(plane, attr), strict=True)})
    doubles.update({f"angle_{p}": a for p, a in enumerate(header.angles_rad)})
    nx, ny = header.matrix
    fov_read, fov_phase = header.fov_mm
    limits_ = mrdxml.encodingLimitsType(
        kspace_encoding_step_0=_limit(header.n_samples - 1, header.readout_center),
        kspace_encoding_step_1=_limit(header.n_profiles - 1),
        contrast=_limit(header.n_echoes - 1),
        slice=_limit(len(header.planes) - 1),
        repetition=None if repetition_max is None else _limit(repetition_max),
    )
    encoding = mrdxml.encodingType(
        encodedSpace=mrdxml.encodingSpaceType(
            matrixSize=mrdxml.matrixSizeType(x=header.n_samples, y=header.n_profiles, z=1),
            fieldOfView_mm=mrdxml.fieldOfViewMm(
                x=fov_read * header.oversampling, y=fov_phase, z=header.slice_thickness_mm
            ),
        ),
        reconSpace=mrdxml.encodingSpaceType(
            matrixSize=mrdxml.matrixSizeType(x=nx, y=ny, z=1),
            fieldOfView_mm=mrdxml.fieldOfViewMm(x=fov_read, y=fov_phase, z=header.slice_thickness_mm),
        ),
        encodingLimits=limits_,
        trajectory=mrdxml.trajectoryType(header.trajectory),
        trajectoryDescription=mrdxml.trajectoryDescriptionType(
            identifier=TRAJECTORY_ID,
            userParameterLong=[mrdxml.userParameterLongType(name=k, value=int(v)) for k, v in longs.items()],
            userParameterDouble=[mrdxml.userParameterDoubleType(name=k, value=float(v)) for k, v in doubles.items()],
            comment="smarttrack protocol v1; see protocol/README.md",
        ),
    )
    return mrdxml.ismrmrdHeader(
        measurementInformation=mrdxml.measurementInformationType(
            measurementID=header.measurement_uid,
            patientPosition=mrdxml.patientPositionType.HFS,
            protocolName="smarttrack",
        ),
        acquisitionSystemInformation=mrdxml.acquisitionSystemInformationType(
            systemFieldStrength_T=header.field_strength_t,
            receiverChannels=header.n_coils,
        ),
        experimentalConditions=mrdxml.experimentalConditionsType(
            H1resonanceFrequency_Hz=round(GAMMA_H1_HZ_PER_T * header.field_strength_t),
        ),
        encoding=[encoding],
        sequenceParameters=mrdxml.sequenceParametersType(
            TR=[header.tr_ms],
            TE=list(header.te_ms),
            flipAngle_deg=[header.flip_angle_deg],
        ),
    )


def header_to_xml(header: SequenceHeader, *, repetition_max: int | None = None) -> str:
    """The ISMRMRD XML header of ``header`` (the mapping of protocol/README.md, "MRD files").

    Parameters
    ----------
    header : SequenceHeader
        The measurement's header.
    repetition_max : int, optional
        Largest ``idx.repetition`` of the recorded lines, for ``encodingLimits/repetition``; left out when None
        (a live stream does not know it).

    Returns
    -------
    str
        XML text that :func:`header_from_xml` turns back into an equal SequenceHeader.
    """
    return mrdxml.ToXML(_header_document(header, repetition_max))


@dataclass
class _FromAcquisitions:
    """What a file's acquisitions say about the measurement, for what its XML lacks or contradicts."""

    n_coils: int | None = None  # active_channels of the first imaging acquisition
    uniform_coils: bool = True  # every imaging acquisition has n_coils channels
    sample_time_us: float | None = None
    center_sample: int | None = None  # forward order, of the first imaging acquisition
    planes: dict[int, PlaneGeometry] = field(default_factory=dict)
    angles: dict[int, float] = field(default_factory=dict)  # profile -> angle (rad) of its first traj
    angles_vary: tuple[int, int] = (0, 0)  # (profiles whose angle changes between frames, profiles compared)
    echo_centers: dict[int, float] = field(default_factory=dict)  # echo -> forward k = 0 of its first line
    echo_centers_from: str = ""  # "traj" or "center_sample"
    echo_reversed: dict[int, bool] = field(default_factory=dict)  # echo -> ACQ_IS_REVERSE of its first line
    max_contrast: int | None = None
    first_over_contrast: int | None = None  # first acquisition with the largest contrast
    frame_profiles: tuple[int, int, int] | None = None  # (profiles in most frames, frames with it, frames)
    tr_stamps: np.ndarray | None = None  # acquisition_time_stamp of the first line of each TR, acquisition order


def _user_parameters(enc: Any) -> tuple[str | None, dict[str, int], dict[str, float]]:
    desc = enc.trajectoryDescription
    if desc is None:
        return None, {}, {}
    return (
        desc.identifier,
        {p.name: p.value for p in desc.userParameterLong},
        {p.name: p.value for p in desc.userParameterDouble},
    )


def _required(value: Any, path: str) -> Any:
    if value is None or (isinstance(value, list) and not value):
        raise ProtocolError(path, "missing from the MRD XML header")
    return value


def _parse_xml(xml: str | bytes) -> Any:
    if isinstance(xml, bytes):
        xml = xml.decode("utf-8", errors="replace")
    if not isinstance(xml, str):
        raise ProtocolError("xml", f"expected XML text, got {type(xml).__name__}")
    try:
        return mrdxml.CreateFromDocument(xml)
    except Exception as exc:  # xsdata raises parser, converter and value errors alike for a bad document
        raise ProtocolError("xml", f"not a valid ISMRMRD header: {type(exc).__name__}: {exc}") from None


def _oversampling(enc: Any, longs: dict[str, int]) -> int:
    if "oversampling" in longs:
        return longs["oversampling"]
    # MRD convention: the encoded FOV along read is the recon FOV times the readout oversampling
    encoded, recon = enc.encodedSpace.fieldOfView_mm.x, enc.reconSpace.fieldOfView_mm.x
    ratio = encoded / recon if recon else math.nan
    if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) < 1e-3):
        raise ProtocolError(
            "encoding.encodedSpace.fieldOfView_mm.x",
            f"{encoded} mm is not an integer multiple of the recon FOV {recon} mm, so the "
            f"readout oversampling is unknown",
        )
    return round(ratio)


def _center_order_is_acquisition(ident: str | None, longs: dict[str, int]) -> bool:
    """Whether the file's ``center_sample`` counts in acquisition order (MRD's meaning; all but our old files)."""
    return ident != TRAJECTORY_ID or bool(longs.get(CENTER_ORDER_PARAMETER, 0))


def _angles(n_profiles: int, doubles: dict[str, float], found: _FromAcquisitions, notes: _Notes) -> list[float]:
    if all(f"angle_{p}" in doubles for p in range(n_profiles)):
        return [doubles[f"angle_{p}"] for p in range(n_profiles)]
    if not found.angles:
        raise ProtocolError(
            "angles_rad",
            f"the XML has no trajectoryDescription angle_0..angle_{n_profiles - 1} "
            f"and the acquisitions carry no traj to derive them from",
        )
    missing = [p for p in range(n_profiles) if p not in found.angles]
    if missing:
        raise ProtocolError(
            "angles_rad",
            f"no angle_<p> in the XML and no traj for profiles {missing[:8]}"
            f"{'...' if len(missing) > 8 else ''} ({len(missing)} of {n_profiles})",
        )
    notes.add(
        "angles_from_traj",
        Level.INFO,
        f"no angle table in the XML: the angles of the {n_profiles} profiles are those of each profile's first traj",
        n_profiles=n_profiles,
    )
    varying, compared = found.angles_vary
    if varying:
        notes.add(
            "traj_governs",
            Level.INFO,
            f"{varying} of {compared} profile numbers seen in more than one frame change angle between frames "
            f"(e.g. golden angle): the header's angle table holds the first angle of each profile, and every "
            f"line's own traj governs where it lies",
            profiles_varying=varying,
            profiles_compared=compared,
        )
    return [found.angles[p] for p in range(n_profiles)]


def _planes(doubles: dict[str, float], found: _FromAcquisitions, notes: _Notes) -> list[dict[str, list[float]]]:
    planes: list[dict[str, list[float]]] = []
    while f"plane{len(planes)}_position_x" in doubles:
        i = len(planes)
        try:
            planes.append({attr: [doubles[f"plane{i}_{name}_{c}"] for c in "xyz"] for name, attr in PLANE_VECTORS})
        except KeyError as exc:
            raise ProtocolError(
                f"trajectoryDescription.{exc.args[0]}",
                "missing; a plane needs all of position, read_dir, phase_dir and slice_dir",
            ) from None
    if planes:
        return planes
    if not found.planes:
        raise ProtocolError(
            "planes", "the XML has no plane<i>_* parameters and there are no acquisitions to take the geometry from"
        )
    if sorted(found.planes) != list(range(len(found.planes))):
        raise ProtocolError(
            "planes", f"acquisitions cover slices {sorted(found.planes)}, expected 0..{len(found.planes) - 1}"
        )
    notes.add(
        "planes_from_acquisitions",
        Level.INFO,
        f"plane geometry of {len(found.planes)} slice(s) taken from the first acquisition of each slice",
        n_planes=len(found.planes),
    )
    return [
        {
            "position_mm": list(g.position_mm),
            "read_dir": list(g.read_dir),
            "phase_dir": list(g.phase_dir),
            "slice_dir": list(g.slice_dir),
        }
        for _, g in sorted(found.planes.items())
    ]


def _echo_count(enc: Any, te_ms: list[float], found: _FromAcquisitions, notes: _Notes) -> None:
    """The TE list gives the echoes; ``encodingLimits.contrast`` disagreeing with it is said, or refused."""
    lim = enc.encodingLimits.contrast if enc.encodingLimits is not None else None
    if lim is None or lim.maximum is None or lim.maximum + 1 == len(te_ms):
        return
    n_limit, n_te = lim.maximum + 1, len(te_ms)
    if found.max_contrast is not None and found.max_contrast >= n_te:
        raise ProtocolError(
            "sequenceParameters.TE",
            f"{n_te} echo times, but encodingLimits.contrast says "
            f"{n_limit} echoes and acquisition[{found.first_over_contrast}] is echo "
            f"{found.max_contrast}: the echo count is unknown",
        )
    used = "" if found.max_contrast is None else f"; the lines use echoes 0..{found.max_contrast}"
    notes.add(
        "echo_count_mismatch",
        Level.WARNING,
        f"encodingLimits.contrast says {n_limit} echoes, "
        f"sequenceParameters.TE has {n_te}: using the {n_te} echo times{used}",
        n_echoes_te=n_te,
        n_echoes_limit=n_limit,
    )


def _acceleration(longs: dict[str, int], n_profiles: int, found: _FromAcquisitions, notes: _Notes) -> int:
    if "acceleration" in longs:
        return longs["acceleration"]
    if found.frame_profiles is not None:
        per_frame, n_with, n_frames = found.frame_profiles
        if 0 < per_frame < n_profiles and n_profiles % per_frame == 0:
            acceleration = n_profiles // per_frame
            notes.add(
                "acceleration_inferred",
                Level.INFO,
                f"no acceleration in the XML: {n_with} of {n_frames} "
                f"frames hold {per_frame} of the {n_profiles} profiles, so acceleration {acceleration}",
                acceleration=acceleration,
                profiles_per_frame=per_frame,
            )
            return acceleration
    notes.add(
        "header_default",
        Level.WARNING,
        "trajectoryDescription has no acceleration and the frames do not "
        "tell it: every repetition is taken as a full frame (acceleration 1)",
        parameter="acceleration",
    )
    return 1


def _tick_us(doubles: dict[str, float], tr_ms: float, found: _FromAcquisitions, notes: _Notes) -> float | None:
    """The declared tick, checked against the stamps; else the tick inferred from them; never a silent default."""
    # the stamps as ints, as timebase takes them
    stamps: list[int] | None = None if found.tr_stamps is None else found.tr_stamps.tolist()
    n_trs = 0 if stamps is None else len(stamps)
    declared = doubles.get("acquisition_tick_us")
    if declared is not None:
        error = None if stamps is None else tick_error(stamps, tr_ms, declared)
        if stamps is not None and error is not None and abs(error) > TICK_TOLERANCE:
            inferred = infer_tick_us(stamps, tr_ms)
            inferred_tick = math.nan if inferred is None else float(inferred)
            notes.add(
                "tick_mismatch",
                Level.WARNING,
                f"acquisition_tick_us {declared:g} us and TR {tr_ms:g} ms "
                f"disagree with the time stamps of {n_trs} TRs by {100 * error:+.0f} % (the stamps say "
                f"{inferred_tick:.4g} us a tick); keeping the declared tick",
                tick_us=float(declared),
                inferred_tick_us=inferred_tick,
                relative_error=float(error),
                n_trs=n_trs,
            )
        return declared
    inferred = None if stamps is None else infer_tick_us(stamps, tr_ms)
    if inferred is None:
        notes.add(
            "tick_unknown",
            Level.WARNING,
            f"no acquisition_tick_us in the XML and the time stamps of {n_trs} "
            f"TRs cannot give it: the tick is unknown (tick_us None)",
            n_trs=n_trs,
        )
        return None
    notes.add(
        "tick_inferred",
        Level.INFO,
        f"no acquisition_tick_us in the XML: {inferred:.4g} us a tick, "
        f"inferred from the time stamps of {n_trs} TRs against TR {tr_ms:g} ms",
        tick_us=float(inferred),
        n_trs=n_trs,
        tr_ms=float(tr_ms),
    )
    return inferred


def _echo_parameters(
    longs: dict[str, int],
    doubles: dict[str, float],
    n_echoes: int,
    fill: bool,
    found: _FromAcquisitions,
    default_center: int,
    notes: _Notes,
) -> tuple[list, list]:
    """``echo_center_samples`` and ``echo_reversed``: from the XML, else (files of other tools) the lines."""
    centers = [doubles.get(f"echo_center_sample_{e}") for e in range(n_echoes)]
    reversed_ = [longs.get(f"echo_reversed_{e}") for e in range(n_echoes)]
    for name, values in (("echo_center_sample", centers), ("echo_reversed", reversed_)):
        given = [v is not None for v in values]
        if any(given) and not all(given):
            raise ProtocolError(
                f"trajectoryDescription.{name}_{given.index(False)}",
                f"missing; give {name}_<e> for all {n_echoes} echoes or none",
            )
    centers_out = centers if centers[0] is not None else []
    reversed_out = [bool(v) for v in reversed_] if reversed_[0] is not None else []
    if not fill or (centers_out and reversed_out):
        return centers_out, reversed_out
    unseen = [e for e in range(n_echoes) if e not in found.echo_reversed]
    if not centers_out:
        centers_out = [found.echo_centers.get(e, float(default_center)) for e in range(n_echoes)]
        notes.add(
            "echo_centers_from_acquisitions",
            Level.INFO,
            f"per-echo k = 0 (forward order) from each echo's "
            f"first {found.echo_centers_from or 'line'}: {', '.join(f'{c:g}' for c in centers_out)}",
            echo_center_samples=",".join(f"{c:g}" for c in centers_out),
            source=found.echo_centers_from,
        )
    if not reversed_out:
        reversed_out = [found.echo_reversed.get(e, e % 2 == 1) for e in range(n_echoes)]
        notes.add(
            "echo_reversal_from_acquisitions",
            Level.INFO,
            "readout direction of each echo from its first "
            "line's ACQ_IS_REVERSE: " + ", ".join("reversed" if r else "forward" for r in reversed_out),
            echo_reversed=",".join(str(int(r)) for r in reversed_out),
        )
    if unseen:
        notes.add(
            "echoes_without_lines",
            Level.WARNING,
            f"echoes {unseen} have no lines: their centre and direction are the defaults",
            echoes=",".join(map(str, unseen)),
        )
    return centers_out, reversed_out


def _b0_dir(doubles: dict[str, float], notes: _Notes) -> list[float]:
    if all(f"b0_dir_{c}" in doubles for c in "xyz"):
        return [doubles[f"b0_dir_{c}"] for c in "xyz"]
    notes.add(
        "header_default",
        Level.INFO,
        "no b0_dir_x/y/z in the XML: B0 along z, as MRD's patient coordinates have it",
        parameter="b0_dir",
    )
    return [0.0, 0.0, 1.0]


def _header_from_document(doc: Any, found: _FromAcquisitions | None, source: str, notes: _Notes) -> SequenceHeader:
    enc = _required(doc.encoding, "encoding")[0]
    if len(doc.encoding) > 1:
        notes.add(
            "encodings_ignored",
            Level.WARNING,
            f"{len(doc.encoding)} encodings; using encoding 0 only (acquisitions of the others are skipped)",
            n_encodings=len(doc.encoding),
        )
    if enc.trajectory != mrdxml.trajectoryType.RADIAL:
        raise ProtocolError("encoding.trajectory", f"{enc.trajectory.value!r}: smarttrack needs 'radial'")
    ident, longs, doubles = _user_parameters(enc)
    ours = ident == TRAJECTORY_ID
    found = found or _FromAcquisitions()
    system = doc.acquisitionSystemInformation
    seq = _required(doc.sequenceParameters, "sequenceParameters")
    recon, n_profiles = enc.reconSpace, enc.encodedSpace.matrixSize.y

    def default(name: str, table: dict[str, Any], value: Any) -> Any:
        """A user parameter the XML may lack: a documented default, said out loud."""
        if name in table:
            return table[name]
        notes.add(
            "header_default",
            Level.WARNING,
            f"trajectoryDescription has no {name}, using the default {value!r}",
            parameter=name,
        )
        return value

    def from_acquisitions(xml_value: Any, found_value: Any, path: str) -> Any:
        if xml_value is not None:
            return xml_value
        if found_value is None:
            raise ProtocolError(path, "not in the MRD XML header, and no acquisition to take it from")
        notes.add(
            "header_from_acquisitions",
            Level.INFO,
            f"{path} not in the XML, taken from the first acquisition: {found_value!r}",
            parameter=path,
        )
        return found_value

    info = doc.measurementInformation
    uid = info.measurementID if info is not None and info.measurementID else None
    if uid is None:
        uid = os.path.splitext(os.path.basename(source))[0] or "mrd"
        notes.add(
            "header_default",
            Level.WARNING,
            f"no measurementInformation.measurementID, using {uid!r}",
            parameter="measurementID",
        )
    if not ours:
        notes.add(
            "foreign_file",
            Level.INFO,
            f"trajectoryDescription is not {TRAJECTORY_ID!r}: read as a file "
            f"from another tool (center_sample in acquisition order, traj is the truth)",
        )
    te_ms = _required(seq.TE, "sequenceParameters.TE")
    tr_ms = _required(seq.TR, "sequenceParameters.TR")[0]
    _echo_count(enc, te_ms, found, notes)
    n_coils = system.receiverChannels or None if system else None
    if n_coils is not None and found.n_coils is not None and found.uniform_coils and found.n_coils != n_coils:
        notes.add(
            "receiver_channels_mismatch",
            Level.WARNING,
            f"receiverChannels is {n_coils}, every imaging "
            f"acquisition has {found.n_coils} active channels: using {found.n_coils} coils",
            receiver_channels=n_coils,
            active_channels=found.n_coils,
        )
        n_coils = found.n_coils
    center_sample = from_acquisitions(
        longs.get("center_sample"), found.center_sample, "trajectoryDescription.center_sample"
    )
    n_samples = enc.encodedSpace.matrixSize.x
    centers, reversed_ = _echo_parameters(
        longs,
        doubles,
        len(te_ms),
        not ours and found.n_coils is not None,
        found,
        n_samples // 2 if center_sample < 0 else center_sample,
        notes,
    )
    d = {
        "v": 1,
        "type": "header",
        "measurement_uid": uid,
        "matrix": [recon.matrixSize.x, recon.matrixSize.y],
        "fov_mm": [recon.fieldOfView_mm.x, recon.fieldOfView_mm.y],
        "slice_thickness_mm": recon.fieldOfView_mm.z,
        "field_strength_t": _required(
            system and system.systemFieldStrength_T, "acquisitionSystemInformation.systemFieldStrength_T"
        ),
        "te_ms": te_ms,
        "tr_ms": tr_ms,
        "n_samples": n_samples,
        "oversampling": _oversampling(enc, longs),
        "sample_time_us": from_acquisitions(
            doubles.get("sample_time_us"), found.sample_time_us, "trajectoryDescription.sample_time_us"
        ),
        "n_profiles": n_profiles,
        "acceleration": _acceleration(longs, n_profiles, found, notes),
        "n_coils": from_acquisitions(n_coils, found.n_coils, "acquisitionSystemInformation.receiverChannels"),
        "angles_rad": _angles(n_profiles, doubles, found, notes),
        "white_marker_first_echo": default("white_marker_first_echo", longs, SequenceHeader.white_marker_first_echo),
        "white_marker_cycles": default("white_marker_cycles", doubles, SequenceHeader.white_marker_cycles),
        "trajectory": enc.trajectory.value,
        "center_sample": center_sample,
        # MRD's patient coordinates put B0 along z
        "b0_dir": _b0_dir(doubles, notes),
        "planes": _planes(doubles, found, notes),
        "flip_angle_deg": seq.flipAngle_deg[0]
        if seq.flipAngle_deg
        else default("flipAngle_deg", {}, SequenceHeader.flip_angle_deg),
        "tick_us": _tick_us(doubles, tr_ms, found, notes),
        "echo_center_samples": centers,
        "echo_reversed": reversed_,
    }
    try:
        return header_from_dict(d)
    except ProtocolError as exc:
        path = _XML_PATHS.get(exc.field.split("[")[0].split(".")[0])
        raise ProtocolError(f"{path} ({exc.field})" if path else exc.field, exc.reason) from None


def header_from_xml(xml: str | bytes) -> SequenceHeader:
    """A SequenceHeader from ISMRMRD XML text, validated as a decoded header is.

    The XML must carry everything itself (as :func:`header_to_xml` writes it); a file whose XML lacks the
    per-profile angles or plane geometry needs :func:`read_mrd`, which takes them from the acquisitions. Without
    ``acquisition_tick_us`` the tick is None (unknown: :func:`read_mrd` infers it from the time stamps).

    Raises
    ------
    ProtocolError
        Naming the XML element (and the header field) that is missing or wrong.
    """
    return _header_from_document(_parse_xml(xml), None, "<xml>", _Notes("<xml>"))


# ------------------------------------------------------------------------------------ what the acquisitions say
@dataclass
class _Survey:
    """The acquisition headers of a file, read once when it opens (no data, no traj).

    The per-line columns cover the imaging acquisitions only, in acquisition order.
    """

    imaging: np.ndarray  # (n_acquisitions,) bool: read as ReadoutLines; the others are skipped
    skipped: dict[str, int]  # kind -> acquisitions skipped
    index: np.ndarray  # acquisition index of each imaging acquisition
    reverse: np.ndarray  # ACQ_IS_REVERSE
    stamp: np.ndarray  # acquisition_time_stamp
    profile: np.ndarray
    contrast: np.ndarray
    repetition: np.ndarray
    slice: np.ndarray
    center: np.ndarray  # center_sample as stored
    n_samples: np.ndarray
    channels: np.ndarray  # active_channels
    traj_dims: np.ndarray
    mask_channels: np.ndarray  # channels set in channel_mask (0: none set)
    mask_conflict: tuple[int, int] | None  # two acquisitions whose non-zero channel masks differ
    first_head: dict[int, np.void]  # slice -> header of its first imaging acquisition


def _popcount(masks: np.ndarray) -> np.ndarray:
    """Set bits of each row of ``masks`` (m, words) uint64."""
    return np.unpackbits(np.ascontiguousarray(masks).view(np.uint8), axis=1).sum(axis=1, dtype=np.int64)


def _survey(dset: h5py.Dataset) -> _Survey:
    n = len(dset)
    names = [OTHER_ENCODING_SPACE] + [name for name, _ in SKIPPED_KINDS]
    bits = [0] + [sum(1 << (f - 1) for f in flags) for _, flags in SKIPPED_KINDS]
    counts = np.zeros(len(names), np.int64)
    imaging = np.zeros(n, bool)
    columns: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
            "index",
            "reverse",
            "stamp",
            "profile",
            "contrast",
            "repetition",
            "slice",
            "center",
            "n_samples",
            "channels",
            "traj_dims",
            "mask_channels",
        )
    }
    first_head: dict[int, np.void] = {}
    first_mask: tuple[int, np.ndarray] | None = None
    mask_conflict: tuple[int, int] | None = None
    for start in range(0, n, _SURVEY_BATCH):
        heads = dset.fields("head")[start : start + _SURVEY_BATCH]
        flags = heads["flags"]
        kind = np.where(heads["encoding_space_ref"] != 0, 0, -1)
        for k in range(1, len(names)):
            kind[(kind < 0) & (flags & np.uint64(bits[k]) != 0)] = k
        counts += np.bincount(kind[kind >= 0], minlength=len(names))
        keep = kind < 0
        imaging[start : start + len(heads)] = keep
        h = heads[keep]
        idx = h["idx"]
        masks = h["channel_mask"]
        for name, values in (
            ("index", np.flatnonzero(keep) + start),
            ("reverse", h["flags"] & _REVERSE_BIT != 0),
            ("stamp", h["acquisition_time_stamp"]),
            ("profile", idx["kspace_encode_step_1"]),
            ("contrast", idx["contrast"]),
            ("repetition", idx["repetition"]),
            ("slice", idx["slice"]),
            ("center", h["center_sample"]),
            ("n_samples", h["number_of_samples"]),
            ("channels", h["active_channels"]),
            ("traj_dims", h["trajectory_dimensions"]),
            ("mask_channels", _popcount(masks)),
        ):
            columns[name].append(np.asarray(values))
        for s, i in zip(*np.unique(idx["slice"], return_index=True), strict=True):
            first_head.setdefault(int(s), h[i].copy())
        if mask_conflict is None:
            nonzero = np.flatnonzero(masks.any(axis=1))
            if nonzero.size:
                if first_mask is None:
                    first_mask = (int(np.flatnonzero(keep)[nonzero[0]] + start), masks[nonzero[0]].copy())
                differ = nonzero[(masks[nonzero] != first_mask[1]).any(axis=1)]
                if differ.size:
                    mask_conflict = (first_mask[0], int(np.flatnonzero(keep)[differ[0]] + start))
    cols = {name: np.concatenate(v) if v else np.zeros(0, np.int64) for name, v in columns.items()}
    for name in cols:
        if name != "reverse":
            cols[name] = cols[name].astype(np.int64)
    skipped = {names[k]: int(c) for k, c in enumerate(counts) if c}
    return _Survey(imaging=imaging, skipped=skipped, mask_conflict=mask_conflict, first_head=first_head, **cols)


def _read_traj(dset: h5py.Dataset, rows: Iterable[int]) -> dict[int, np.ndarray]:
    """The raw ``traj`` (flat float32) of the given acquisitions, one contiguous read per batch of rows."""
    rows = sorted(set(rows))
    out: dict[int, np.ndarray] = {}
    traj = dset.fields("traj")
    i = 0
    while i < len(rows):
        lo = rows[i]
        j = i
        while j + 1 < len(rows) and rows[j + 1] < lo + _BATCH:
            j += 1
        block = traj[lo : rows[j] + 1]
        for r in rows[i : j + 1]:
            out[r] = block[r - lo]
        i = j + 1
    return out


def _fit(raw_traj: np.ndarray, n_samples: int, dims: int, reverse: bool, where: str) -> RadialLine:
    """The radial line a traj describes, in forward order; a traj that is not one is refused naming it."""
    if raw_traj.size != n_samples * dims:
        raise ProtocolError(
            f"{where}.traj",
            f"{raw_traj.size} values, expected number_of_samples * trajectory_dimensions = {n_samples * dims}",
        )
    k = raw_traj.reshape(n_samples, dims)[:, :2]
    line = fit_radial_line(k[::-1] if reverse else k)
    if not line.residual <= RADIAL_FIT_TOLERANCE:
        raise ProtocolError(
            f"{where}.traj",
            f"not a straight radial line k[s] = (s - c) / number_of_samples * "
            f"(cos, sin) in cycles per pixel (off by {line.residual:.3g})",
        )
    return line


def _first_per(values: np.ndarray, among: np.ndarray | None = None) -> dict[int, int]:
    """value -> position (into the survey columns) of its first occurrence, optionally among a mask."""
    pos = np.arange(values.size) if among is None else np.flatnonzero(among)
    uniq, first = np.unique(values[pos], return_index=True)
    return {int(u): int(pos[f]) for u, f in zip(uniq, first, strict=True)}


def _second_frame_of_profile(sv: _Survey, first: dict[int, int], among: np.ndarray) -> dict[int, int]:
    """profile -> position of its first line (among a mask) in another (slice, repetition) than ``first``'s, of
    the same echo."""
    if not first:
        return {}
    profiles = np.fromiter(first, dtype=np.int64)
    firsts = np.fromiter(first.values(), dtype=np.int64)
    lookup = np.full(int(sv.profile.max()) + 1, -1, np.int64)
    lookup[profiles] = firsts
    f = lookup[sv.profile]
    other_frame = (sv.slice != sv.slice[f]) | (sv.repetition != sv.repetition[f])
    other = among & (f >= 0) & (sv.contrast == sv.contrast[f]) & other_frame
    return _first_per(sv.profile, other)


def _from_acquisitions(dset: h5py.Dataset, sv: _Survey, doc: Any, notes: _Notes) -> _FromAcquisitions:
    """What the XML may lack, from the survey and the few traj that tell it; the tolerance notes on the way."""
    found = _FromAcquisitions()
    if sv.skipped:
        total = sum(sv.skipped.values())
        notes.add(
            "acquisitions_skipped",
            Level.INFO,
            f"{total} acquisitions that are not imaging readouts skipped: "
            + ", ".join(f"{c} {k}" for k, c in sv.skipped.items()),
            total=total,
            **sv.skipped,
        )
    if sv.index.size == 0 or not doc.encoding:
        return found
    enc = doc.encoding[0]
    ident, longs, doubles = _user_parameters(enc)
    acq_order = _center_order_is_acquisition(ident, longs)
    _channel_notes(sv, notes)
    found.n_coils = int(sv.channels[0])
    found.uniform_coils = bool((sv.channels == found.n_coils).all())
    head = sv.first_head[int(sv.slice[0])]
    found.sample_time_us = _f32(head["sample_time_us"]) or None
    found.center_sample = _forward_center(int(sv.center[0]), int(sv.n_samples[0]), bool(sv.reverse[0]), acq_order)
    found.planes = {
        s: PlaneGeometry(*_geometry(h.tobytes()[_GEOMETRY])[1:])
        for s, h in sv.first_head.items()
        if s < limits.MAX_PLANES
    }
    found.max_contrast = int(sv.contrast.max())
    found.first_over_contrast = int(sv.index[np.argmax(sv.contrast)])
    found.tr_stamps = _tr_stamps(sv)
    found.frame_profiles = _frame_profiles(sv)
    # the traj the header needs: each profile's first (angles) and one in a later frame (do angles vary?), each
    # echo's first (its k = 0)
    n_profiles = enc.encodedSpace.matrixSize.y
    need_angles = not all(f"angle_{p}" in doubles for p in range(n_profiles))
    has_traj = sv.traj_dims >= 2
    angle_first = _first_per(sv.profile, has_traj) if need_angles else {}
    angle_second = _second_frame_of_profile(sv, angle_first, has_traj) if need_angles else {}
    n_echoes = len(doc.sequenceParameters.TE or []) if doc.sequenceParameters else 0
    fill_echoes = ident != TRAJECTORY_ID  # our files say it in the XML (or mean the defaults)
    echo_first = _first_per(sv.contrast) if fill_echoes else {}
    echo_traj = _first_per(sv.contrast, has_traj) if fill_echoes else {}
    wanted = sorted({*angle_first.values(), *angle_second.values(), *echo_traj.values()})
    trajs = _read_traj(dset, (int(sv.index[p]) for p in wanted))
    fits: dict[int, RadialLine] = {}
    for p in wanted:  # in acquisition order, so the first bad traj is the one named
        i = int(sv.index[p])
        fits[p] = _fit(trajs[i], int(sv.n_samples[p]), int(sv.traj_dims[p]), bool(sv.reverse[p]), f"acquisition[{i}]")
    found.angles = {prof: fits[p].angle_rad for prof, p in angle_first.items() if prof < n_profiles}
    varying = sum(
        _angle_apart(fits[p].angle_rad, found.angles[prof]) > ANGLE_TOLERANCE_RAD
        for prof, p in angle_second.items()
        if prof in found.angles
    )
    found.angles_vary = (int(varying), len([p for p in angle_second if p in found.angles]))
    for e, p in echo_first.items():
        if e >= max(n_echoes, 1):
            continue
        found.echo_reversed[e] = bool(sv.reverse[p])
        if e in echo_traj:
            found.echo_centers[e] = round(fits[echo_traj[e]].center, CENTER_DECIMALS)
            found.echo_centers_from = "traj"
        else:
            found.echo_centers[e] = float(
                _forward_center(int(sv.center[p]), int(sv.n_samples[p]), bool(sv.reverse[p]), acq_order)
            )
            found.echo_centers_from = found.echo_centers_from or "center_sample"
    return found


def _angle_apart(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def _forward_center(center: int, n_samples: int, reverse: bool, acquisition_order: bool) -> int:
    """MRD's ``center_sample`` (acquisition order, or forward order in our old files) in forward order."""
    return n_samples - 1 - center if reverse and acquisition_order else center


def _channel_notes(sv: _Survey, notes: _Notes) -> None:
    """channel_mask is a hint: the data's rows are the coils. A mask that changes between lines would mix coils."""
    if sv.mask_conflict is not None:
        a, b = sv.mask_conflict
        raise ProtocolError(
            f"acquisition[{b}].channel_mask",
            f"differs from acquisition[{a}]'s: the coils of the "
            f"data rows change between lines, so they cannot be combined",
        )
    empty = int((sv.mask_channels == 0).sum())
    if empty:
        notes.add(
            "channel_mask_empty",
            Level.INFO,
            f"channel_mask is 0 in {empty} of {sv.index.size} imaging "
            f"acquisitions: their coils are the active_channels rows of the data",
            n_acquisitions=empty,
        )
    odd = np.flatnonzero((sv.mask_channels != 0) & (sv.mask_channels != sv.channels))
    if odd.size:
        p = int(odd[0])
        notes.add(
            "channel_mask_mismatch",
            Level.WARNING,
            f"channel_mask sets {int(sv.mask_channels[p])} channels but "
            f"active_channels is {int(sv.channels[p])} in {odd.size} acquisitions (first acquisition"
            f"[{int(sv.index[p])}]): the coils are the active_channels rows of the data",
            n_acquisitions=int(odd.size),
            first=int(sv.index[p]),
        )


def _tr_stamps(sv: _Survey) -> np.ndarray:
    """The stamp of each TR's first line: one per (slice, repetition, profile), in acquisition order."""
    key = (sv.slice << 40) | (sv.repetition << 20) | sv.profile
    _, first = np.unique(key, return_index=True)
    return sv.stamp[np.sort(first)]


def _frame_profiles(sv: _Survey) -> tuple[int, int, int]:
    """(profiles in most frames, frames with that many, frames): a frame is one (slice, repetition)."""
    frames = np.unique(np.stack([(sv.slice << 20) | sv.repetition, sv.profile]), axis=1)[0]
    _, per_frame = np.unique(frames, return_counts=True)
    sizes, n_with = np.unique(per_frame, return_counts=True)
    best = int(np.argmax(n_with))
    return int(sizes[best]), int(n_with[best]), int(per_frame.size)


# ------------------------------------------------------------------------------------------- acquisitions
def _acquisition(line: ReadoutLine, uid32: int) -> ismrmrd.Acquisition:
    idx = line.idx
    if idx.repetition > _U16:
        raise ProtocolError("idx.repetition", f"{idx.repetition} exceeds MRD's uint16 counter ({_U16})")
    lo, hi = np.array([line.sent_ns & 0xFFFFFFFF, line.sent_ns >> 32], dtype=np.uint32).view(np.int32)
    user_int = [0] * ismrmrd.USER_INTS
    user_int[SENT_NS_USER_INT[0]], user_int[SENT_NS_USER_INT[1]] = int(lo), int(hi)
    acq = ismrmrd.Acquisition.from_array(
        np.ascontiguousarray(line.data, dtype=np.complex64),
        None if line.traj is None else np.ascontiguousarray(line.traj, dtype=np.float32),
        version=1,
        flags=line.flags,
        measurement_uid=uid32,
        scan_counter=line.scan_counter,
        acquisition_time_stamp=line.acquisition_time_stamp,
        # MRD counts the centre in acquisition order (our lines: forward order)
        center_sample=_forward_center(line.center_sample, line.number_of_samples, line.has(AcqFlag.IS_REVERSE), True),
        sample_time_us=line.sample_time_us,
        position=tuple(line.position),
        read_dir=tuple(line.read_dir),
        phase_dir=tuple(line.phase_dir),
        slice_dir=tuple(line.slice_dir),
        idx=ismrmrd.EncodingCounters(
            kspace_encode_step_1=idx.kspace_encode_step_1,
            contrast=idx.contrast,
            repetition=idx.repetition,
            slice=idx.slice,
        ),
        user_int=tuple(user_int),
    )
    for c in range(line.active_channels):
        acq.setChannelActive(c)
    return acq


def _validated(line: ReadoutLine, header: SequenceHeader, where: str) -> ReadoutLine:
    """The line through the wire validation and the header check; errors prefixed with ``where``."""
    try:
        checked = from_dict(to_dict(line, arrays=True), ReadoutLine)
        check_line(checked, header)
    except ProtocolError as exc:
        raise ProtocolError(f"{where}.{exc.field}", exc.reason) from None
    except TypeError as exc:  # to_dict refuses wrong dtypes
        raise ProtocolError(where, str(exc)) from None
    return checked


def write_mrd(
    path: str | os.PathLike, header: SequenceHeader, lines: Iterable[ReadoutLine], *, truth_json: str | None = None
) -> int:
    """Record a measurement as an ISMRMRD HDF5 file (group ``dataset``), overwriting ``path``.

    Parameters
    ----------
    path : path-like
        The ``.h5`` file to create.
    header : SequenceHeader
        The measurement's header; written as the XML header (:func:`header_to_xml`).
    lines : iterable of ReadoutLine
        Consumed once, in order, and written in batches (a generator of any length is fine). Each is
        validated as the decoder and :func:`~smarttrack.protocol.consistency.check_line` would. A reversed
        line's ``center_sample`` is written in MRD's acquisition order (``number_of_samples - 1 -`` ours).
    truth_json : str, optional
        Ground truth of a simulated scenario, stored as ``/smarttrack/truth_json`` beside the MRD group
        (read it back with :func:`read_truth_json`).

    Returns
    -------
    int
        Number of acquisitions written.

    Raises
    ------
    ProtocolError
        ``lines[i].<field>`` for the first line that is invalid or contradicts ``header``; the file is then
        incomplete.
    """
    header = header_from_dict(to_dict(header))  # the header is validated like a decoded one
    uid32 = zlib.crc32(header.measurement_uid.encode())  # MRD's acquisition measurement_uid is a uint32
    n, repetition_max, batch = 0, None, []
    with ismrmrd.File(os.fspath(path), "w") as f:
        container = f[DATASET]
        for line in lines:
            line = _validated(line, header, f"lines[{n}]")
            try:
                batch.append(_acquisition(line, uid32))
            except ProtocolError as exc:
                raise ProtocolError(f"lines[{n}].{exc.field}", exc.reason) from None
            repetition_max = max(repetition_max or 0, line.idx.repetition)
            n += 1
            if len(batch) == _BATCH:
                _append(container, batch, first=n == _BATCH)
                batch = []
        if batch:
            _append(container, batch, first=n <= _BATCH)
        container.header = _header_document(header, repetition_max)
    if truth_json is not None:
        if not isinstance(truth_json, str):
            raise TypeError(f"truth_json must be a str, got {type(truth_json).__name__}")
        with h5py.File(path, "a") as h5:
            h5.require_group(TRUTH_GROUP).create_dataset(TRUTH_NAME, data=truth_json, dtype=h5py.string_dtype())
    logger.info("wrote %d acquisitions to %s", n, os.fspath(path))
    return n


def _append(container: Any, batch: list, first: bool) -> None:
    if first:
        container.acquisitions = batch
    else:
        container.acquisitions.extend(batch)


def read_truth_json(path: str | os.PathLike) -> str | None:
    """The ground-truth JSON that :func:`write_mrd` stored, or None when the file has none."""
    with h5py.File(path, "r") as h5:
        group = h5.get(TRUTH_GROUP)
        if group is None or TRUTH_NAME not in group:
            return None
        value = group[TRUTH_NAME][()]
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def _f32(v: Any) -> float:
    """A float32 as the shortest decimal that rounds to it, so 2.6 written is 2.6 read."""
    return float(np.format_float_positional(np.float32(v), unique=True, trim="-"))


def _vec(v: Any) -> tuple[float, float, float]:
    x, y, z = v
    return _f32(x), _f32(y), _f32(z)


@functools.lru_cache(maxsize=4096)
def _geometry(raw: bytes) -> tuple[float, tuple, tuple, tuple, tuple]:
    """``sample_time_us, position, read_dir, phase_dir, slice_dir`` of an acquisition header's bytes
    ``[_GEOMETRY]``; cached, as every line of a plane repeats them."""
    v = np.frombuffer(raw, dtype="<f4")
    return _f32(v[0]), _vec(v[1:4]), _vec(v[4:7]), _vec(v[7:10]), _vec(v[10:13])


def _checked_row(head: np.void, raw: Any, where: str) -> tuple[int, int, int]:
    ns, nc, nt = int(head["number_of_samples"]), int(head["active_channels"]), int(head["trajectory_dimensions"])
    if not 1 <= ns <= limits.MAX_SAMPLES:
        raise ProtocolError(f"{where}.number_of_samples", f"{ns}, expected 1 to {limits.MAX_SAMPLES}")
    if not 1 <= nc <= limits.MAX_CHANNELS:
        raise ProtocolError(f"{where}.active_channels", f"{nc}, expected 1 to {limits.MAX_CHANNELS}")
    if raw["data"].size != 2 * ns * nc:
        raise ProtocolError(
            f"{where}.data",
            f"{raw['data'].size // 2} complex samples, expected active_channels * number_of_samples = {nc * ns}",
        )
    if raw["traj"].size != ns * nt:
        raise ProtocolError(
            f"{where}.traj",
            f"{raw['traj'].size} values, expected number_of_samples * trajectory_dimensions = {ns * nt}",
        )
    if nt == 1:
        raise ProtocolError(f"{where}.trajectory_dimensions", "1; a 2D radial traj needs 2 (or more)")
    return ns, nc, nt


# The batch checks float32 values, the per-line reader their shortest decimals (``_f32``, within 1e-7 of them):
# a batch tolerance this much tighter than the reader's keeps every line the batch passes one the reader passes.
_BATCH_MARGIN = 1e-6
_I64_MAX = 2**63 - 1


def _row_reduce(arrays: list[np.ndarray], ufunc: np.ufunc, width: int = 1) -> np.ndarray:
    """``ufunc`` over each of ``arrays`` (flat, each non-empty; ``width`` values a sample, of which the first two
    count), one concatenation and one ``reduceat`` for them all."""
    flat = np.concatenate(arrays)
    if width > 1:
        flat = np.abs(flat.reshape(-1, width)[:, :2]).max(axis=1)
        sizes = np.fromiter((a.size // width for a in arrays), np.int64, len(arrays))
    else:
        sizes = np.fromiter((a.size for a in arrays), np.int64, len(arrays))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return ufunc.reduceat(flat, starts, dtype=np.float64) if ufunc is np.add else ufunc.reduceat(flat, starts)


def _batch_checked(
    block: np.ndarray, header: SequenceHeader, ours: bool, acquisition_order: bool
) -> list[tuple | None]:
    """Every check the per-line reader makes (:func:`_checked_row`, the decoder's, :func:`check_line`), made on a
    batch of acquisitions at once.

    Returns, per acquisition, the values :meth:`MrdLines._fast_line` builds its line from when it passes them all,
    else None: that acquisition goes through the per-line reader, which raises the error naming what is wrong (or
    accepts a line within a hair of a tolerance). So a batch never accepts what the per-line reader refuses.
    """
    heads = block["head"]
    n = len(heads)
    out: list[tuple | None] = [None] * n
    if n == 0:
        return out
    ns = heads["number_of_samples"].astype(np.int64)
    nc = heads["active_channels"].astype(np.int64)
    nt = heads["trajectory_dimensions"].astype(np.int64)
    flags = heads["flags"]
    idx = heads["idx"]
    profile = idx["kspace_encode_step_1"].astype(np.int64)
    contrast = idx["contrast"].astype(np.int64)
    slice_ = idx["slice"].astype(np.int64)
    data_size = np.fromiter((d.size for d in block["data"]), np.int64, n)
    traj_size = np.fromiter((t.size for t in block["traj"]), np.int64, n)
    reverse = (flags & np.uint64(_REVERSE_BIT)) != 0
    n_echoes, n_planes = header.n_echoes, len(header.planes)
    # the header's own ranges imply the protocol limits (samples, channels, profiles, echoes, planes)
    ok = (
        (ns == header.n_samples)
        & (nc == header.n_coils)
        & (data_size == 2 * ns * nc)
        & (traj_size == ns * nt)
        & ((nt == 0) | (nt >= 2))
        & (profile < header.n_profiles)
        & (contrast < n_echoes)
        & (slice_ < n_planes)
    )
    echo = np.minimum(contrast, n_echoes - 1)
    plane = np.minimum(slice_, n_planes - 1)
    ok &= reverse == np.array([header.is_echo_reversed(e) for e in range(n_echoes)])[echo]
    stored = heads["center_sample"].astype(np.int64)
    center = np.where(reverse & acquisition_order, ns - 1 - stored, stored)
    ok &= (center >= 0) & (center <= ns - 1)
    echo_center = np.array([header.echo_center(e) for e in range(n_echoes)])[echo]
    ok &= (nt != 0) | (np.abs(center - echo_center) < CENTER_TOLERANCE - _BATCH_MARGIN)
    raw_heads = np.ascontiguousarray(heads).view(np.uint8).reshape(n, -1)
    geo_bytes = np.ascontiguousarray(raw_heads[:, _GEOMETRY])
    geo = geo_bytes.view("<f4").astype(np.float64)  # sample_time_us, position, read_dir, phase_dir, slice_dir
    ok &= np.isfinite(geo).all(axis=1) & (geo[:, 0] >= 0)
    dirs = geo[:, 4:13].reshape(n, 3, 3)
    ok &= (np.abs(np.linalg.norm(dirs, axis=2) - 1.0) <= 1e-3 - _BATCH_MARGIN).all(axis=1)
    plane_dirs = np.array([[p.read_dir, p.phase_dir, p.slice_dir] for p in header.planes], dtype=np.float64)
    ok &= (np.abs(dirs - plane_dirs[plane]) <= DIRECTION_TOLERANCE - _BATCH_MARGIN).all(axis=(1, 2))
    sent_ns = np.zeros(n, np.int64)
    if ours:
        halves = heads["user_int"][:, list(SENT_NS_USER_INT)].astype(np.int32).view(np.uint32).astype(np.int64)
        ok &= halves[:, 1] < 2**31  # sent_ns within int64, as the decoder requires
        sent_ns = np.where(ok, (halves[:, 1] << 32) | halves[:, 0], 0)
    rows = np.flatnonzero(ok)
    if rows.size:  # finite data, and traj finite within MAX_TRAJ_K cycles per pixel
        data = [block["data"][k] for k in rows]
        # One test of the whole batch; only a batch with a non-finite sample looks for its lines.
        if not np.isfinite(np.concatenate(data)).all():
            finite = np.isfinite(_row_reduce(data, np.add))
            ok[rows[~finite]] = False
    for dims in np.unique(nt[ok & (nt >= 2)]):
        rows = np.flatnonzero(ok & (nt == dims))
        k_max = _row_reduce([block["traj"][k] for k in rows], np.maximum, int(dims))
        ok[rows[~(k_max <= limits.MAX_TRAJ_K)]] = False  # NaN fails too
    columns = zip(
        heads["scan_counter"].tolist(),
        heads["acquisition_time_stamp"].tolist(),
        sent_ns.tolist(),
        flags.tolist(),
        profile.tolist(),
        contrast.tolist(),
        idx["repetition"].tolist(),
        slice_.tolist(),
        center.tolist(),
        ns.tolist(),
        nc.tolist(),
        nt.tolist(),
        strict=True,
    )
    for k, (row, good) in enumerate(zip(columns, ok.tolist(), strict=True)):
        if good:
            out[k] = (*row, geo_bytes[k].tobytes())
    return out


class MrdLines(Iterator[ReadoutLine]):
    """The ReadoutLines of an open MRD file, read a batch at a time; closes the file when exhausted.

    Use as an iterator, or as a context manager to close the file early. Imaging acquisitions only: those of
    the kinds in :data:`SKIPPED_KINDS` (noise, calibration, navigator, phase correction, dummy scans, feedback,
    surface-coil correction, phase stabilisation) and of another encoding space are skipped, counted per kind
    in ``skipped`` (``n_skipped`` in all).

    Attributes
    ----------
    notes : tuple of MrdNote
        What the reader inferred, defaulted, skipped or tolerated, known when the file opened (the header's
        notes included): ``[n.to_event() for n in lines.notes]`` are the Events to show an operator.
    skipped : dict of str to int
        Acquisitions skipped, per kind.
    n_acquisitions, n_skipped : int
        Acquisitions in the file, and those skipped.
    n_per_line : int
        Lines read so far through the per-line reader instead of from their checked batch (all of them with
        ``read_mrd(..., bulk=False)``; else those a batch check refused, to have the per-line reader name why).
    """

    def __init__(
        self,
        h5: ismrmrd.File,
        dset: h5py.Dataset | None,
        header: SequenceHeader,
        ours: bool,
        acquisition_order: bool,
        imaging: np.ndarray | None = None,
        skipped: dict[str, int] | None = None,
        notes: Iterable[MrdNote] = (),
    ):
        self._file = h5
        self._dset = dset
        self._header = header
        self._ours = ours
        self._acquisition_order = acquisition_order
        self._next = 0
        self._buffer: list[tuple[int, Any, tuple | None]] = []
        # False: every line through the per-line reader (:meth:`_line`), the reference the batch checks match
        self._bulk = True
        self.n_per_line = 0
        self.n_acquisitions = 0 if dset is None else len(dset)
        self._imaging = np.ones(self.n_acquisitions, bool) if imaging is None else imaging
        self.skipped = dict(skipped or {})
        self.n_skipped = int(self.n_acquisitions - self._imaging.sum())
        self.notes = tuple(notes)

    def __iter__(self) -> MrdLines:
        return self

    def __next__(self) -> ReadoutLine:
        while True:
            if not self._buffer:
                if self._file is None or self._next >= self.n_acquisitions:
                    self.close()
                    raise StopIteration
                self._read_batch()
                continue
            i, raw, fast = self._buffer.pop()
            try:
                if fast is not None:
                    return self._fast_line(raw, fast)
                self.n_per_line += 1
                return self._line(raw, f"acquisition[{i}]")
            except BaseException:
                self.close()
                raise

    def _read_batch(self) -> None:
        """The next ``_BATCH`` acquisitions in one HDF5 read, checked vectorised (:func:`_batch_checked`)."""
        assert self._dset is not None  # open: __next__ checked it
        stop = min(self._next + _BATCH, self.n_acquisitions)
        rows = np.flatnonzero(self._imaging[self._next : stop])
        if rows.size:
            block = self._dset[self._next : stop][rows]
            fast = _batch_checked(block, self._header, self._ours, self._acquisition_order) if self._bulk else None
            self._buffer = [
                (int(i) + self._next, block[k], None if fast is None else fast[k])
                for k, i in reversed(list(enumerate(rows)))
            ]
        self._next = stop

    def _fast_line(self, raw: Any, fast: tuple) -> ReadoutLine:
        """The ReadoutLine of an acquisition that passed every check of :func:`_batch_checked`: the line that
        :meth:`_line` gives, without its per-line validation (which the batch did)."""
        scan_counter, stamp, sent_ns, flags, profile, contrast, repetition, slice_, center, ns, nc, nt, geo = fast
        dwell, position, read_dir, phase_dir, slice_dir = _geometry(geo)
        data = raw["data"].view(np.complex64).reshape(nc, ns)
        data.flags.writeable = False  # as the decoder's lines: a view of what was read
        traj = None
        if nt:
            traj = np.ascontiguousarray(raw["traj"].reshape(ns, nt)[:, :2])
            traj.flags.writeable = False
        return ReadoutLine(
            measurement_uid=self._header.measurement_uid,
            scan_counter=scan_counter,
            acquisition_time_stamp=stamp,
            sent_ns=sent_ns,
            flags=flags,
            idx=EncodingIdx(kspace_encode_step_1=profile, contrast=contrast, repetition=repetition, slice=slice_),
            data=data,
            center_sample=center,
            position=position,
            read_dir=read_dir,
            phase_dir=phase_dir,
            slice_dir=slice_dir,
            sample_time_us=dwell,
            traj=traj,
        )

    def _line(self, raw: Any, where: str) -> ReadoutLine:
        head = raw["head"]
        ns, nc, nt = _checked_row(head, raw, where)
        flags = int(head["flags"])
        center = _forward_center(int(head["center_sample"]), ns, bool(flags & _REVERSE_BIT), self._acquisition_order)
        sent_ns = 0
        if self._ours:
            halves = np.asarray(head["user_int"][list(SENT_NS_USER_INT)], dtype=np.int32).view(np.uint32)
            sent_ns = int(halves[0]) | (int(halves[1]) << 32)
        idx = head["idx"]
        dwell, position, read_dir, phase_dir, slice_dir = _geometry(head.tobytes()[_GEOMETRY])
        line = ReadoutLine(
            measurement_uid=self._header.measurement_uid,
            scan_counter=int(head["scan_counter"]),
            acquisition_time_stamp=int(head["acquisition_time_stamp"]),
            sent_ns=sent_ns,
            flags=flags,
            idx=EncodingIdx(
                kspace_encode_step_1=int(idx["kspace_encode_step_1"]),
                contrast=int(idx["contrast"]),
                repetition=int(idx["repetition"]),
                slice=int(idx["slice"]),
            ),
            data=raw["data"].view(np.complex64).reshape(nc, ns),
            center_sample=center,
            position=position,
            read_dir=read_dir,
            phase_dir=phase_dir,
            slice_dir=slice_dir,
            sample_time_us=dwell,
            traj=np.ascontiguousarray(raw["traj"].reshape(ns, nt)[:, :2]) if nt else None,
        )
        return _validated(line, self._header, where)

    def close(self) -> None:
        """Close the file (idempotent); iteration then stops."""
        if self._file is not None:
            self._file.close()
            self._file, self._dset, self._buffer = None, None, []

    def __enter__(self) -> MrdLines:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter exit h5py may be gone already
            self.close()


def read_mrd(path: str | os.PathLike, *, bulk: bool = True) -> tuple[SequenceHeader, MrdLines]:
    """Open an ISMRMRD HDF5 file: its header now, its lines as a stream.

    Parameters
    ----------
    path : path-like
        An MRD ``.h5`` file with group ``dataset`` (``xml`` + ``data``), written by :func:`write_mrd` or by
        any tool that writes ISMRMRD.
    bulk : bool
        Check each batch of acquisitions vectorised and build the lines that pass from the batch (the default);
        False: every line through the per-line reader, the reference the batch path gives identical lines to
        (and the one that names what is wrong with a line either way).

    Returns
    -------
    header : SequenceHeader
        Validated as a decoded header is. For a file without our user parameters: the per-profile angles come
        from each profile's first ``traj``, the per-echo centres (forward order) from each echo's first traj
        (else its first ``center_sample``, converted from MRD's acquisition order), the readout direction of
        each echo from its first line's ACQ_IS_REVERSE, the acceleration from the profiles per frame, the
        plane geometry from the first acquisition of each slice, and without ``acquisition_tick_us`` the tick
        from the time stamps against TR (None when they cannot tell; never a silent default).
    lines : MrdLines
        Iterator of validated ReadoutLines (checked against ``header`` as
        :func:`~smarttrack.protocol.consistency.check_line` does), read ``_BATCH`` acquisitions at a time; the
        file stays open until it is exhausted or closed. ``lines.notes`` says what was inferred, defaulted,
        skipped or tolerated (:class:`MrdNote`, each also logged).

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    ProtocolError
        ``<file>`` for a file that is not MRD, else the XML element or ``acquisition[i].<field>`` at fault
        (lines raise it while iterating).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    try:
        h5 = ismrmrd.File(path, "r")
    except OSError as exc:
        raise ProtocolError("<file>", f"{path} is not an HDF5 file: {exc}") from None
    notes = _Notes(path)
    try:
        if DATASET not in h5:
            raise ProtocolError("<file>", f"{path} has no MRD group {DATASET!r}")
        container = h5[DATASET]
        if not container.has_header():
            raise ProtocolError("xml", f"{path} has no MRD XML header ({DATASET}/xml)")
        try:
            doc = container.header
        except Exception as exc:  # xsdata raises parser, converter and value errors alike
            raise ProtocolError("xml", f"not a valid ISMRMRD header: {type(exc).__name__}: {exc}") from None
        dset = container.acquisitions.data if container.has_acquisitions() else None
        survey = _survey(dset) if dset is not None else None
        found = _from_acquisitions(dset, survey, doc, notes) if survey is not None else None
        header = _header_from_document(doc, found, path, notes)
        ident, longs, _ = _user_parameters(doc.encoding[0])
    except BaseException:
        h5.close()
        raise
    lines = MrdLines(
        h5,
        dset,
        header,
        ident == TRAJECTORY_ID,
        _center_order_is_acquisition(ident, longs),
        None if survey is None else survey.imaging,
        None if survey is None else survey.skipped,
        notes,
    )
    lines._bulk = bulk
    return header, lines
