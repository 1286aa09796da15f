"""Small valid protocol messages for the protocol tests (small grids so the tests stay fast)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from smarttrack.protocol.messages import (
    CORONAL,
    SAGITTAL,
    AcqFlag,
    DevicePose,
    EncodingIdx,
    Event,
    FrameMetrics,
    Image,
    Latency,
    PlaneGeometry,
    PlaneRequest,
    PoseFrame,
    ReadoutLine,
    SequenceHeader,
    Status,
    flags_of,
)
from smarttrack.protocol.trajectory import radial_angles, radial_trajectory

SENT_NS0 = 1_700_000_000_123_456_789  # a Unix-epoch ns well above 2**32
_S = math.sqrt(0.5)
OBLIQUE = PlaneGeometry((12.5, -3.0, 40.0), (_S, _S, 0.0), (0.0, 0.0, 1.0), (_S, -_S, 0.0))


def make_header(
    n_planes: int = 1,
    n_echoes: int = 4,
    n_profiles: int = 32,
    acceleration: int = 4,
    n_samples: int = 64,
    oversampling: int = 2,
    n_coils: int = 2,
    uid: str = "meas-001",
    planes: tuple[PlaneGeometry, ...] | None = None,
) -> SequenceHeader:
    te = tuple(1.73 + 1.45 * e for e in range(n_echoes))
    return SequenceHeader(
        measurement_uid=uid,
        matrix=(n_samples // oversampling, n_samples // oversampling),
        fov_mm=(230.0, 230.0),
        slice_thickness_mm=15.0,
        field_strength_t=1.5,
        te_ms=te,
        tr_ms=te[-1] + 2.39,
        n_samples=n_samples,
        oversampling=oversampling,
        sample_time_us=3.9,
        n_profiles=n_profiles,
        acceleration=acceleration,
        n_coils=n_coils,
        angles_rad=tuple(float(a) for a in radial_angles(n_profiles, acceleration)),
        planes=planes or (CORONAL, SAGITTAL)[:n_planes],
        tick_us=2500.0,
    )


def make_line(
    header: SequenceHeader,
    frame: int,
    j: int,
    echo: int,
    plane: int,
    rng: np.random.Generator,
    scan_counter: int = 0,
    with_traj: bool = False,
    flags: int = 0,
) -> ReadoutLine:
    """Profile ``j`` of undersampled ``frame`` of ``plane``, echo ``echo``; odd echoes reversed."""
    per_frame = header.profiles_per_frame
    profile = (frame % header.acceleration) * per_frame + j
    reverse = echo % 2 == 1
    if reverse:
        flags |= AcqFlag.IS_REVERSE.bit
    shape = (header.n_coils, header.n_samples)
    data = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)
    traj = None
    if with_traj:
        k = radial_trajectory(np.array([header.angles_rad[profile]]), header.n_samples, header.readout_center)[0]
        traj = np.ascontiguousarray(k[::-1] if reverse else k, dtype=np.float32)
    g = header.planes[plane]
    return ReadoutLine(
        measurement_uid=header.measurement_uid,
        scan_counter=scan_counter,
        acquisition_time_stamp=scan_counter * 3,
        sent_ns=SENT_NS0 + scan_counter * 1000,
        flags=flags,
        idx=EncodingIdx(kspace_encode_step_1=profile, contrast=echo, repetition=frame, slice=plane),
        data=data,
        center_sample=header.readout_center,
        position=g.position_mm,
        read_dir=g.read_dir,
        phase_dir=g.phase_dir,
        slice_dir=g.slice_dir,
        sample_time_us=header.sample_time_us,
        traj=traj,
    )


def make_lines(
    header: SequenceHeader, n_frames: int, rng: np.random.Generator, with_traj: bool = False
) -> list[ReadoutLine]:
    """A whole stream: frames of every plane in turn, profile-major, all echoes of a profile together."""
    out = []
    per_frame = header.profiles_per_frame
    for frame in range(n_frames):
        for plane in range(len(header.planes)):
            for j in range(per_frame):
                for echo in range(header.n_echoes):
                    flags = 0
                    if j == 0 and echo == 0:
                        flags |= flags_of(AcqFlag.FIRST_IN_REPETITION)
                    if j == per_frame - 1 and echo == header.n_echoes - 1:
                        flags |= flags_of(AcqFlag.LAST_IN_REPETITION)
                    out.append(
                        make_line(
                            header, frame, j, echo, plane, rng, scan_counter=len(out), with_traj=with_traj, flags=flags
                        )
                    )
    last = out[-1]
    out[-1] = dataclasses.replace(last, flags=last.flags | AcqFlag.LAST_IN_MEASUREMENT.bit)
    return out


def make_pose_frame() -> PoseFrame:
    return PoseFrame(
        measurement_uid="meas-001",
        frame=17,
        plane=1,
        acquisition_time_s=1.75,
        devices=(
            DevicePose(0, (1.5, -2.25, 30.0), (1.5, 30.0), (0.0, 0.5, -1.0), 0.93, "tracking", (0.12, 40.0, 0.25)),
            DevicePose(3, (0.0, 4.0, -8.0), (4.0, -8.0), (0.0, 0.0, 0.0), 0.12, "coasting"),
        ),
        latency=Latency(last_line_received_ns=SENT_NS0, published_ns=SENT_NS0 + 41_000_000, processing_ms=12.5),
    )


def make_image(rng: np.random.Generator, kind: str = "pc") -> Image:
    return Image(
        measurement_uid="meas-001",
        frame=4,
        plane=0,
        kind=kind,
        data=rng.standard_normal((24, 32)).astype(np.float32),
        pixel_spacing_mm=(1.2, 1.25),
        geometry=OBLIQUE,
    )


def make_metrics() -> FrameMetrics:
    return FrameMetrics(
        measurement_uid="meas-001",
        frame=4,
        plane=0,
        lines_expected=48,
        lines_received=47,
        lines_missing=1,
        lines_duplicate=2,
        first_line_ns=SENT_NS0,
        last_line_ns=SENT_NS0 + 99_000,
        published_ns=SENT_NS0 + 150_000,
        stage_ms={"nufft": 3.25, "phase_correlation": 1.0},
        queue_depth=3,
        frames_dropped=1,
    )


def make_event() -> Event:
    return Event(
        level="warning",
        code="malformed_line",
        message="data: 1 non-finite values",
        time_ns=SENT_NS0,
        context={"scanner": "scanner0", "scan_counter": 12, "ratio": 0.5, "first": True},
    )


def make_status() -> Status:
    return Status(
        server_version="0.1.0",
        uptime_s=12.5,
        config={"stage": [{"name": "nufft", "eps": 1e-6}, {"name": "tracker", "gate": None}]},
        counters={"lines": 12000, "frames": 250},
        sessions=({"scanner": "scanner0", "measurement_uid": "meas-001", "state": "streaming"},),
    )


def make_plane_request() -> PlaneRequest:
    return PlaneRequest(plane=1, geometry=OBLIQUE, source="igtl 127.0.0.1:53122 PLANE_1", time_ns=SENT_NS0)


def make_follow_request() -> PlaneRequest:
    """A request of the server's plane_follow stage: it says why and which frame it was computed from."""
    return PlaneRequest(
        plane=0,
        geometry=OBLIQUE,
        source="plane_follow device 0",
        time_ns=SENT_NS0,
        reason="follow_clamped",
        measurement_uid="meas-001",
        frame=41,
        from_plane=1,
    )
