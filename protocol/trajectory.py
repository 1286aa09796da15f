"""Radial trajectories and the one k-space unit conversion of the project.

Conventions (protocol/README.md states them for adapter writers):

- ``k`` is in cycles per recon pixel along ``(read_dir, phase_dir)``, the sampled range is [-0.5, 0.5).
- The signal is ``s(k) = sum_r rho(r) exp(-2 pi i k . r)`` with ``r`` in pixels from the FOV centre,
  so the adjoint (gridding) is finufft type 1 with ``isign=+1``.
- Trajectory arrays are ``(..., 2)`` with the last axis ``(k_read, k_phase)``, in *forward* sample order;
  a line flagged ACQ_IS_REVERSE carries its samples in acquisition (time) order, which is the forward order
  reversed (see :func:`forward_order`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "bit_reversed_frame_offsets",
    "radial_angles",
    "radial_profile_k",
    "radial_trajectory",
    "forward_order",
    "to_finufft_points",
    "RadialLine",
    "fit_radial_line",
    "RADIAL_FIT_TOLERANCE",
]

# cycles/pixel a measured traj may deviate from a straight radial line (float32 storage and rounding)
RADIAL_FIT_TOLERANCE = 1e-3


def bit_reversed_frame_offsets(acceleration: int) -> np.ndarray:
    """Fractional angular offsets of each undersampled frame in a bit-reversed radial order.

    Returns ``(acceleration,)`` float64 in [0, 1): frame ``f`` is rotated by ``offsets[f]`` times the
    angular spacing of one undersampled frame, so any ``2**m`` consecutive frames interleave evenly
    (Chan et al., MRM 2012). ``acceleration`` must be a power of two.
    """
    if acceleration < 1 or acceleration & (acceleration - 1):
        raise ValueError(f"acceleration must be a power of two, got {acceleration}")
    n_bits = acceleration.bit_length() - 1
    rev = [int(format(f, f"0{n_bits}b")[::-1], 2) if n_bits else 0 for f in range(acceleration)]
    return np.asarray(rev, dtype=np.float64) / acceleration


def radial_angles(n_profiles: int, acceleration: int, alternate: bool = True) -> np.ndarray:
    """Per-profile angles (rad) of a bit-reversed, undersampled radial scan, in acquisition order.

    In the numbering of this table (the simulator's; the protocol allows any), profile ``p`` is acquired in
    undersampled frames ``f`` with ``f % acceleration == p // (n_profiles // acceleration)``. The profiles of one
    frame are spread evenly over 180 degrees; with ``alternate`` every second profile of a frame is
    traversed in the opposite direction (angle + pi), as the paper's sequence does.

    Returns ``(n_profiles,)`` float64 in [0, 2 pi).
    """
    if n_profiles % acceleration:
        raise ValueError(f"n_profiles={n_profiles} is not a multiple of acceleration={acceleration}")
    per_frame = n_profiles // acceleration
    offsets = bit_reversed_frame_offsets(acceleration)
    frame, j = np.divmod(np.arange(n_profiles), per_frame)
    theta = np.pi * (j + offsets[frame]) / per_frame
    if alternate:
        theta = theta + np.pi * (j % 2)
    return np.mod(theta, 2 * np.pi)


def radial_profile_k(n_samples: int, center_sample: int | None = None) -> np.ndarray:
    """Radial k coordinate (cycles/pixel) of each sample of one forward readout: ``(n_samples,)``.

    ``n_samples`` includes readout oversampling: an oversampled readout spans the same [-0.5, 0.5)
    with a finer step, ``k[s] = (s - center_sample) / n_samples``.
    """
    center = n_samples // 2 if center_sample is None else center_sample
    return (np.arange(n_samples, dtype=np.float64) - center) / n_samples


def radial_trajectory(angles_rad: np.ndarray, n_samples: int, center_sample: int | None = None) -> np.ndarray:
    """Forward-order k-space points of radial profiles: ``(n_profiles, n_samples, 2)`` float64."""
    kr = radial_profile_k(n_samples, center_sample)
    angles = np.asarray(angles_rad, dtype=np.float64)
    return np.stack([kr[None, :] * np.cos(angles)[:, None], kr[None, :] * np.sin(angles)[:, None]], axis=-1)


def forward_order(samples: np.ndarray, is_reverse: bool) -> np.ndarray:
    """Samples along the last axis in forward k order: reversed lines are flipped, others returned as is."""
    return samples[..., ::-1] if is_reverse else samples


def to_finufft_points(k: np.ndarray, dtype: type = np.float64) -> tuple[np.ndarray, np.ndarray]:
    """The one place that maps k (cycles/pixel, ``(..., 2)`` as (read, phase)) to finufft radians.

    Returns ``(x_phase, x_read)`` flattened, contiguous, in ``dtype`` (float32 for complex64 data). The
    phase axis comes first because images are stored ``(ny, nx) = (phase, read)`` and finufft's first
    point coordinate indexes the first mode axis.
    """
    k = np.asarray(k)
    if k.shape[-1] != 2:
        raise ValueError(f"trajectory must end in an axis of 2 (read, phase), got shape {k.shape}")
    pts: np.ndarray = (2 * np.pi * k.reshape(-1, 2)).astype(dtype)
    return np.ascontiguousarray(pts[:, 1]), np.ascontiguousarray(pts[:, 0])


class RadialLine(NamedTuple):
    """A straight radial readout ``k[s] = (s - center) / n_samples * (cos angle, sin angle)``, forward order."""

    angle_rad: float  # in [0, 2 pi): the direction k runs in as s increases
    center: float  # the (fractional) forward sample index of k = 0
    residual: float  # max |k - model| over the samples, cycles/pixel


def fit_radial_line(k: np.ndarray) -> RadialLine:
    """Angle and k = 0 position of a measured forward-order radial traj ``k: (n_samples, 2)`` (read, phase).

    The k step along the line is fixed at ``1 / n_samples`` (an oversampled readout spans [-0.5, 0.5) in
    ``n_samples`` steps); what a vendor trajectory adds, an off-centre echo or a gradient-delay shift along
    the spoke, moves ``center``. A line that is not straight, or steps differently, shows in ``residual``:
    compare it with :data:`RADIAL_FIT_TOLERANCE`.
    """
    k = np.asarray(k, dtype=np.float64)
    if k.ndim != 2 or k.shape[1] != 2 or k.shape[0] < 2:
        raise ValueError(f"traj must be (n_samples >= 2, 2), got shape {k.shape}")
    n = k.shape[0]
    s = np.arange(n, dtype=np.float64)
    # The direction is the least-squares slope of k against s; k = 0's position is where the line crosses 0.
    ds = s - s.mean()
    slope = ds @ (k - k.mean(axis=0)) / (ds @ ds)
    angle = float(np.arctan2(slope[1], slope[0]))
    u = np.array([np.cos(angle), np.sin(angle)])
    center = float(np.mean(s - n * (k @ u)))
    model = ((s - center) / n)[:, None] * u[None, :]
    residual = float(np.abs(k - model).max())
    return RadialLine(angle % (2 * np.pi), center, residual if np.isfinite(residual) else np.inf)
