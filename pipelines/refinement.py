"""Sub-pixel refinement of several devices' PC peaks with cancellation of their mutual interference.

Phase correlation normalises the cross-power spectrum, ``sign(S conj(T))``. With one device that is an exact
phase ramp and the PC peak sits on the device; with several, ``S = sum_d a_d T e^{-2 pi i k . d}`` and the
sign of a sum of phasors mixes them, moving every peak by a few tenths of a pixel (0.2 mm on the paper's
five spheres). Here each device's PC is recomputed from the data with the *other* devices' modelled
signal subtracted (their complex amplitudes per echo and coil by least squares), and its peak is found by
evaluating that PC image exactly (a direct sum over the samples) at the peak and its four neighbours,
then a 3-point Gaussian fit per axis (:func:`~smarttrack.pipelines.peaks.peak_offset`). The PC image of one
device is cheap to evaluate at a few points:
``I(r0 + delta) = sum_j c_j e^{2 pi i k_j . r0} e^{2 pi i k_j . delta}``, with the stencil phasors fixed per
undersampling pattern.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .peaks import peak_offset

__all__ = ["StencilPhasors", "refine_with_cancellation"]

_STENCIL = np.array([[0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])  # (x_read, y_phase) px


class StencilPhasors:
    """``exp(2 pi i k . delta)`` for the 5-point stencil, for one pattern's k: ``(K, 5)`` complex64.

    ``traj``: (..., 2) k (cycles/pixel), flattened in the order of the samples it is used with.
    """

    def __init__(self, traj: np.ndarray):
        k = np.asarray(traj, dtype=np.float64).reshape(-1, 2)
        self.k = k.astype(np.float32)
        self.phasors = np.exp(2j * np.pi * (k @ _STENCIL.T)).astype(np.complex64)


def refine_with_cancellation(
    kspace: np.ndarray,
    template: np.ndarray,
    weights: np.ndarray,
    stencil: StencilPhasors,
    positions_px: np.ndarray,
    echoes: Sequence[int] | None = None,
    n_iter: int = 2,
) -> np.ndarray:
    """Refine device positions jointly, each from its own interference-free PC.

    Parameters
    ----------
    kspace : (n_echoes, n_coils, K) complex64
        Forward-order samples of one frame (the pattern's samples flattened).
    template : (n_echoes, K) complex64
        Template at the same samples.
    weights : (K,) float32
        Density compensation of the pattern.
    stencil : StencilPhasors
        Of the same samples.
    positions_px : (N, 2) float
        Starting positions (x_read, y_phase) in pixels from the FOV centre (the PC peaks).
    echoes : sequence of int, optional
        Echoes whose PC images are multiplied (default all).
    n_iter : int
        Refinement passes (each re-fits the amplitudes at the updated positions).

    Returns
    -------
    (N, 2) float64 refined (x_read, y_phase) pixels.
    """
    e_all, _, n_k = kspace.shape
    if template.shape != (e_all, n_k) or weights.shape != (n_k,) or stencil.k.shape[0] != n_k:
        raise ValueError(
            f"kspace {kspace.shape}, template {template.shape}, weights {weights.shape} and stencil "
            f"{stencil.k.shape} do not describe the same samples"
        )
    idx = list(range(e_all)) if echoes is None else list(echoes)
    pos = np.array(positions_px, dtype=np.float64).reshape(-1, 2)
    if pos.shape[0] == 0:
        return pos
    k = stencil.k
    s = np.ascontiguousarray(kspace[idx], dtype=np.complex64)  # (E, C, K)
    t = np.ascontiguousarray(template[idx], dtype=np.complex64)  # (E, K)
    t_sign = (np.conj(t) / np.maximum(np.abs(t), 1e-30)).astype(np.complex64)
    w = weights.astype(np.float32)
    for _ in range(max(1, n_iter)):
        phase = (pos.astype(np.float32) @ k.T).astype(np.complex64)
        ramps = np.exp((-2j * np.pi) * phase)  # (N, K): device d at pos[d]
        basis = t[:, None, :] * ramps[None]  # (E, N, K)
        # Least-squares amplitudes per echo and coil: S_ec ~ sum_d a_ecd basis_ed.
        gram = (np.conj(basis) @ basis.transpose(0, 2, 1)).astype(np.complex128)  # (E, N, N)
        rhs = (s @ np.conj(basis).transpose(0, 2, 1)).astype(np.complex128)  # (E, C, N)
        amps = np.linalg.solve(gram[:, None], rhs[..., None])[..., 0].astype(np.complex64)
        # Each device's PC from the data less the other devices: the residual plus its own model.
        own = amps[..., None] * basis[:, None]  # (E, C, N, K)
        own += (s - own.sum(axis=2))[:, :, None]
        own *= t_sign[:, None, None]
        mag = np.abs(own)
        np.maximum(mag, 1e-30, out=mag)
        np.divide(w, mag, out=mag)
        own *= mag
        own *= np.conj(ramps)  # centre each device's stencil on its position
        values = own @ stencil.phasors  # (E, C, N, 5): each device's PC image at its stencil points
        pc = np.sqrt((values.real**2 + values.imag**2).sum(axis=1)).prod(axis=0)  # (N, 5)
        step = np.stack([peak_offset(pc[:, 1], pc[:, 0], pc[:, 2]), peak_offset(pc[:, 3], pc[:, 0], pc[:, 4])], axis=-1)
        pos = pos + step
    return pos
