"""ISMRMRD (MRD) HDF5 files <-> SequenceHeader + ReadoutLines, so recorded streams replay and travel to Gadgetron/BART.

The mapping (protocol/README.md, "MRD files", is the table):

- XML header: ``measurementInformation/measurementID`` = measurement_uid; ``acquisitionSystemInformation``
  ``systemFieldStrength_T`` and ``receiverChannels``; ``encoding[0]``: ``encodedSpace/matrixSize`` x = readout
  samples incl. oversampling, y = n_profiles; ``reconSpace`` matrix (nx, ny) and ``fieldOfView_mm`` (read, phase,
  z = slice thickness); ``encodedSpace/fieldOfView_mm/x`` = read FOV x oversampling; ``trajectory`` radial;
  ``encodingLimits`` (kspace_encoding_step_1, contrast, slice, repetition); ``sequenceParameters`` TR, TE (one per
  echo), flipAngle_deg; ``trajectoryDescription`` with identifier ``smart_radial`` and our user parameters:
  Long ``acceleration``, ``oversampling``, ``white_marker_first_echo``, ``center_sample``; Double
  ``white_marker_cycles``, ``acquisition_tick_us``, ``sample_time_us``, ``angle_<p>``, ``b0_dir_<c>``,
  ``plane<i>_<vector>_<c>``.
- Acquisitions: one per ReadoutLine, header fields by their MRD names; ``traj`` (trajectory_dimensions = 2)
  when the line has one; ``sent_ns`` in ``user_int[0]`` (low 32 bits) and ``user_int[1]`` (high 32 bits).

Files from other tools read too: what our user parameters would give is taken from the acquisitions (angles
from ``traj``, plane geometry from the first line of each slice, coils, dwell time, centre sample), and what
cannot be known is a :class:`ProtocolError` naming it.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import h5py
import ismrmrd
import ismrmrd.xsd as mrdxml
import numpy as np
from ismrmrd.file import Acquisitions

from . import limits
from .codec import from_dict, header_from_dict, to_dict
from .consistency import check_line
from .errors import ProtocolError
from .messages import EncodingIdx, PlaneGeometry, ReadoutLine, SequenceHeader
from .trajectory import forward_order, radial_profile_k

__all__ = [
    "TRAJECTORY_ID",
    "header_to_xml",
    "header_from_xml",
    "write_mrd",
    "read_mrd",
    "read_truth_json",
    "MrdLines",
]

logger = logging.getLogger(__name__)

TRAJECTORY_ID = "smart_radial"
DATASET = "dataset"  # the HDF5 group ismrmrd tools read by default
TRUTH_GROUP, TRUTH_NAME = "smarttrack", "truth_json"  # outside the MRD group, so MRD readers never see it
PLANE_VECTORS = (("position", "position_mm"), ("read_dir", "read_dir"), ("phase_dir", "phase_dir"),
                 ("slice_dir", "slice_dir"))
SENT_NS_USER_INT = (0, 1)  # user_int indices of sent_ns' low and high 32-bit halves
# Proton gyromagnetic ratio / 2 pi, CODATA 2018: 42.577 478 518 MHz/T (for the required H1resonanceFrequency_Hz).
GAMMA_H1_HZ_PER_T = 42.577478518e6
# Acquisitions of these kinds are not imaging readouts of the tracking sequence; read_mrd skips them.
SKIPPED_FLAGS = (ismrmrd.ACQ_IS_NOISE_MEASUREMENT, ismrmrd.ACQ_IS_NAVIGATION_DATA, ismrmrd.ACQ_IS_PHASECORR_DATA,
                 ismrmrd.ACQ_IS_DUMMYSCAN_DATA, ismrmrd.ACQ_IS_PARALLEL_CALIBRATION,
                 ismrmrd.ACQ_IS_HPFEEDBACK_DATA, ismrmrd.ACQ_IS_RTFEEDBACK_DATA,
                 ismrmrd.ACQ_IS_SURFACECOILCORRECTIONSCAN_DATA)
_U16 = 2**16 - 1
_BATCH = 512  # acquisitions per HDF5 read/write: bounded memory, few HDF5 calls
_TRAJ_TOLERANCE = 1e-3  # cycles/pixel a traj may deviate from a straight radial line (float32 + rounding)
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
}


# ----------------------------------------------------------------------------------------------- XML header
def _limit(maximum: int, center: int = 0) -> mrdxml.limitType:
    return mrdxml.limitType(minimum=0, maximum=maximum, center=center)


def _header_document(header: SequenceHeader, repetition_max: int | None) -> mrdxml.ismrmrdHeader:
    longs = {"acceleration": header.acceleration, "oversampling": header.oversampling,
             "white_marker_first_echo": header.white_marker_first_echo, "center_sample": header.center_sample}
    doubles: dict[str, float] = {"white_marker_cycles": header.white_marker_cycles,
                                 "acquisition_tick_us": header.tick_us, "sample_time_us": header.sample_time_us}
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
            fieldOfView_mm=mrdxml.fieldOfViewMm(x=fov_read * header.oversampling, y=fov_phase,
                                                z=header.slice_thickness_mm),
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
            measurementID=header.measurement_uid, patientPosition=mrdxml.patientPositionType.HFS,
            protocolName="smarttrack",
        ),
        acquisitionSystemInformation=mrdxml.acquisitionSystemInformationType(
            systemFieldStrength_T=header.field_strength_t, receiverChannels=header.n_coils,
        ),
        experimentalConditions=mrdxml.experimentalConditionsType(
            H1resonanceFrequency_Hz=round(GAMMA_H1_HZ_PER_T * header.field_strength_t),
        ),
        encoding=[encoding],
        sequenceParameters=mrdxml.sequenceParametersType(
            TR=[header.tr_ms], TE=list(header.te_ms), flipAngle_deg=[header.flip_angle_deg],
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
    """What a foreign file's XML may lack, taken from its acquisitions."""

    n_coils: int | None = None
    sample_time_us: float | None = None
    center_sample: int | None = None
    planes: dict[int, PlaneGeometry] = field(default_factory=dict)
    angles: dict[int, float] = field(default_factory=dict)  # profile -> angle (rad) from traj


