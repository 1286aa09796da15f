"""Protocol v1 messages: plain dataclasses, one per message kind.

Field names follow the ISMRMRD v1 AcquisitionHeader (as the ``ismrmrd`` Python package spells them)
wherever one exists. Units are in the names (``_mm``, ``_ms``, ``_ns``, ``_us``, ``_t``). Encoding and
validation live in :mod:`smarttrack.protocol.codec`; the spec is protocol/README.md.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields
from enum import IntEnum

import numpy as np

PROTOCOL_VERSION = 1


class AcqFlag(IntEnum):
    """ISMRMRD acquisition flag numbers; flag ``n`` is bit ``1 << (n - 1)``."""

    FIRST_IN_REPETITION = 13
    LAST_IN_REPETITION = 14
    IS_REVERSE = 22
    LAST_IN_MEASUREMENT = 25

    @property
    def bit(self) -> int:
        return 1 << (self.value - 1)


def flags_of(*flags: AcqFlag) -> int:
    """The ``flags`` word with the given flags set."""
    word = 0
    for f in flags:
        word |= f.bit
    return word


def has_flag(word: int, flag: AcqFlag) -> bool:
    return bool(word & flag.bit)


@dataclass(frozen=True)
class PlaneGeometry:
    """One imaging plane in scanner coordinates (mm, B0 along z).

    A pixel at in-plane offset ``(u_mm, v_mm)`` from the FOV centre sits at
    ``position_mm + u_mm * read_dir + v_mm * phase_dir``.
    """

    position_mm: tuple[float, float, float]
    read_dir: tuple[float, float, float]
    phase_dir: tuple[float, float, float]
    slice_dir: tuple[float, float, float]

    def to_scanner_mm(self, plane_mm: np.ndarray) -> np.ndarray:
        """In-plane ``(..., 2)`` (u, v) mm to scanner ``(..., 3)`` xyz mm."""
        plane_mm = np.asarray(plane_mm, dtype=np.float64)
        return (
            np.asarray(self.position_mm)
            + plane_mm[..., :1] * np.asarray(self.read_dir)
            + plane_mm[..., 1:2] * np.asarray(self.phase_dir)
        )

    def to_plane_mm(self, scanner_mm: np.ndarray) -> np.ndarray:
        """Scanner ``(..., 3)`` xyz mm to in-plane ``(..., 2)`` (u, v) mm (projection onto the plane)."""
        d = np.asarray(scanner_mm, dtype=np.float64) - np.asarray(self.position_mm)
        return np.stack([d @ np.asarray(self.read_dir), d @ np.asarray(self.phase_dir)], axis=-1)

    def slice_offset_mm(self, scanner_mm: np.ndarray) -> np.ndarray:
        """Signed distance (mm) of scanner points from the plane along ``slice_dir``."""
        d = np.asarray(scanner_mm, dtype=np.float64) - np.asarray(self.position_mm)
        return d @ np.asarray(self.slice_dir)


CORONAL = PlaneGeometry((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0))
SAGITTAL = PlaneGeometry((0.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))


# SequenceHeader fields that do not change a template (reconstruction_hash).
_NOT_RECONSTRUCTION = frozenset({"measurement_uid", "n_coils", "planes"})


@dataclass(frozen=True)
class SequenceHeader:
    """Everything needed to reconstruct a measurement; published once, kept for late joiners.

    ``angles_rad[p]`` is the angle of profile ``p`` (= ``idx.kspace_encode_step_1``, any numbering); forward
    sample ``s`` of echo ``e`` of that profile lies at ``(s - echo_center(e)) / n_samples * (cos, sin)``. A
    line that carries ``traj`` is placed by its traj instead (the traj is the truth).
    """

    measurement_uid: str
    matrix: tuple[int, int]  # recon matrix (nx along read, ny along phase)
    fov_mm: tuple[float, float]  # (read, phase)
    slice_thickness_mm: float
    field_strength_t: float
    te_ms: tuple[float, ...]  # one per echo (contrast)
    tr_ms: float
    n_samples: int  # readout samples including oversampling
    oversampling: int
    sample_time_us: float  # dwell time per (oversampled) sample
    n_profiles: int  # profiles of one fully sampled frame
    acceleration: int  # undersampling factor: n_profiles // acceleration profiles per frame
    n_coils: int
    angles_rad: tuple[float, ...]  # (n_profiles,)
    white_marker_first_echo: int = 1  # 0-based contrast; echoes from here on carry white-marker dephasing
    white_marker_cycles: float = 1.0  # dephasing cycles over the slice thickness
    trajectory: str = "radial"
    center_sample: int = -1  # -1: n_samples // 2
    b0_dir: tuple[float, float, float] = (0.0, 0.0, 1.0)
    planes: tuple[PlaneGeometry, ...] = (CORONAL,)
    flip_angle_deg: float = 10.0
    tick_us: float | None = 100.0  # one acquisition_time_stamp tick (vendor-defined in MRD); None: infer from TR
    # Per echo: where k = 0 sits in forward sample order (raw, oversampled samples; fractional allowed). An
    # off-centre bipolar echo has its own; empty means ``readout_center`` for every echo.
    echo_center_samples: tuple[float, ...] = ()
    # Per echo: acquired backwards in time (ACQ_IS_REVERSE); empty means the odd echoes (bipolar readout).
    echo_reversed: tuple[bool, ...] = ()

    @property
    def n_echoes(self) -> int:
        return len(self.te_ms)

    @property
    def profiles_per_frame(self) -> int:
        return self.n_profiles // self.acceleration

    @property
    def readout_center(self) -> int:
        return self.n_samples // 2 if self.center_sample < 0 else self.center_sample

    def echo_center(self, echo: int) -> float:
        """k = 0 of echo ``echo`` in forward sample order (raw samples)."""
        return float(self.echo_center_samples[echo]) if self.echo_center_samples else float(self.readout_center)

    def is_echo_reversed(self, echo: int) -> bool:
        """Whether echo ``echo`` is acquired backwards in time (its lines carry ACQ_IS_REVERSE)."""
        return bool(self.echo_reversed[echo]) if self.echo_reversed else echo % 2 == 1

    @property
    def pixel_mm(self) -> tuple[float, float]:
        return (self.fov_mm[0] / self.matrix[0], self.fov_mm[1] / self.matrix[1])

    def reconstruction_hash(self) -> str:
        """Hash of every field a template depends on (not the uid, coils or plane positions).

        Computed once per header: at the protocol's 65536 profiles it took 120 ms (a deep copy of the angles
        by ``asdict``), on the thread that dispatches every scanner's messages. The fields other than
        ``planes`` are scalars and tuples, so a shallow dict gives the same JSON, hence the same hash.
        """
        cached = self.__dict__.get("_reconstruction_hash")
        if cached is None:
            d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _NOT_RECONSTRUCTION}
            d["plane_orientations"] = [(p.read_dir, p.phase_dir, p.slice_dir) for p in self.planes]
            blob = json.dumps(d, sort_keys=True, default=float).encode()
            cached = hashlib.sha256(blob).hexdigest()[:16]
            self.__dict__["_reconstruction_hash"] = cached  # frozen: no field can change after this
        return cached


@dataclass(frozen=True)
class EncodingIdx:
    """The subset of ISMRMRD's EncodingCounters that radial SMART tracking uses."""

    kspace_encode_step_1: int = 0  # profile number within the fully sampled frame
    contrast: int = 0  # echo, 0-based
    repetition: int = 0  # undersampled frame counter
    slice: int = 0  # plane index into SequenceHeader.planes


