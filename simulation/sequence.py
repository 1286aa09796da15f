"""The paper's SMART-tracking sequence as a SequenceHeader, and its timing.

Zijlstra, Viergever, Seevinck, Physica Medica 2019, Methods "Acquisition": radial 2D gradient echo, four
echoes (TE 1.73/3.18/4.62/6.07 ms, TR 8.46 ms), 1.2 x 1.2 x 15 mm, FOV 230 x 230 mm, 192 profiles,
bit-reversed with acceleration 16, 1.5 T, 2-channel coil, white-marker dephasing (one cycle over the slice)
between echo 1 and 2. Bipolar readouts: odd echoes (0-based) run backwards in time.

Dwell time: the readout window (``n_samples * sample_time_us``) must fit between echo centres
``TE[e+1] - TE[e] = 1.44-1.45 ms`` together with the bipolar gradient reversal. 384 samples at 3.0 us take
1.152 ms, leaving about 0.29 ms for the ramp down and up; the receive bandwidth 1/3.0 us = 333 kHz over the
2x oversampled 460 mm FOV needs 17 mT/m, reached in 0.17 ms at 100 T/m/s, so it fits. The first readout then
starts 1.154 ms after the excitation, enough for the rest of the RF pulse and the prephasers.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from smarttrack.forward.timing import sample_times_s
from smarttrack.protocol.limits import MAX_PROFILES
from smarttrack.protocol.messages import CORONAL, PlaneGeometry, SequenceHeader
from smarttrack.protocol.trajectory import radial_angles

__all__ = [
    "GOLDEN_ANGLE_RAD",
    "paper_header",
    "small_header",
    "golden_angles",
    "golden_angle_header",
    "offcentre_reversed_echoes",
    "check_timing",
    "frame_profiles",
]

PAPER_TE_MS = (1.73, 3.18, 4.62, 6.07)
PAPER_TR_MS = 8.46
# Radial golden-angle increment (Winkelmann et al., IEEE TMI 2007): 180 deg x (sqrt(5) - 1) / 2 = 111.246 deg.
GOLDEN_ANGLE_RAD = np.pi * (np.sqrt(5.0) - 1.0) / 2.0


def paper_header(
    measurement_uid: str = "sim-0001",
    *,
    planes: tuple[PlaneGeometry, ...] = (CORONAL,),
    acceleration: int = 16,
    n_coils: int = 2,
    **overrides,
) -> SequenceHeader:
    """The paper's protocol as a SequenceHeader; any header field can be overridden by keyword.

    ``angles_rad`` are recomputed from the final ``n_profiles`` and ``acceleration`` with
    :func:`smarttrack.protocol.trajectory.radial_angles` unless given explicitly.

    Raises
    ------
    ValueError
        An unknown field name, a profile count that is not a multiple of the acceleration, or a timing
        in which the readouts overlap (see :func:`check_timing`).
    """
    names = {f.name for f in dataclasses.fields(SequenceHeader)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"paper_header: unknown SequenceHeader fields {unknown}")
    fields = dict(
        measurement_uid=measurement_uid,
        matrix=(192, 192),
        fov_mm=(230.0, 230.0),
        slice_thickness_mm=15.0,
        field_strength_t=1.5,
        te_ms=PAPER_TE_MS,
        tr_ms=PAPER_TR_MS,
        n_samples=384,
        oversampling=2,
        sample_time_us=3.0,
        n_profiles=192,
        acceleration=acceleration,
        n_coils=n_coils,
        white_marker_first_echo=1,
        white_marker_cycles=1.0,
        planes=tuple(planes),
        flip_angle_deg=10.0,
    )
    fields.update(overrides)
    if "angles_rad" not in overrides:
        fields["angles_rad"] = tuple(float(a) for a in radial_angles(fields["n_profiles"], fields["acceleration"]))
    header = SequenceHeader(**fields)
    if len(header.angles_rad) != header.n_profiles:
        raise ValueError(f"angles_rad has {len(header.angles_rad)} entries for {header.n_profiles} profiles")
    check_timing(header)
    return header


def small_header(measurement_uid: str = "sim-small", **overrides) -> SequenceHeader:
    """A small variant for fast tests: 64 x 64 at the paper's 1.2 mm pixel, 64 profiles, acceleration 8.

    The 128-sample readout keeps the paper's 1.152 ms window (dwell 9 us), so off-resonance shifts in
    pixels are those of the paper's protocol.
    """
    fields = dict(
        matrix=(64, 64),
        fov_mm=(76.8, 76.8),
        n_samples=128,
        sample_time_us=9.0,
        n_profiles=64,
        acceleration=8,
    )
    fields.update(overrides)
    return paper_header(measurement_uid, **fields)


def golden_angles(n_profiles: int) -> np.ndarray:
    """Angles (rad) of ``n_profiles`` golden-angle profiles in acquisition order: ``(n_profiles,)`` in [0, 2 pi).

    Profile ``p`` runs along ``p * GOLDEN_ANGLE_RAD`` modulo 2 pi: every profile is a new angle, and any run of
    consecutive profiles covers the half circle nearly evenly.
    """
    if n_profiles < 1:
        raise ValueError(f"n_profiles must be >= 1, got {n_profiles}")
    return np.mod(np.arange(n_profiles, dtype=np.float64) * GOLDEN_ANGLE_RAD, 2 * np.pi)


def golden_angle_header(n_frames: int, base: SequenceHeader | None = None, **overrides) -> SequenceHeader:
    """A golden-angle variant of ``base`` (default :func:`paper_header`): every frame a new pattern.

    The frame keeps ``base.profiles_per_frame`` TRs (12 at the paper's protocol, 8 for :func:`small_header`),
    so ``n_profiles = n_frames * profiles_per_frame`` and ``acceleration = n_frames``: repetition ``r`` holds
    profiles ``r * P ... r * P + P - 1`` at :func:`golden_angles`. A stream of more than ``n_frames`` frames
    would repeat the patterns, so simulate at most ``n_frames``.

    Parameters
    ----------
    n_frames : int
        Undersampled frames of one plane, each with its own profiles.
    base : SequenceHeader, optional
        Every other field (matrix, echoes, timing, planes, ...).
    **overrides
        Any header field but the three above (``measurement_uid``, ``planes``, ``echo_center_samples``, ...).

    Raises
    ------
    ValueError
        ``n_frames`` below 1 or beyond the protocol's 65536 profiles, an unknown field, or an override of
        ``n_profiles``, ``acceleration`` or ``angles_rad``.
    """
    base = paper_header() if base is None else base
    fixed = sorted({"n_profiles", "acceleration", "angles_rad"} & set(overrides))
    if fixed:
        raise ValueError(f"golden_angle_header sets {fixed} itself")
    names = {f.name for f in dataclasses.fields(SequenceHeader)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"golden_angle_header: unknown SequenceHeader fields {unknown}")
    per = base.profiles_per_frame
    if not 1 <= n_frames * per <= MAX_PROFILES:
        raise ValueError(f"n_frames={n_frames} x {per} profiles per frame must be 1..{MAX_PROFILES} profiles")
    n_profiles = n_frames * per
    header = dataclasses.replace(
        base,
        n_profiles=n_profiles,
        acceleration=n_frames,
        angles_rad=tuple(float(a) for a in golden_angles(n_profiles)),
        **overrides,
    )
    check_timing(header)
    return header


def offcentre_reversed_echoes(header: SequenceHeader, shift_samples: float = 1.0) -> SequenceHeader:
    """``header`` with k = 0 of every reversed echo ``shift_samples`` raw samples later in forward order.

    What a bipolar readout gives when the reversed echo's gradient area is one sample off: at the paper's
    protocol its forward k = 0 sits at sample 193 of 384 instead of 192, so its first forward sample is at
    k = -193/384 = -0.5026 cycles/pixel. Forward echoes keep ``header.echo_center``.
    """
    centres = tuple(
        header.echo_center(e) + (shift_samples if header.is_echo_reversed(e) else 0.0) for e in range(header.n_echoes)
    )
    if not all(0.0 <= c <= header.n_samples - 1 for c in centres):
        raise ValueError(f"echo centres {centres} outside the readout of {header.n_samples} samples")
    out = dataclasses.replace(header, echo_center_samples=centres)
    check_timing(out)
    return out


def check_timing(header: SequenceHeader) -> None:
    """Raise ValueError when echoes overlap, start before the excitation or run past TR."""
    t = sample_times_s(header)
    lo, hi = t.min(axis=1), t.max(axis=1)
    if lo[0] <= 0:
        raise ValueError(
            f"echo 0 readout would start {lo[0] * 1e3:.3f} ms after the excitation: TE {header.te_ms[0]} ms "
            f"is shorter than the half readout ({header.echo_center(0) * header.sample_time_us / 1e3:.3f} ms)"
        )
    for e in range(header.n_echoes - 1):
        if hi[e] >= lo[e + 1]:
            raise ValueError(
                f"readouts of echo {e} and {e + 1} overlap: {header.n_samples} samples x "
                f"{header.sample_time_us} us do not fit between TE {header.te_ms[e]} and {header.te_ms[e + 1]} ms"
            )
    if hi[-1] >= header.tr_ms * 1e-3:
        raise ValueError(f"last readout ends at {hi[-1] * 1e3:.3f} ms, after TR {header.tr_ms} ms")


def frame_profiles(header: SequenceHeader, repetition: int) -> np.ndarray:
    """Profile numbers (``kspace_encode_step_1``) of undersampled frame ``repetition`` of one plane."""
    per = header.profiles_per_frame
    start = (repetition % header.acceleration) * per
    return np.arange(start, start + per)