def _user_parameters(enc: Any) -> tuple[str | None, dict[str, int], dict[str, float]]:
    desc = enc.trajectoryDescription
    if desc is None:
        return None, {}, {}
    return (desc.identifier, {p.name: p.value for p in desc.userParameterLong},
            {p.name: p.value for p in desc.userParameterDouble})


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
        raise ProtocolError("encoding.encodedSpace.fieldOfView_mm.x",
                            f"{encoded} mm is not an integer multiple of the recon FOV {recon} mm, so the "
                            f"readout oversampling is unknown")
    return round(ratio)


def _angles(n_profiles: int, doubles: dict[str, float], found: _FromAcquisitions) -> list[float]:
    if all(f"angle_{p}" in doubles for p in range(n_profiles)):
        return [doubles[f"angle_{p}"] for p in range(n_profiles)]
    if not found.angles:
        raise ProtocolError("angles_rad", f"the XML has no trajectoryDescription angle_0..angle_{n_profiles - 1} "
                                          f"and the acquisitions carry no traj to derive them from")
    missing = [p for p in range(n_profiles) if p not in found.angles]
    if missing:
        raise ProtocolError("angles_rad", f"no angle_<p> in the XML and no traj for profiles {missing[:8]}"
                                          f"{'...' if len(missing) > 8 else ''} ({len(missing)} of {n_profiles})")
    return [found.angles[p] for p in range(n_profiles)]