@dataclass(frozen=True, eq=False)
class ReadoutLine:
    """One readout of one echo, as acquired. ``data``: (active_channels, number_of_samples) complex64."""

    measurement_uid: str
    scan_counter: int
    acquisition_time_stamp: int  # vendor tick (MRD semantics); not used for latency
    sent_ns: int  # Unix-epoch ns when the adapter published the line
    flags: int
    idx: EncodingIdx
    data: np.ndarray
    center_sample: int  # k = 0 in FORWARD sample order, also for reversed lines (MRD counts in acquisition order)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    read_dir: tuple[float, float, float] = (1.0, 0.0, 0.0)
    phase_dir: tuple[float, float, float] = (0.0, 0.0, 1.0)
    slice_dir: tuple[float, float, float] = (0.0, 1.0, 0.0)
    sample_time_us: float = 0.0
    traj: np.ndarray | None = None  # (number_of_samples, 2) float32, acquisition order, cycles/pixel

    @property
    def number_of_samples(self) -> int:
        return int(self.data.shape[1])

    @property
    def active_channels(self) -> int:
        return int(self.data.shape[0])

    def has(self, flag: AcqFlag) -> bool:
        return has_flag(self.flags, flag)


class DeviceState:
    TRACKING = "tracking"
    COASTING = "coasting"
    LOST = "lost"
    REACQUIRED = "reacquired"
    ALL = (TRACKING, COASTING, LOST, REACQUIRED)


