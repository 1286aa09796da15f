"""MRD files written the way other tools write them: straight through the ``ismrmrd`` library, never through
``smarttrack.protocol.mrd``, from a simulated header and its lines.

What a vendor converter or a Gadgetron recording does, and what our reader must therefore take:

- a plain ISMRMRD XML header (``ismrmrd.xsd``): encoding limits, encoded and recon space, ``trajectory``
  radial, TR / TE / flip angle, field strength, receiver channels; no ``trajectoryDescription``, no user
  parameters, so nothing of ours (no angles, acceleration, tick, centre or plane table);
- ``traj`` on every imaging acquisition, in acquisition order (reversed echoes run backwards), cycles/pixel,
  at each echo's true k: an off-centre reversed echo reaches |k| = 0.5026 at the paper's protocol;
- ``center_sample`` in MRD's own meaning, the k = 0 sample in acquisition order: ``n - 1 - c`` on a reversed
  line whose forward centre is ``c``;
- noise acquisitions (ACQ_IS_NOISE_MEASUREMENT, another dwell time, no traj) before the imaging ones,
  ``scan_counter`` from 1 over all of them, a vendor ``measurement_uid`` number;
- per :class:`Convention`: profiles numbered by angle (``kspace_encode_step_1`` = the rank of the profile's
  angle in [0, pi): frame ``f`` of the paper protocol holds ``bitrev(f) + 16 j``), ``acquisition_time_stamp``
  in a vendor tick (2.5 ms) counted from a clock origin (ticks since midnight), ``channel_mask`` left 0.

The truth stays out of the file (a vendor file has none); :func:`write_scenario` saves it beside.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import ismrmrd
import ismrmrd.xsd as mrdxml
import numpy as np

from smarttrack.protocol.messages import ReadoutLine, SequenceHeader

__all__ = [
    "Convention",
    "CONVENTIONS",
    "ForeignFile",
    "angular_index",
    "profile_numbers",
    "acquisition_traj",
    "mrd_center_sample",
    "vendor_xml",
    "write_acquisitions",
    "write_foreign_mrd",
    "write_scenario",
    "ACCURACY_CASES",
    "accuracy_header",
]

GAMMA_H1_HZ_PER_T = 42.577478518e6
VENDOR_MEASUREMENT_UID = 48213  # MRD's acquisition measurement_uid is a vendor number, not our uid string
NOISE_DWELL_US = 5.0  # noise scans run at their own bandwidth
SEED = 20240611


@dataclass(frozen=True)
class Convention:
    """How a foreign tool numbers, stamps and masks what it writes (the rest of the module docstring is common).

    Attributes
    ----------
    name : str
    angle_numbering : bool
        ``kspace_encode_step_1`` is the profile's angular index (:func:`angular_index`); else the header's
        profile number.
    tick_us : float
        The tick ``acquisition_time_stamp`` counts in (it is never written to the XML).
    stamp_origin_ticks : int
        Stamp of the measurement's start: a vendor clock counts from midnight, not from the first line.
    channel_mask : bool
        Set the ``channel_mask`` bits of the active channels; False leaves the mask 0, as many tools do.
    n_noise : int
        Noise acquisitions before the imaging ones.
    """

    name: str
    angle_numbering: bool = False
    tick_us: float = 100.0
    stamp_origin_ticks: int = 0
    channel_mask: bool = True
    n_noise: int = 2


# "plain" is foreign only in what every file here shares; each other one adds one convention, "vendor" all.
CONVENTIONS: dict[str, Convention] = {
    c.name: c
    for c in (
        Convention("plain"),
        Convention("angle_numbered", angle_numbering=True),
        Convention("vendor_tick", tick_us=2500.0, stamp_origin_ticks=14_400_000),  # 10:00 in 2.5 ms ticks
        Convention("channel_mask_zero", channel_mask=False),
        Convention("vendor", angle_numbering=True, tick_us=2500.0, stamp_origin_ticks=14_400_000, channel_mask=False),
    )
}


@dataclass(frozen=True)
class ForeignFile:
    """What :func:`write_foreign_mrd` wrote.

    Attributes
    ----------
    path : Path
    convention : Convention
    n_noise, n_imaging : int
        Acquisitions of each kind, noise first.
    numbering : (n_profiles,) int
        ``numbering[p]`` is the file's ``kspace_encode_step_1`` of the header's profile ``p``.
    """

    path: Path
    convention: Convention
    n_noise: int
    n_imaging: int
    numbering: np.ndarray


def angular_index(angles_rad: Iterable[float]) -> np.ndarray:
    """Rank of each profile's spoke angle (modulo pi: a spoke and its reverse are one line) among all profiles.

    Returns ``(n_profiles,)`` int64, a permutation of ``0 .. n_profiles - 1``. For the paper's bit-reversed table
    (``radial_angles(192, 16)``) frame ``f`` gets ``bitrev(f) + 16 j``: frame 0 holds 0, 16, 32, ... 176.

    Raises
    ------
    ValueError
        Two profiles on the same spoke (the rank would not be a numbering).
    """
    undirected = np.mod(np.asarray(list(angles_rad), dtype=np.float64), np.pi)
    # angles a hair below pi are the spoke at 0
    undirected[np.isclose(undirected, np.pi, rtol=0.0, atol=1e-9)] = 0.0
    order = np.argsort(undirected, kind="stable")
    if np.any(np.diff(undirected[order]) < 1e-9):
        raise ValueError("two profiles share one spoke angle; an angular numbering needs distinct spokes")
    rank = np.empty(order.size, dtype=np.int64)
    rank[order] = np.arange(order.size)
    return rank


def profile_numbers(header: SequenceHeader, convention: Convention) -> np.ndarray:
    """The file's ``kspace_encode_step_1`` of each of the header's profiles: ``(n_profiles,)`` int64."""
    if convention.angle_numbering:
        return angular_index(header.angles_rad)
    return np.arange(header.n_profiles, dtype=np.int64)


def acquisition_traj(header: SequenceHeader, profile: int, echo: int) -> np.ndarray:
    """k of each sample of one readout in acquisition order: ``(n_samples, 2)`` float32, cycles/pixel.

    Forward sample ``s`` is at ``(s - header.echo_center(echo)) / n_samples * (cos, sin)(angles_rad[profile])``;
    a reversed echo is acquired from the last forward sample to the first.
    """
    theta = header.angles_rad[profile]
    kr = (np.arange(header.n_samples, dtype=np.float64) - header.echo_center(echo)) / header.n_samples
    k = np.stack([kr * math.cos(theta), kr * math.sin(theta)], axis=-1)
    if header.is_echo_reversed(echo):
        k = k[::-1]
    return np.ascontiguousarray(k, dtype=np.float32)


def mrd_center_sample(header: SequenceHeader, echo: int) -> int:
    """MRD ``center_sample`` of an echo: its k = 0 sample in acquisition order (a uint16, so rounded)."""
    c = header.echo_center(echo)
    return int(round(header.n_samples - 1 - c if header.is_echo_reversed(echo) else c))


def _limit(maximum: int, center: int = 0) -> mrdxml.limitType:
    return mrdxml.limitType(minimum=0, maximum=int(maximum), center=int(center))


def vendor_xml(header: SequenceHeader, n_repetitions: int) -> str:
    """A plain ISMRMRD XML header of ``header``, as a scanner converter writes it: nothing of smarttrack's."""
    nx, ny = header.matrix
    fov_read, fov_phase = header.fov_mm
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
        encodingLimits=mrdxml.encodingLimitsType(
            kspace_encoding_step_0=_limit(header.n_samples - 1, header.n_samples // 2),
            kspace_encoding_step_1=_limit(header.n_profiles - 1),
            kspace_encoding_step_2=_limit(0),
            slice=_limit(len(header.planes) - 1),
            contrast=_limit(header.n_echoes - 1),
            repetition=_limit(n_repetitions - 1),
        ),
        trajectory=mrdxml.trajectoryType("radial"),
        echoTrainLength=header.n_echoes,
    )
    doc = mrdxml.ismrmrdHeader(
        measurementInformation=mrdxml.measurementInformationType(
            measurementID=header.measurement_uid,
            patientPosition=mrdxml.patientPositionType.HFS,
            protocolName="radial_me_gre",
            sequenceName="gre_radial_bipolar",
        ),
        acquisitionSystemInformation=mrdxml.acquisitionSystemInformationType(
            systemVendor="SIMULATED",
            systemModel="smarttrack.simulation",
            systemFieldStrength_T=header.field_strength_t,
            relativeReceiverNoiseBandwidth=0.793,
            receiverChannels=header.n_coils,
        ),
        experimentalConditions=mrdxml.experimentalConditionsType(
            H1resonanceFrequency_Hz=round(GAMMA_H1_HZ_PER_T * header.field_strength_t)
        ),
        encoding=[encoding],
        sequenceParameters=mrdxml.sequenceParametersType(
            TR=[header.tr_ms], TE=list(header.te_ms), flipAngle_deg=[header.flip_angle_deg]
        ),
    )
    return mrdxml.ToXML(doc)


