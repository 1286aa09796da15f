"""Per-readout preparation: forward sample order and readout-oversampling removal."""

from __future__ import annotations

import numpy as np
import scipy.fft

__all__ = ["remove_readout_oversampling", "to_forward_order", "working_center"]


def to_forward_order(kspace: np.ndarray, reversed_lines: np.ndarray) -> np.ndarray:
    """Flip the samples of reversed lines so every readout runs in forward k order.

    Parameters
    ----------
    kspace : (n_echoes, n_coils, n_profiles, n_samples) complex64
        Readouts as acquired (lines flagged ACQ_IS_REVERSE in time order).
    reversed_lines : (n_echoes, n_profiles) bool
        Which lines were acquired reversed.

    Returns
    -------
    (n_echoes, n_coils, n_profiles, n_samples) complex64, a new array.
    """
    if kspace.ndim != 4:
        raise ValueError(f"kspace must be (echoes, coils, profiles, samples), got shape {kspace.shape}")
    rev = np.asarray(reversed_lines, dtype=bool)
    if rev.shape != (kspace.shape[0], kspace.shape[2]):
        raise ValueError(f"reversed mask shape {rev.shape} does not match (echoes, profiles) of {kspace.shape}")
    out = kspace.copy()
    e, p = np.nonzero(rev)
    out[e, :, p, :] = kspace[e, :, p, ::-1]
    return out


def remove_readout_oversampling(kspace: np.ndarray, oversampling: int) -> np.ndarray:
    """Crop the oversampled readout FOV: FFT along the readout, keep the central FOV, FFT back.

    An oversampled readout of ``n`` samples spans the same k range with ``oversampling`` times finer steps
    (protocol.trajectory), ``k[s] = (s - c) / n`` for the line's k = 0 sample ``c`` (fractional allowed, an
    off-centre echo). Its inverse DFT holds ``rho(x) exp(2 pi i c x / n)`` at pixel ``x`` of the ``n``-pixel
    FOV; keeping the central ``m = n / oversampling`` pixels and transforming back gives
    ``sum_x rho(x) exp(-2 pi i (s' - c / oversampling) x / m)``: the object's spectrum at
    ``k[s'] = (s' - c / oversampling) / m`` (:func:`working_center`). So the crop needs no centre, and k = 0
    of the working readout is the raw centre over the oversampling, on or off the sample grid. Exact for an
    object inside the kept FOV; a sample value is unchanged.

    Parameters
    ----------
    kspace : (..., n_samples) complex64
        Forward-order readouts.
    oversampling : int
        Readout oversampling factor (1 returns the input).

    Returns
    -------
    (..., n_samples // oversampling) complex64
    """
    n = kspace.shape[-1]
    if oversampling < 1:
        raise ValueError(f"oversampling must be >= 1, got {oversampling}")
    if oversampling == 1:
        return kspace
    if n % oversampling or (n // oversampling) % 2:
        raise ValueError(f"{n} readout samples do not divide into an even count at oversampling {oversampling}")
    m = n // oversampling
    # Centred FFTs without the shifts: with n, m and n - m even, the (-1)^j factors of the four
    # (i)fftshifts cancel, so the central FOV is the unshifted 1D image's first and last m / 2 samples.
    profile = scipy.fft.ifft(kspace, axis=-1)
    cropped = np.concatenate([profile[..., : m // 2], profile[..., n - m // 2 :]], axis=-1)
    out = scipy.fft.fft(cropped, axis=-1, overwrite_x=True)
    return out.astype(np.complex64, copy=False)


def working_center(center: np.ndarray | float, oversampling: int) -> np.ndarray | float:
    """k = 0 sample of a readout after :func:`remove_readout_oversampling`: the raw centre / oversampling."""
    return center / oversampling
