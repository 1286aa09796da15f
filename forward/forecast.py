"""The generalized FORECAST signal equation (Zijlstra et al. 2019, Appendix A) for any k-points and times.

For a sample at in-plane ``k`` (cycles/pixel) acquired ``t`` after the excitation, on an echo with
white-marker dephasing moment ``kz`` (rad/mm)::

    s(k, t) = exp(-t / T2*) sum_n w_n exp(i kz z_n) exp(-2 pi i f_n t) exp(-2 pi i k . r_n)

over spins ``n`` at in-plane ``r_n`` (pixels from the FOV centre) and slice position ``z_n`` (mm), with
off-resonance ``f_n = gamma_bar dB0`` (Hz) and weight ``w_n`` (proton density x spin volume, in units where
a full pixel column of unit density gives 1).

Every sample has its own ``t``, so the paper evaluates one NUFFT per unique sampling time. Here the same sum
is one 3D type-3 NUFFT per echo: each spin is a source at ``(r_n, f_n)``, each sample a target at
``(k, t)``, since ``k . r + f t`` is a 3D inner product. That replaces ``n_spins x n_times`` complex
exponentials and per-time reductions over the slice with one spreading of the spins onto a fine grid, an FFT
and an interpolation at the samples; its cost grows with the number of spins and with the product of the
frequency spread and the echo's readout duration, not with the number of time points.
"""

from __future__ import annotations

import finufft
import numpy as np

from smarttrack.protocol.trajectory import to_finufft_points

from .planner import FFTW_PLANNER, Plan

__all__ = ["forecast_echo", "separable_background_echo", "direct_signal", "plane_gradient"]

# Frequency coordinates are passed to finufft in kHz and times in ms (type 3 rescales, this keeps the
# float32 coordinates near unity).
_T_SCALE_S = 1e-3