def _channels(acq: ismrmrd.Acquisition, n_coils: int, convention: Convention) -> None:
    acq.available_channels = n_coils
    if convention.channel_mask:
        for c in range(n_coils):
            acq.setChannelActive(c)


def _noise(
    header: SequenceHeader, convention: Convention, rng: np.random.Generator, counter: int
) -> ismrmrd.Acquisition:
    shape = (header.n_coils, header.n_samples)
    data = ((rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)).astype(np.complex64)
    acq = ismrmrd.Acquisition.from_array(
        data,
        None,
        scan_counter=counter,
        measurement_uid=VENDOR_MEASUREMENT_UID,
        acquisition_time_stamp=convention.stamp_origin_ticks,
        sample_time_us=NOISE_DWELL_US,
        read_dir=(1.0, 0.0, 0.0),
        phase_dir=(0.0, 1.0, 0.0),
        slice_dir=(0.0, 0.0, 1.0),
    )
    acq.setFlag(ismrmrd.ACQ_IS_NOISE_MEASUREMENT)
    _channels(acq, header.n_coils, convention)
    return acq


def _imaging(
    header: SequenceHeader, line: ReadoutLine, t_s: float, file_profile: int, convention: Convention, counter: int
) -> ismrmrd.Acquisition:
    idx = line.idx
    # A vendor clock counts whole ticks: the stamp is the tick the readout's echo centre falls in.
    stamp = convention.stamp_origin_ticks + math.floor(t_s * 1e6 / convention.tick_us + 1e-9)
    acq = ismrmrd.Acquisition.from_array(
        np.ascontiguousarray(line.data, dtype=np.complex64),
        acquisition_traj(header, idx.kspace_encode_step_1, idx.contrast),
        flags=int(line.flags),
        scan_counter=counter,
        measurement_uid=VENDOR_MEASUREMENT_UID,
        acquisition_time_stamp=stamp,
        center_sample=mrd_center_sample(header, idx.contrast),
        sample_time_us=line.sample_time_us,
        position=tuple(line.position),
        read_dir=tuple(line.read_dir),
        phase_dir=tuple(line.phase_dir),
        slice_dir=tuple(line.slice_dir),
        idx=ismrmrd.EncodingCounters(
            kspace_encode_step_1=file_profile, contrast=idx.contrast, repetition=idx.repetition, slice=idx.slice
        ),
    )
    _channels(acq, line.active_channels, convention)
    return acq