def _planes(doubles: dict[str, float], found: _FromAcquisitions, source: str) -> list[dict[str, list[float]]]:
    planes = []
    while f"plane{len(planes)}_position_x" in doubles:
        i = len(planes)
        try:
            planes.append({attr: [doubles[f"plane{i}_{name}_{c}"] for c in "xyz"] for name, attr in PLANE_VECTORS})
        except KeyError as exc:
            raise ProtocolError(f"trajectoryDescription.{exc.args[0]}", "missing; a plane needs all of position, "
                                "read_dir, phase_dir and slice_dir") from None
    if planes:
        return planes
    if not found.planes:
        raise ProtocolError("planes", "the XML has no plane<i>_* parameters and there are no acquisitions to "
                                      "take the geometry from")
    if sorted(found.planes) != list(range(len(found.planes))):
        raise ProtocolError("planes", f"acquisitions cover slices {sorted(found.planes)}, expected "
                                      f"0..{len(found.planes) - 1}")
    logger.info("%s: plane geometry taken from the first acquisition of each slice", source)
    return [{"position_mm": list(g.position_mm), "read_dir": list(g.read_dir), "phase_dir": list(g.phase_dir),
             "slice_dir": list(g.slice_dir)} for _, g in sorted(found.planes.items())]


def _header_from_document(doc: Any, found: _FromAcquisitions | None, source: str) -> SequenceHeader:
    enc = _required(doc.encoding, "encoding")[0]
    if len(doc.encoding) > 1:
        logger.warning("%s has %d encodings; using encoding 0 only", source, len(doc.encoding))
    if enc.trajectory != mrdxml.trajectoryType.RADIAL:
        raise ProtocolError("encoding.trajectory", f"{enc.trajectory.value!r}: smarttrack needs 'radial'")
    ident, longs, doubles = _user_parameters(enc)
    found = found or _FromAcquisitions()
    system = doc.acquisitionSystemInformation
    seq = _required(doc.sequenceParameters, "sequenceParameters")
    recon, n_profiles = enc.reconSpace, enc.encodedSpace.matrixSize.y

    def default(name: str, table: dict[str, Any], value: Any) -> Any:
        """A user parameter the XML may lack: a documented default, said out loud."""
        if name in table:
            return table[name]
        logger.warning("%s: trajectoryDescription has no %s, using the default %r", source, name, value)
        return value

    def from_acquisitions(xml_value: Any, found_value: Any, path: str) -> Any:
        if xml_value is not None:
            return xml_value
        if found_value is None:
            raise ProtocolError(path, "not in the MRD XML header, and no acquisition to take it from")
        logger.info("%s: %s not in the XML, taken from the first acquisition: %r", source, path, found_value)
        return found_value

    info = doc.measurementInformation
    uid = info.measurementID if info is not None and info.measurementID else None
    if uid is None:
        uid = os.path.splitext(os.path.basename(source))[0] or "mrd"
        logger.warning("%s: no measurementInformation.measurementID, using %r", source, uid)
    if ident != TRAJECTORY_ID:
        logger.info("%s: trajectoryDescription is not %r; read as a file from another tool", source, TRAJECTORY_ID)
    d = {
        "v": 1, "type": "header",
        "measurement_uid": uid,
        "matrix": [recon.matrixSize.x, recon.matrixSize.y],
        "fov_mm": [recon.fieldOfView_mm.x, recon.fieldOfView_mm.y],
        "slice_thickness_mm": recon.fieldOfView_mm.z,
        "field_strength_t": _required(system and system.systemFieldStrength_T,
                                      "acquisitionSystemInformation.systemFieldStrength_T"),
        "te_ms": _required(seq.TE, "sequenceParameters.TE"),
        "tr_ms": _required(seq.TR, "sequenceParameters.TR")[0],
        "n_samples": enc.encodedSpace.matrixSize.x,
        "oversampling": _oversampling(enc, longs),
        "sample_time_us": from_acquisitions(doubles.get("sample_time_us"), found.sample_time_us,
                                            "trajectoryDescription.sample_time_us"),
        "n_profiles": n_profiles,
        "acceleration": default("acceleration", longs, 1),  # unknown: every repetition is a full frame
        "n_coils": from_acquisitions(system.receiverChannels or None if system else None, found.n_coils,
                                     "acquisitionSystemInformation.receiverChannels"),
        "angles_rad": _angles(n_profiles, doubles, found),
        "white_marker_first_echo": default("white_marker_first_echo", longs, SequenceHeader.white_marker_first_echo),
        "white_marker_cycles": default("white_marker_cycles", doubles, SequenceHeader.white_marker_cycles),
        "trajectory": enc.trajectory.value,
        "center_sample": from_acquisitions(longs.get("center_sample"), found.center_sample,
                                           "trajectoryDescription.center_sample"),
        # MRD's patient coordinates put B0 along z
        "b0_dir": [default(f"b0_dir_{c}", doubles, float(c == "z")) for c in "xyz"],
        "planes": _planes(doubles, found, source),
        "flip_angle_deg": seq.flipAngle_deg[0] if seq.flipAngle_deg else default(
            "flipAngle_deg", {}, SequenceHeader.flip_angle_deg),
        "tick_us": default("acquisition_tick_us", doubles, SequenceHeader.tick_us),
    }
    try:
        return header_from_dict(d)
    except ProtocolError as exc:
        path = _XML_PATHS.get(exc.field.split("[")[0].split(".")[0])
        raise ProtocolError(f"{path} ({exc.field})" if path else exc.field, exc.reason) from None