def _check_points(k: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = np.asarray(k, dtype=np.float64)
    if k.ndim < 2 or k.shape[-1] != 2:
        raise ValueError(f"k must be (..., 2) (k_read, k_phase) cycles/pixel, got shape {k.shape}")
    t = np.broadcast_to(np.asarray(t_s, dtype=np.float64), k.shape[:-1])
    if not (np.all(np.isfinite(k)) and np.all(np.isfinite(t))):
        raise ValueError("k or t_s contains non-finite values")
    return k.reshape(-1, 2), t.reshape(-1)


def forecast_echo(
    weights: np.ndarray,
    positions_px: np.ndarray,
    z_mm: np.ndarray,
    offres_hz: np.ndarray,
    k: np.ndarray,
    t_s: np.ndarray,
    kz_rad_per_mm: float,
    *,
    t2star_ms: float | None = None,
    eps: float = 1e-6,
    dtype: type = np.complex64,
    split_hz: float | None = 5000.0,
) -> np.ndarray:
    """Signal of a set of spins at the samples of one echo (finufft type-3 transforms).

    Parameters
    ----------
    weights : (n_spins,) real or complex
        Spin weights (proton density x volume; complex weights carry e.g. a coil phase).
    positions_px : (n_spins, 2) float
        In-plane (read, phase) position, pixels from the FOV centre.
    z_mm : (n_spins,) float
        Position along the slice normal, mm from the slice centre.
    offres_hz : (n_spins,) float
        Off-resonance frequency ``gamma_bar * dB0``, Hz.
    k : (..., 2) float
        Sample positions (k_read, k_phase), cycles/pixel.
    t_s : float array broadcastable to ``k.shape[:-1]``
        Sampling time after the excitation, seconds.
    kz_rad_per_mm : float
        White-marker dephasing moment of this echo (0 on the anatomical echo).
    t2star_ms : float, optional
        Uniform T2* of the spins (no decay when None).
    eps : float
        finufft tolerance (float32 points for complex64: about 1e-6 at best).
    dtype : complex64 or complex128
    split_hz : float or None
        Spins with ``|offres_hz|`` above this go through a transform of their own (None: one transform).

    Returns
    -------
    (k.shape[:-1]) complex ``dtype``
    """
    shape = np.shape(k)[:-1]
    k_flat, t = _check_points(k, t_s)
    w = np.asarray(weights).reshape(-1)
    pos = np.asarray(positions_px, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(z_mm, dtype=np.float64).reshape(-1)
    f = np.asarray(offres_hz, dtype=np.float64).reshape(-1)
    n = w.size
    if pos.shape[0] != n or z.size != n or f.size != n:
        raise ValueError(f"spin arrays disagree: weights {n}, positions {pos.shape}, z {z.size}, offres {f.size}")
    if not np.all(np.isfinite(f)):
        raise ValueError("offres_hz contains non-finite values")
    real = np.float32 if dtype == np.complex64 else np.float64
    out = np.zeros(t.size, dtype=dtype)
    if n and t.size:
        c = (w * np.exp(1j * kz_rad_per_mm * z)).astype(dtype)
        x_phase, x_read = to_finufft_points(k_flat, real)
        tgt_t = np.ascontiguousarray(2 * np.pi * t / _T_SCALE_S, real)
        # The fine grid of a type-3 transform grows with (spatial extent x k range) times (frequency spread x
        # time span). Spins far off resonance sit close to the device, so transforming them apart keeps both
        # grids small; the sum is the same.
        high = np.abs(f) > split_hz if split_hz else np.zeros(n, dtype=bool)
        for group in (~high, high):
            if not group.any():
                continue
            plan = Plan(3, 3, 1, eps=eps, isign=-1, dtype=np.dtype(dtype).name)
            src = (
                np.ascontiguousarray(pos[group, 1], real),
                np.ascontiguousarray(pos[group, 0], real),
                np.ascontiguousarray(f[group] * _T_SCALE_S, real),
            )
            plan.setpts(*src, x_phase, x_read, tgt_t)
            out += plan.execute(np.ascontiguousarray(c[group]))
    if t2star_ms is not None:
        out *= np.exp(-t / (t2star_ms * 1e-3)).astype(out.dtype)
    return out.reshape(shape)


def plane_gradient(geometry, pixel_mm, gradient_hz_per_mm) -> tuple[np.ndarray, float]:
    """A linear B0 gradient in a plane's terms, as :func:`separable_background_echo` takes it.

    Parameters
    ----------
    geometry : PlaneGeometry
        The plane (``read_dir``, ``phase_dir``, ``slice_dir``, scanner unit vectors).
    pixel_mm : (2,) float
        Pixel size (read, phase).
    gradient_hz_per_mm : (3,) float
        The gradient, scanner (x, y, z), Hz/mm.

    Returns
    -------
    hz_per_px : (2,) float64
        In-plane part, Hz per pixel along read and phase.
    hz_per_mm_slice : float
        Part along the slice normal, Hz/mm.
    """
    g = np.asarray(gradient_hz_per_mm, dtype=np.float64)
    px = np.asarray(pixel_mm, dtype=np.float64)
    in_plane = np.array([g @ np.asarray(geometry.read_dir), g @ np.asarray(geometry.phase_dir)]) * px
    return in_plane, float(g @ np.asarray(geometry.slice_dir))


def separable_background_echo(
    density_uv: np.ndarray,
    step_px: tuple[float, float],
    origin_px: tuple[float, float],
    profile_z: np.ndarray,
    z_mm: np.ndarray,
    k: np.ndarray,
    t_s: np.ndarray,
    kz_rad_per_mm: float,
    *,
    f0_hz: float = 0.0,
    gradient_hz_per_px: tuple[float, float] = (0.0, 0.0),
    gradient_hz_per_mm_slice: float = 0.0,
    t2star_ms: float | None = None,
    eps: float = 1e-6,
    dtype: type = np.complex64,
) -> np.ndarray:
    """Signal of spins on a uniform grid with separable weights ``density_uv(u, v) * profile_z(z)``.

    The off-resonance is linear, ``f0 + g . r + g_z z``, so the in-plane part is a shift of k by ``g t`` and
    the slice part a shift of ``kz`` by ``-2 pi g_z t``: the slice is reduced first (a sum over ``z`` per
    sample) and the in-plane grid goes through one finufft type-2 transform.

    Parameters
    ----------
    density_uv : (n_u, n_v) real or complex
        In-plane weights on the grid (read, phase).
    step_px : (2,) float
        Grid spacing in pixels (read, phase).
    origin_px : (2,) float
        Position of grid point ``(0, 0)`` in pixels from the FOV centre.
    profile_z : (n_z,) float
        Slice weights at ``z_mm``.
    z_mm : (n_z,) float
        Slice positions, mm.
    k, t_s, kz_rad_per_mm, t2star_ms, eps, dtype
        As in :func:`forecast_echo`.
    f0_hz, gradient_hz_per_px, gradient_hz_per_mm_slice : float
        Linear off-resonance: offset, in-plane gradient (Hz per pixel, read and phase), slice gradient.

    Returns
    -------
    (k.shape[:-1]) complex ``dtype``
    """
    shape = np.shape(k)[:-1]
    k_flat, t = _check_points(k, t_s)
    rho = np.asarray(density_uv)
    if rho.ndim != 2:
        raise ValueError(f"density_uv must be (n_u, n_v), got shape {rho.shape}")
    prof = np.asarray(profile_z, dtype=np.float64).reshape(-1)
    z = np.asarray(z_mm, dtype=np.float64).reshape(-1)
    if prof.size != z.size:
        raise ValueError(f"profile_z has {prof.size} entries for {z.size} slice positions")
    g = np.asarray(gradient_hz_per_px, dtype=np.float64)
    kk = k_flat + g[None, :] * t[:, None]
    step = np.asarray(step_px, dtype=np.float64)
    if np.abs(kk).max(initial=0) * step.max() > 0.5:
        raise ValueError(f"grid step {step_px} px is too coarse for |k| up to {np.abs(kk).max():.3f} cycles/pixel")
    # finufft mode m (modeord 0) is grid index m + n // 2.
    n = np.array(rho.shape)
    mode0_px = np.asarray(origin_px, dtype=np.float64) + (n // 2) * step
    real = np.float32 if dtype == np.complex64 else np.float64
    x_phase, x_read = to_finufft_points(kk * step[None, :], real)
    modes = np.ascontiguousarray(rho.T.astype(dtype))  # (n_v, n_u): first mode axis pairs with x_phase
    with FFTW_PLANNER:  # a one-off transform makes and frees a plan
        inplane = finufft.nufft2d2(x_phase, x_read, modes, eps=eps, isign=-1)
    inplane = inplane * np.exp(-2j * np.pi * (kk @ mode0_px))
    kz_t = kz_rad_per_mm - 2 * np.pi * gradient_hz_per_mm_slice * t
    slab = (
        np.exp(1j * np.outer(kz_t, z)) @ prof
        if gradient_hz_per_mm_slice
        else np.full(t.size, np.sum(prof * np.exp(1j * kz_rad_per_mm * z)))
    )
    out = inplane * slab * np.exp(-2j * np.pi * f0_hz * t)
    if t2star_ms is not None:
        out = out * np.exp(-t / (t2star_ms * 1e-3))
    return out.astype(dtype).reshape(shape)


def direct_signal(
    weights: np.ndarray,
    positions_px: np.ndarray,
    z_mm: np.ndarray,
    offres_hz: np.ndarray,
    k: np.ndarray,
    t_s: np.ndarray,
    kz_rad_per_mm: float,
    *,
    t2star_ms: float | None = None,
) -> np.ndarray:
    """Brute-force evaluation of the signal equation in float64: the test oracle, O(n_spins x n_samples).

    Same arguments and result as :func:`forecast_echo`; meant for small cases only.
    """
    shape = np.shape(k)[:-1]
    k_flat, t = _check_points(k, t_s)
    w = np.asarray(weights).reshape(-1)
    pos = np.asarray(positions_px, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(z_mm, dtype=np.float64).reshape(-1)
    f = np.asarray(offres_hz, dtype=np.float64).reshape(-1)
    if w.size * t.size > 5e8:
        raise ValueError(f"direct_signal is an oracle for small cases: {w.size} spins x {t.size} samples is too big")
    c = w * np.exp(1j * kz_rad_per_mm * z)
    out = np.empty(t.size, dtype=np.complex128)
    for start in range(0, t.size, 256):
        sl = slice(start, start + 256)
        phase = k_flat[sl] @ pos.T + np.outer(t[sl], f)
        out[sl] = np.exp(-2j * np.pi * phase) @ c
    if t2star_ms is not None:
        out *= np.exp(-t / (t2star_ms * 1e-3))
    return out.reshape(shape)