def write_acquisitions(path: str | os.PathLike, xml: str, acquisitions: Iterable[ismrmrd.Acquisition]) -> None:
    """An MRD file of ``acquisitions`` under the XML header ``xml``, written by the ismrmrd library (overwrites).

    The acquisitions go through ``ismrmrd.File`` in one batch; ``ismrmrd.Dataset.append_acquisition`` resizes
    the HDF5 dataset for every acquisition (about 10 ms each, seconds per file). Both write the same HDF5 types
    and layout, only the chunk size differs; the XML goes through ``Dataset.write_xml_header`` as given.
    """
    path = Path(path)
    with ismrmrd.File(os.fspath(path), "w") as f:
        f["dataset"].acquisitions = list(acquisitions)
    ds = ismrmrd.Dataset(os.fspath(path), "dataset", create_if_needed=False)
    try:
        ds.write_xml_header(xml)
    finally:
        ds.close()


def write_foreign_mrd(
    path: str | os.PathLike, header: SequenceHeader, lines: Iterable[tuple[float, ReadoutLine]], convention: Convention
) -> ForeignFile:
    """Write a measurement as an MRD file in ``convention`` with the ismrmrd library (overwrites ``path``).

    Parameters
    ----------
    path : path-like
        The ``.h5`` file.
    header : SequenceHeader
        The simulated header: the XML comes from it (:func:`vendor_xml`), and so does every line's traj.
    lines : iterable of (acquisition_time_s, ReadoutLine)
        In acquisition order (``smarttrack.simulation`` streams give them), times since the measurement's
        start; ``kspace_encode_step_1`` in the header's numbering.
    convention : Convention

    Returns
    -------
    ForeignFile
    """
    path = Path(path)
    lines = list(lines)
    numbering = profile_numbers(header, convention)
    n_repetitions = 1 + max(ln.idx.repetition for _, ln in lines)
    rng = np.random.default_rng(SEED)
    acqs = []
    counter = 1  # vendors count acquisitions from 1, noise included
    for _ in range(convention.n_noise):
        acqs.append(_noise(header, convention, rng, counter))
        counter += 1
    for t_s, line in lines:
        p = line.idx.kspace_encode_step_1
        acqs.append(_imaging(header, line, t_s, int(numbering[p]), convention, counter))
        counter += 1
    write_acquisitions(path, vendor_xml(header, n_repetitions), acqs)
    return ForeignFile(path, convention, convention.n_noise, len(lines), numbering)


