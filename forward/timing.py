"""Sequence timing the forward model needs: when each sample is acquired, and the white-marker dephasing.

Which echoes run backwards in time and where their k = 0 sits are header fields (bipolar readouts by default).
"""

from __future__ import annotations

import numpy as np

from smarttrack.protocol.messages import SequenceHeader

__all__ = ["GAMMA_BAR_HZ_PER_T", "sample_times_s", "white_marker_kz_rad_per_mm"]

# 1H gyromagnetic ratio over 2 pi, CODATA 2018 (proton, unshielded): 42.577 478 518 MHz/T.
GAMMA_BAR_HZ_PER_T = 42.577478518e6


def sample_times_s(header: SequenceHeader) -> np.ndarray:
    """Time after the excitation at which each forward-order sample of each echo is acquired.

    Returns ``(n_echoes, n_samples)`` float64 seconds: ``TE[e] + (s - c_e) * dwell`` on forward echoes and
    ``TE[e] - (s - c_e) * dwell`` on reversed ones (``header.is_echo_reversed``), ``c_e`` the echo's k = 0
    sample (``header.echo_center``), so k = 0 is sampled at TE.
    """
    s = np.arange(header.n_samples, dtype=np.float64)
    dwell_s = header.sample_time_us * 1e-6
    out = np.empty((header.n_echoes, header.n_samples))
    for e, te_ms in enumerate(header.te_ms):
        sign = -1.0 if header.is_echo_reversed(e) else 1.0
        out[e] = te_ms * 1e-3 + sign * (s - header.echo_center(e)) * dwell_s
    return out


def white_marker_kz_rad_per_mm(header: SequenceHeader) -> np.ndarray:
    """Slice-direction dephasing moment of each echo: ``(n_echoes,)`` float64 rad/mm.

    ``2 pi * white_marker_cycles / slice_thickness_mm`` from ``white_marker_first_echo`` on, 0 before: the
    dephasing gradient sits between echo 1 and 2 and is not rephased.
    """
    kz = 2 * np.pi * header.white_marker_cycles / header.slice_thickness_mm
    return np.array([kz if e >= header.white_marker_first_echo else 0.0 for e in range(header.n_echoes)])
