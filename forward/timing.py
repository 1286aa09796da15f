"""Sequence timing the forward model needs: when each sample is acquired, and the white-marker dephasing.

Bipolar readouts: odd echoes (0-based) are acquired backwards in time (ACQ_IS_REVERSE).
"""

from __future__ import annotations

import numpy as np

from smarttrack.protocol.messages import SequenceHeader

__all__ = ["GAMMA_BAR_HZ_PER_T", "is_reversed", "sample_times_s", "white_marker_kz_rad_per_mm"]

# 1H gyromagnetic ratio over 2 pi, CODATA 2018 (proton, unshielded): 42.577 478 518 MHz/T.
GAMMA_BAR_HZ_PER_T = 42.577478518e6


def is_reversed(echo: int) -> bool:
    """Bipolar readouts: odd echoes (0-based) are acquired backwards (ACQ_IS_REVERSE)."""
    return echo % 2 == 1


def sample_times_s(header: SequenceHeader) -> np.ndarray:
    """Time after the excitation at which each forward-order sample of each echo is acquired.

    Returns ``(n_echoes, n_samples)`` float64 seconds: ``TE[e] + (s - c) * dwell`` on forward echoes and
    ``TE[e] - (s - c) * dwell`` on reversed ones, ``c`` = the k = 0 sample, so k = 0 is sampled at TE.
    """
    s = np.arange(header.n_samples, dtype=np.float64) - header.readout_center
    dwell_s = header.sample_time_us * 1e-6
    sign = np.array([-1.0 if is_reversed(e) else 1.0 for e in range(header.n_echoes)])
    return np.asarray(header.te_ms, dtype=np.float64)[:, None] * 1e-3 + sign[:, None] * s[None, :] * dwell_s


def white_marker_kz_rad_per_mm(header: SequenceHeader) -> np.ndarray:
    """Slice-direction dephasing moment of each echo: ``(n_echoes,)`` float64 rad/mm.

    ``2 pi * white_marker_cycles / slice_thickness_mm`` from ``white_marker_first_echo`` on, 0 before: the
    dephasing gradient sits between echo 1 and 2 and is not rephased.
    """
    kz = 2 * np.pi * header.white_marker_cycles / header.slice_thickness_mm
    return np.array([kz if e >= header.white_marker_first_echo else 0.0 for e in range(header.n_echoes)])
