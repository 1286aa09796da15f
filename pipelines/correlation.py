"""Phase correlation of raw non-Cartesian k-space against a template, and the product over echoes.

Zijlstra et al. 2019, Methods "Reconstruction": PC works element-wise in k-space, so it is applied to the
raw undersampled radial samples, ``M = sign(S * conj(T))``, then reconstructed with the density-compensated
adjoint NUFFT. A data set that is the template shifted by ``d`` pixels gives ``M = exp(-2 pi i k . d)`` and
a PC image peaking at ``d``; the template holds the device at the FOV centre.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["coil_combine_sos", "echo_product", "phase_correlate"]


def phase_correlate(kspace: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Normalised cross-power spectrum ``sign(S * conj(T))`` per sample.

    Parameters
    ----------
    kspace : (n_echoes, n_coils, n_profiles, n_samples) complex64
        Forward-order samples of one frame (zeros where a line is missing).
    template : (n_echoes, n_profiles, n_samples) complex64
        Template samples at the same k positions (the frame's profile subset).

    Returns
    -------
    (n_echoes, n_coils, n_profiles, n_samples) complex64 of unit magnitude, 0 where either input is 0.
    """
    if kspace.ndim != 4:
        raise ValueError(f"kspace must be (echoes, coils, profiles, samples), got shape {kspace.shape}")
    if template.shape != (kspace.shape[0], *kspace.shape[2:]):
        raise ValueError(
            f"template shape {template.shape} does not match (echoes, profiles, samples) of kspace {kspace.shape}"
        )
    cross = kspace * np.conj(template)[:, None]
    mag = np.abs(cross)
    # Where a sample is 0 (missing line, template null) it carries no phase: contribute nothing.
    np.divide(cross, mag, out=cross, where=mag > 0)
    return cross.astype(np.complex64, copy=False)


def coil_combine_sos(images: np.ndarray, axis: int = 1) -> np.ndarray:
    """Root sum of squares over the coil axis: ``(..., n_coils, ...) complex -> float32`` without that axis."""
    # re^2 + im^2 of each coil from its float32 view (np.abs takes a square root that squaring undoes), the
    # coils added slice by slice: 0.89 -> 0.45 ms for 4 x 2 x 192^2 complex64 against |z| squared in place.
    coils = np.moveaxis(np.asarray(images), axis, 0)
    if coils.dtype != np.complex64:
        coils = coils.astype(np.complex64)
    total: np.ndarray | None = None
    for coil in coils:
        if coil.ndim == 0 or coil.strides[-1] != coil.itemsize:  # a float32 view needs the last axis contiguous
            coil = np.ascontiguousarray(coil)
        parts = coil.view(np.float32)  # (..., 2 nx): re, im interleaved
        square = parts * parts
        power = square[..., 0::2] + square[..., 1::2]
        if total is None:
            total = power
        else:
            total += power
    assert total is not None  # at least one coil
    return np.sqrt(total, out=total)


def echo_product(pc_images: np.ndarray, echoes: Sequence[int] | None = None) -> np.ndarray:
    """Pixel-wise product of the coil-combined PC magnitude images of the selected echoes.

    Parameters
    ----------
    pc_images : (n_echoes, ny, nx) float32
        Coil-combined PC magnitudes.
    echoes : sequence of int, optional
        0-based echoes to multiply (default all); a device must correlate in every one of them.

    Returns
    -------
    (ny, nx) float32
    """
    if pc_images.ndim != 3:
        raise ValueError(f"pc_images must be (echoes, ny, nx), got shape {pc_images.shape}")
    idx = range(pc_images.shape[0]) if echoes is None else list(echoes)
    if not idx:
        raise ValueError("echo_product needs at least one echo")
    bad = [e for e in idx if not 0 <= e < pc_images.shape[0]]
    if bad:
        raise ValueError(f"echoes {bad} out of range for {pc_images.shape[0]} echoes")
    out = np.abs(pc_images[idx[0]]).astype(np.float32, copy=True)
    for e in idx[1:]:
        out *= np.abs(pc_images[e])
    return out