def write_scenario(path: str | os.PathLike, scenario, convention: Convention) -> ForeignFile:
    """:func:`write_foreign_mrd` of a simulated scenario, with its truth as ``<stem>.truth.jsonl`` beside it.

    ``scenario`` is a ``smarttrack.simulation.scenarios.Scenario``; the truth is keyed by (plane, frame), which
    the file keeps (``idx.slice``, ``idx.repetition``).
    """
    written = write_foreign_mrd(path, scenario.header, scenario.lines(), convention)
    scenario.truth.save(Path(path).with_suffix(".truth.jsonl"))
    return written


# (convention, protocol) of each accuracy case: each foreign convention alone on the plain centred protocol, the
# off-centre echoes with traj alone, everything at once, and everything on a golden-angle protocol.
ACCURACY_CASES: dict[str, tuple[str, str]] = {
    "angle_numbered": ("angle_numbered", "centred"),
    "offcentre_traj": ("plain", "offcentre"),
    "vendor_tick": ("vendor_tick", "centred"),
    "channel_mask_zero": ("channel_mask_zero", "centred"),
    "vendor": ("vendor", "offcentre"),
    "golden": ("vendor", "golden"),
}


def accuracy_header(kind: str, base: SequenceHeader, n_frames: int) -> SequenceHeader:
    """The protocol of an accuracy case: ``base`` as it is (``centred``), with its reversed echoes one raw sample
    off centre (``offcentre``), or that on a golden-angle table of ``n_frames`` frames (``golden``)."""
    from smarttrack.simulation.sequence import golden_angle_header, offcentre_reversed_echoes

    h = offcentre_reversed_echoes(base) if kind in ("offcentre", "golden") else base
    return golden_angle_header(n_frames, h) if kind == "golden" else h