@dataclass(frozen=True)
class DevicePose:
    id: int
    position_mm: tuple[float, float, float]  # scanner xyz
    plane_mm: tuple[float, float]  # (u along read_dir, v along phase_dir) from the FOV centre
    velocity_mm_s: tuple[float, float, float]
    score: float
    state: str
    # Standard deviation of position_mm per scanner axis (mm); None from a sender that does not estimate it.
    position_sd_mm: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Latency:
    last_line_received_ns: int
    published_ns: int
    processing_ms: float


@dataclass(frozen=True)
class PoseFrame:
    measurement_uid: str
    frame: int  # idx.repetition of the frame
    plane: int
    acquisition_time_s: float  # mid-frame time since the first line of the measurement
    devices: tuple[DevicePose, ...]
    latency: Latency
    # Published well after its last line arrived (the server fell behind): positions of the past, not now.
    stale: bool = False
    # Lines of a changed header (same measurement) processed by the previous header's pipeline while the new
    # one configured: positions from the old reconstruction settings.
    bridged: bool = False


@dataclass(frozen=True, eq=False)
class Image:
    """A reconstructed image. ``data``: (ny, nx) float32, rows along phase_dir, columns along read_dir."""

    measurement_uid: str
    frame: int
    plane: int
    kind: str  # "anatomical" or "pc"
    data: np.ndarray
    pixel_spacing_mm: tuple[float, float]  # (read, phase)
    geometry: PlaneGeometry


@dataclass(frozen=True)
class FrameMetrics:
    measurement_uid: str
    frame: int
    plane: int
    lines_expected: int
    lines_received: int
    lines_missing: int
    lines_duplicate: int
    first_line_ns: int
    last_line_ns: int
    published_ns: int
    stage_ms: dict[str, float] = field(default_factory=dict)
    queue_depth: int = 0
    frames_dropped: int = 0


class Level:
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"
    ALL = (INFO, WARNING, ERROR)


@dataclass(frozen=True)
class Event:
    level: str
    code: str  # short snake_case identifier, e.g. "malformed_line", "template_mismatch", "track_lost"
    message: str
    time_ns: int
    context: dict[str, str | int | float | bool] = field(default_factory=dict)


@dataclass(frozen=True)
class PlaneRequest:
    """A request to move imaging plane ``plane`` to ``geometry`` (scanner coordinates), e.g. from a navigation
    system over OpenIGTLink. Advisory: a server or scanner adapter may honour it or not."""

    plane: int  # index into SequenceHeader.planes
    geometry: PlaneGeometry
    source: str  # who asked, for the log, e.g. "igtl 127.0.0.1:53122 PLANE_0"
    time_ns: int  # Unix-epoch ns when the request was received (or computed)
    # Why, as a short snake_case code: "follow" / "follow_clamped" from the server's plane_follow stage;
    # "" from a sender that does not say (the OpenIGTLink bridge).
    reason: str = ""
    # The frame the request was computed from (measurement_uid, idx.repetition of the plane ``from_plane``);
    # "" / -1 when it does not come from a frame.
    measurement_uid: str = ""
    frame: int = -1
    from_plane: int = -1


@dataclass(frozen=True)
class Status:
    """Reply of the status queryable."""

    server_version: str
    uptime_s: float
    config: dict = field(default_factory=dict)  # JSON-like: the loaded chain and session settings
    counters: dict[str, int] = field(default_factory=dict)
    sessions: tuple[dict, ...] = ()  # one JSON-like map per (scanner, measurement_uid) session
