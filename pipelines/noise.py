"""Thermal noise per coil estimated from the data: the oversampled readout's margin beyond the FOV.

An oversampled readout (``header.oversampling`` > 1) images a field of view ``oversampling`` times the
prescribed one along each spoke. The object lies inside the prescribed FOV, so after a unitary FFT along the
readout the bins of the projection outside it (``|x| > n_samples / (2 oversampling)``, plus a guard band)
hold only noise. White complex noise of ``E|n|^2 = sigma^2`` per raw sample has the same ``sigma`` per bin of
a unitary transform, ``|bin|^2`` is exponential with mean ``sigma^2``, and its median is ``sigma^2 ln 2``:
the median keeps a few bins of object (a bright edge aliased by a gradient delay, a device's field reaching
past the FOV) from biasing the estimate, where the mean would not.

``sigma`` is the same quantity as the Cramér-Rao bound's (:mod:`smarttrack.pipelines.crlb`) and the
simulator's (:func:`smarttrack.simulation.stream.noise_sigma`).
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["readout_margin_bins", "margin_power", "sigma_from_power", "estimate_noise_sigma"]

# Bins beyond the FOV edge left out (fraction of the FOV's half width): the object's projection extends
# past its support by the readout's own blur, and a scanner's anti-aliasing filter rolls off at the end.
GUARD_FRACTION = 0.1
EDGE_FRACTION = 0.05


def readout_margin_bins(
    n_samples: int, oversampling: int, guard_fraction: float = GUARD_FRACTION, edge_fraction: float = EDGE_FRACTION
) -> np.ndarray:
    """Indices (after ``fftshift``) of the noise-only projection bins of an oversampled readout.

    Bin ``b`` is at ``x = b - n_samples // 2`` (raw pixels); kept are
    ``n/(2 os) (1 + guard) <= |x| <= n/2 (1 - edge)``.

    Raises
    ------
    ValueError
        ``oversampling`` below 2 (no margin) or fractions that leave no bin.
    """
    if oversampling < 2:
        raise ValueError(f"the readout needs oversampling >= 2 for a noise margin, got {oversampling}")
    x = np.abs(np.arange(n_samples) - n_samples // 2)
    inner = n_samples / (2 * oversampling) * (1 + guard_fraction)
    outer = n_samples / 2 * (1 - edge_fraction)
    bins = np.flatnonzero((x >= inner) & (x <= outer))
    if not bins.size:
        raise ValueError(f"no margin bins for {n_samples} samples, oversampling {oversampling}")
    return bins


def estimate_noise_sigma(
    kspace: np.ndarray,
    oversampling: int,
    received: np.ndarray | None = None,
    *,
    guard_fraction: float = GUARD_FRACTION,
    edge_fraction: float = EDGE_FRACTION,
) -> np.ndarray:
    """Complex noise standard deviation per raw sample, per coil, from one frame's oversampled readouts.

    Parameters
    ----------
    kspace : (n_echoes, n_coils, P, n_samples) complex
        Raw readouts (``Frame.kspace``: either sample order; the margin is symmetric).
    oversampling : int
        ``header.oversampling`` (at least 2).
    received : (n_echoes, P) bool, optional
        Lines that arrived (``Frame.received``); missing lines (zeros) are left out.

    Returns
    -------
    (n_coils,) float64
        ``sqrt(median |bin|^2 / ln 2)`` over the margin bins of every received line of the coil; NaN for a
        coil with no received line.
    """
    data = np.asarray(kspace)
    if data.ndim != 4:
        raise ValueError(f"kspace must be (n_echoes, n_coils, P, n_samples), got shape {data.shape}")
    n_e, n_c, n_p, n_s = data.shape
    power = margin_power(data, oversampling, guard_fraction=guard_fraction, edge_fraction=edge_fraction)
    keep = np.ones((n_e, n_p), dtype=bool) if received is None else np.asarray(received, dtype=bool)
    if keep.shape != (n_e, n_p):
        raise ValueError(f"received must be (n_echoes, P) = {(n_e, n_p)}, got {keep.shape}")
    if keep.all():  # every coil's values at once
        return sigma_from_power(power.transpose(0, 2, 1, 3).reshape(-1, n_c, power.shape[-1]))
    out = np.full(n_c, np.nan)
    for c in range(n_c):
        values = power[:, c][keep]
        if values.size:
            out[c] = np.sqrt(np.median(values) / np.log(2))
    return out


def margin_power(
    readouts: np.ndarray,
    oversampling: int,
    *,
    guard_fraction: float = GUARD_FRACTION,
    edge_fraction: float = EDGE_FRACTION,
) -> np.ndarray:
    """``|bin|^2`` of the margin bins of raw readouts ``(..., n_samples)`` complex: ``(..., B)`` float.

    Row by row the same numbers whatever the batch (numpy's FFT transforms each row alone), so one line's
    values and its frame's agree exactly."""
    data = np.asarray(readouts)
    bins = _unshifted_bins(data.shape[-1], oversampling, guard_fraction, edge_fraction)
    spectrum = np.fft.fft(data, axis=-1, norm="ortho")[..., bins]  # no fftshift copy
    return spectrum.real**2 + spectrum.imag**2


def sigma_from_power(power: np.ndarray) -> np.ndarray:
    """``sqrt(median |bin|^2 / ln 2)`` per coil of margin powers ``(L, n_coils, B)`` of ``L`` lines:
    ``(n_coils,)`` float64 (NaN for no lines)."""
    values = np.asarray(power)
    n_c = values.shape[1]
    if values.shape[0] == 0:
        return np.full(n_c, np.nan)
    return np.sqrt(np.median(values.transpose(1, 0, 2).reshape(n_c, -1), axis=1) / np.log(2))


@functools.lru_cache(maxsize=16)
def _unshifted_bins(n_samples: int, oversampling: int, guard_fraction: float, edge_fraction: float) -> np.ndarray:
    """:func:`readout_margin_bins` as indices of the unshifted FFT (read-only, cached)."""
    bins = np.fft.fftshift(np.arange(n_samples))[
        readout_margin_bins(n_samples, oversampling, guard_fraction, edge_fraction)
    ]
    bins.setflags(write=False)
    return bins
