"""Exact references for the pipelines tests: a brute-force NUDFT and small synthetic objects."""

from __future__ import annotations

import numpy as np


def nudft_forward(traj: np.ndarray, image: np.ndarray) -> np.ndarray:
    """``s(k) = sum_r image(r) exp(-2 pi i k . r)``, r in pixels from the FOV centre (protocol convention)."""
    ny, nx = image.shape
    y, x = np.mgrid[:ny, :nx]
    x = (x - nx // 2).ravel()
    y = (y - ny // 2).ravel()
    k = traj.reshape(-1, 2)
    phase = np.exp(-2j * np.pi * (np.outer(k[:, 0], x) + np.outer(k[:, 1], y)))
    return (phase @ image.ravel()).reshape(traj.shape[:-1])


def nudft_adjoint(traj: np.ndarray, data: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``a(r) = sum_j data_j exp(+2 pi i k_j . r)`` on the (ny, nx) grid."""
    ny, nx = shape
    y, x = np.mgrid[:ny, :nx]
    x = (x - nx // 2).ravel()
    y = (y - ny // 2).ravel()
    k = traj.reshape(-1, 2)
    phase = np.exp(2j * np.pi * (np.outer(x, k[:, 0]) + np.outer(y, k[:, 1])))
    return (phase @ data.ravel()).reshape(shape)


def gaussian_blobs(shape: tuple[int, int], centres_px: np.ndarray, sigma_px: float,
                   amplitudes: np.ndarray | None = None) -> np.ndarray:
    """Sum of Gaussian blobs at ``centres_px: (n, 2)`` (x_read, y_phase) pixels from the FOV centre."""
    ny, nx = shape
    y, x = np.mgrid[:ny, :nx]
    x = x - nx // 2
    y = y - ny // 2
    amplitudes = np.ones(len(centres_px)) if amplitudes is None else amplitudes
    img = np.zeros(shape)
    for (cx, cy), a in zip(centres_px, amplitudes, strict=True):
        img += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma_px**2))
    return img


def blob_kspace(traj: np.ndarray, centres_px: np.ndarray, sigma_px: float,
                amplitudes: np.ndarray | None = None) -> np.ndarray:
    """Analytic (continuous) spectrum of :func:`gaussian_blobs` at ``traj`` (exact for sigma >= 1 px)."""
    k = np.asarray(traj, dtype=np.float64)
    amplitudes = np.ones(len(centres_px)) if amplitudes is None else amplitudes
    env = 2 * np.pi * sigma_px**2 * np.exp(-2 * np.pi**2 * sigma_px**2 * (k[..., 0] ** 2 + k[..., 1] ** 2))
    out = np.zeros(k.shape[:-1], dtype=np.complex128)
    for (cx, cy), a in zip(centres_px, amplitudes, strict=True):
        out += a * env * np.exp(-2j * np.pi * (k[..., 0] * cx + k[..., 1] * cy))
    return out