def header_from_xml(xml: str | bytes) -> SequenceHeader:
    """A SequenceHeader from ISMRMRD XML text, validated as a decoded header is.

    The XML must carry everything itself (as :func:`header_to_xml` writes it); a file whose XML lacks the
    per-profile angles or plane geometry needs :func:`read_mrd`, which takes them from the acquisitions.

    Raises
    ------
    ProtocolError
        Naming the XML element (and the header field) that is missing or wrong.
    """
    return _header_from_document(_parse_xml(xml), None, "<xml>")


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
        center_sample=line.center_sample,
        sample_time_us=line.sample_time_us,
        position=tuple(line.position),
        read_dir=tuple(line.read_dir),
        phase_dir=tuple(line.phase_dir),
        slice_dir=tuple(line.slice_dir),
        idx=ismrmrd.EncodingCounters(kspace_encode_step_1=idx.kspace_encode_step_1, contrast=idx.contrast,
                                     repetition=idx.repetition, slice=idx.slice),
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


def write_mrd(path: str | os.PathLike, header: SequenceHeader, lines: Iterable[ReadoutLine], *,
              truth_json: str | None = None) -> int:
    """Record a measurement as an ISMRMRD HDF5 file (group ``dataset``), overwriting ``path``.

    Parameters
    ----------
    path : path-like
        The ``.h5`` file to create.
    header : SequenceHeader
        The measurement's header; written as the XML header (:func:`header_to_xml`).
    lines : iterable of ReadoutLine
        Consumed once, in order, and written in batches (a generator of any length is fine). Each is
        validated as the decoder and :func:`~smarttrack.protocol.consistency.check_line` would.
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
    return tuple(_f32(x) for x in v)


def _skipped(acq: ismrmrd.Acquisition) -> bool:
    return acq.encoding_space_ref != 0 or any(acq.is_flag_set(f) for f in SKIPPED_FLAGS)


def _angle_from_traj(acq: ismrmrd.Acquisition, where: str) -> float:
    n = acq.number_of_samples
    k = forward_order(np.asarray(acq.traj[:, :2], dtype=np.float64).T, acq.is_flag_set(ismrmrd.ACQ_IS_REVERSE)).T
    kr = radial_profile_k(n, acq.center_sample)
    direction = kr @ k  # least squares: k[s] = kr[s] * (cos, sin)
    theta = math.atan2(direction[1], direction[0])
    model = kr[:, None] * np.array([math.cos(theta), math.sin(theta)])
    err = float(np.abs(k - model).max(initial=0.0))
    if not np.isfinite(err) or err > _TRAJ_TOLERANCE:
        raise ProtocolError(f"{where}.traj", f"not a radial line k[s] = (s - center_sample) / number_of_samples "
                                             f"* (cos, sin) in cycles per pixel (off by {err:.3g})")
    return theta % (2 * math.pi)


def _scan_acquisitions(acqs: Acquisitions, doc: Any) -> _FromAcquisitions:
    """First-seen coils, dwell time, centre sample, plane per slice and angle per profile of a file whose XML
    lacks some of them; reads only as far as it must (nothing when the XML is complete)."""
    found = _FromAcquisitions()
    if not doc.encoding:
        return found
    enc = doc.encoding[0]
    n_profiles = enc.encodedSpace.matrixSize.y
    _, _, doubles = _user_parameters(enc)
    need_angles = not all(f"angle_{p}" in doubles for p in range(n_profiles))
    slice_limit = enc.encodingLimits.slice if enc.encodingLimits is not None else None
    n_slices = 1 if slice_limit is None else slice_limit.maximum + 1
    need_planes = "plane0_position_x" not in doubles
    _, longs, _ = _user_parameters(enc)
    system = doc.acquisitionSystemInformation
    need_first = (system is None or not system.receiverChannels or "sample_time_us" not in doubles
                  or "center_sample" not in longs)
    if not (need_angles or need_planes or need_first):
        return found  # a complete XML (ours): the lines are read, and checked, while streaming
    for start in range(0, len(acqs), _BATCH):
        for j, raw in enumerate(acqs.data[start:start + _BATCH]):
            where = f"acquisition[{start + j}]"
            acq = _from_row(raw, where)
            if _skipped(acq):
                continue
            if found.n_coils is None:
                found.n_coils, found.center_sample = acq.active_channels, acq.center_sample
                found.sample_time_us = _f32(acq.sample_time_us) or None
            s = acq.idx.slice
            if s not in found.planes and s < limits.MAX_PLANES:
                found.planes[s] = PlaneGeometry(_vec(acq.position), _vec(acq.read_dir), _vec(acq.phase_dir),
                                                _vec(acq.slice_dir))
            p = acq.idx.kspace_encode_step_1
            if need_angles and acq.trajectory_dimensions >= 2 and p not in found.angles and p < n_profiles:
                found.angles[p] = _angle_from_traj(acq, where)
        angles_done = not need_angles or len(found.angles) == n_profiles
        planes_done = not need_planes or len(found.planes) >= n_slices
        if angles_done and planes_done:
            break
    return found


def _from_row(raw: Any, where: str) -> ismrmrd.Acquisition:
    head = raw["head"]
    ns, nc, nt = int(head["number_of_samples"]), int(head["active_channels"]), int(head["trajectory_dimensions"])
    if not 1 <= ns <= limits.MAX_SAMPLES:
        raise ProtocolError(f"{where}.number_of_samples", f"{ns}, expected 1 to {limits.MAX_SAMPLES}")
    if not 1 <= nc <= limits.MAX_CHANNELS:
        raise ProtocolError(f"{where}.active_channels", f"{nc}, expected 1 to {limits.MAX_CHANNELS}")
    if raw["data"].size != 2 * ns * nc:
        raise ProtocolError(f"{where}.data", f"{raw['data'].size // 2} complex samples, expected "
                                             f"active_channels * number_of_samples = {nc * ns}")
    if raw["traj"].size != ns * nt:
        raise ProtocolError(f"{where}.traj", f"{raw['traj'].size} values, expected number_of_samples * "
                                             f"trajectory_dimensions = {ns * nt}")
    if nt == 1:
        raise ProtocolError(f"{where}.trajectory_dimensions", "1; a 2D radial traj needs 2 (or more)")
    return Acquisitions.from_numpy(raw)


class MrdLines(Iterator[ReadoutLine]):
    """The ReadoutLines of an open MRD file, read a batch at a time; closes the file when exhausted.

    Use as an iterator, or as a context manager to close the file early. Imaging acquisitions only:
    noise, navigator, phase-correction, calibration and dummy-scan acquisitions and those of another
    encoding space are skipped (counted in ``n_skipped``).
    """

    def __init__(self, h5: ismrmrd.File, acqs: Acquisitions | None, header: SequenceHeader, ours: bool):
        self._file = h5
        self._acqs = acqs
        self._header = header
        self._ours = ours
        self._next = 0
        self._buffer: list[tuple[int, Any]] = []
        self.n_acquisitions = 0 if acqs is None else len(acqs)
        self.n_skipped = 0

    def __iter__(self) -> MrdLines:
        return self

    def __next__(self) -> ReadoutLine:
        while True:
            if not self._buffer:
                if self._file is None or self._next >= self.n_acquisitions:
                    self.close()
                    raise StopIteration
                stop = min(self._next + _BATCH, self.n_acquisitions)
                self._buffer = list(enumerate(self._acqs.data[self._next:stop], start=self._next))[::-1]
                self._next = stop
            i, raw = self._buffer.pop()
            try:
                line = self._line(raw, f"acquisition[{i}]")
            except BaseException:
                self.close()
                raise
            if line is not None:
                return line
            self.n_skipped += 1

    def _line(self, raw: Any, where: str) -> ReadoutLine | None:
        acq = _from_row(raw, where)
        if _skipped(acq):
            return None
        sent_ns = 0
        if self._ours:
            halves = np.array([acq.user_int[i] for i in SENT_NS_USER_INT], dtype=np.int32).view(np.uint32)
            sent_ns = int(halves[0]) | (int(halves[1]) << 32)
        idx = acq.idx
        line = ReadoutLine(
            measurement_uid=self._header.measurement_uid,
            scan_counter=int(acq.scan_counter),
            acquisition_time_stamp=int(acq.acquisition_time_stamp),
            sent_ns=sent_ns,
            flags=int(acq.flags),
            idx=EncodingIdx(kspace_encode_step_1=int(idx.kspace_encode_step_1), contrast=int(idx.contrast),
                            repetition=int(idx.repetition), slice=int(idx.slice)),
            data=np.ascontiguousarray(acq.data, dtype=np.complex64),
            center_sample=int(acq.center_sample),
            position=_vec(acq.position),
            read_dir=_vec(acq.read_dir),
            phase_dir=_vec(acq.phase_dir),
            slice_dir=_vec(acq.slice_dir),
            sample_time_us=_f32(acq.sample_time_us),
            traj=np.ascontiguousarray(acq.traj[:, :2], dtype=np.float32) if acq.trajectory_dimensions else None,
        )
        return _validated(line, self._header, where)

    def close(self) -> None:
        """Close the file (idempotent); iteration then stops."""
        if self._file is not None:
            self._file.close()
            self._file, self._acqs, self._buffer = None, None, []

    def __enter__(self) -> MrdLines:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter exit h5py may be gone already
            self.close()


def read_mrd(path: str | os.PathLike) -> tuple[SequenceHeader, MrdLines]:
    """Open an ISMRMRD HDF5 file: its header now, its lines as a stream.

    Parameters
    ----------
    path : path-like
        An MRD ``.h5`` file with group ``dataset`` (``xml`` + ``data``), written by :func:`write_mrd` or by
        any tool that writes ISMRMRD.

    Returns
    -------
    header : SequenceHeader
        Validated as a decoded header is. For a file without our user parameters, the per-profile angles come
        from each profile's ``traj``, the plane geometry from the first acquisition of each slice.
    lines : MrdLines
        Iterator of validated ReadoutLines (checked against ``header`` as
        :func:`~smarttrack.protocol.consistency.check_line` does), read ``_BATCH`` acquisitions at a time; the
        file stays open until it is exhausted or closed.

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
        acqs = container.acquisitions if container.has_acquisitions() else None
        found = _scan_acquisitions(acqs, doc) if acqs is not None else None
        header = _header_from_document(doc, found, path)
        ours = _user_parameters(doc.encoding[0])[0] == TRAJECTORY_ID
    except BaseException:
        h5.close()
        raise
    return header, MrdLines(h5, acqs, header, ours)
