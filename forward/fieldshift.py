"""Susceptibility-induced field shift: Fourier dipole kernel with aliasing handled, and the sphere oracle.

The field shift along B0 of a weak susceptibility distribution is the convolution of ``delta_chi * B0``
with the dipole kernel, in k-space ``D(k) = 1/3 - (k . b0)^2 / |k|^2`` (Salomir et al., Concepts Magn Reson
2003; Marques & Bowtell, Concepts Magn Reson 2005), the 1/3 being the Lorentz-sphere correction, and
``D(0) = 0`` (a spherical far boundary). An FFT makes the convolution periodic: copies of the sample one
grid length away add their field. Two remedies:

- ``zero_pad``: embed the grid ``pad`` times larger (memory and time grow by ``pad**3``);
- ``alias_subtraction`` (Bouwman & Bakker, MRM 68:621-630, 2012): compute the periodic field on the fine
  grid, and the smooth alias error at coarse resolution, where padding is cheap, and subtract it. The same
  coarse pass adds the field of device parts outside the fine grid (a needle shaft).
"""

from __future__ import annotations

import numpy as np
import scipy.fft

__all__ = [
    "dipole_kernel",
    "field_shift_periodic_t",
    "field_shift_t",
    "sphere_field_t",
    "block_mean",
    "device_field_t",
]

_WORKERS = 2  # the machines this runs on have 2 cores to share


def _b0_unit(b0_dir) -> np.ndarray:
    b = np.asarray(b0_dir, dtype=np.float64).reshape(-1)
    if b.shape != (3,) or np.linalg.norm(b) == 0:
        raise ValueError(f"b0_dir must be a non-zero 3-vector, got {b.tolist()}")
    return b / np.linalg.norm(b)


def dipole_kernel(shape: tuple[int, int, int], spacing_mm: float, b0_dir=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``D(k) = 1/3 - (k . b)^2 / |k|^2`` on the ``rfftn`` grid of ``shape``: ``(n0, n1, n2 // 2 + 1)`` float64.

    ``b0_dir`` is B0 in the grid-axes frame (need not be an axis).
    """
    b = _b0_unit(b0_dir)
    k0 = np.fft.fftfreq(shape[0], spacing_mm)[:, None, None]
    k1 = np.fft.fftfreq(shape[1], spacing_mm)[None, :, None]
    k2 = np.fft.rfftfreq(shape[2], spacing_mm)[None, None, :]
    k2sum = k0**2 + k1**2 + k2**2
    kb = k0 * b[0] + k1 * b[1] + k2 * b[2]
    with np.errstate(invalid="ignore", divide="ignore"):
        d = 1.0 / 3.0 - kb**2 / k2sum
    d[0, 0, 0] = 0.0
    return d


def _check_chi(chi: np.ndarray, spacing_mm: float) -> np.ndarray:
    chi = np.asarray(chi)
    if chi.ndim != 3:
        raise ValueError(f"chi must be a 3D grid, got shape {chi.shape}")
    if not np.all(np.isfinite(chi)):
        raise ValueError("chi contains non-finite values")
    if not spacing_mm > 0:
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    return chi


def field_shift_periodic_t(chi: np.ndarray, spacing_mm: float, b0_t: float, b0_dir=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Field shift (tesla) of ``chi`` treated as periodic: ``(n0, n1, n2)`` float64, aliasing included."""
    chi = _check_chi(chi, spacing_mm)
    spec = scipy.fft.rfftn(chi.astype(np.float64), workers=_WORKERS)
    spec *= dipole_kernel(chi.shape, spacing_mm, b0_dir)
    return scipy.fft.irfftn(spec, chi.shape, workers=_WORKERS) * b0_t


def _zero_padded_t(chi: np.ndarray, spacing_mm: float, b0_t: float, b0_dir, pad: float) -> np.ndarray:
    padded = tuple(int(np.ceil(n * pad)) for n in chi.shape)
    spec = scipy.fft.rfftn(chi.astype(np.float64), padded, workers=_WORKERS)
    spec *= dipole_kernel(padded, spacing_mm, b0_dir)
    full = scipy.fft.irfftn(spec, padded, workers=_WORKERS)
    return full[: chi.shape[0], : chi.shape[1], : chi.shape[2]] * b0_t


def block_mean(a: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor**3`` blocks of a 3D array whose sizes are multiples of ``factor``."""
    n = a.shape
    if any(s % factor for s in n):
        raise ValueError(f"grid shape {n} is not a multiple of the coarse factor {factor}")
    return a.reshape(n[0] // factor, factor, n[1] // factor, factor, n[2] // factor, factor).mean(axis=(1, 3, 5))


def field_shift_t(
    chi: np.ndarray,
    spacing_mm: float,
    b0_t: float,
    b0_dir=(0.0, 0.0, 1.0),
    *,
    method: str = "alias_subtraction",
    pad: float = 2.0,
    coarse_factor: int = 4,
    coarse_pad: float = 3.0,
    far_chi: np.ndarray | None = None,
    far_origin: tuple[int, int, int] = (0, 0, 0),
) -> np.ndarray:
    """Field shift along B0 (tesla) of a susceptibility grid, free of periodic aliasing.

    Parameters
    ----------
    chi : (n0, n1, n2) float
        Susceptibility difference (dimensionless SI) on an isotropic grid.
    spacing_mm : float
        Voxel size.
    b0_t : float
        Main field (tesla).
    b0_dir : (3,) float
        B0 direction in the grid-axes frame.
    method : {"alias_subtraction", "zero_pad", "periodic"}
        How aliasing is handled; ``periodic`` keeps it (for comparison).
    pad : float
        Zero-padding factor per axis of ``zero_pad``.
    coarse_factor : int
        Coarse-grid factor of ``alias_subtraction``; the grid sizes must be multiples of it.
    coarse_pad : float
        Zero-padding factor of the coarse pass.
    far_chi : (m0, m1, m2) float, optional
        The device on a larger coarse grid (spacing ``coarse_factor * spacing_mm``) in which ``chi``'s
        block-mean occupies ``far_origin + [0, n / coarse_factor)``; that block is replaced by it, the rest
        adds its field (parts of the device outside the fine grid).

    Returns
    -------
    (n0, n1, n2) float64 tesla.
    """
    chi = _check_chi(chi, spacing_mm)
    if method == "periodic":
        return field_shift_periodic_t(chi, spacing_mm, b0_t, b0_dir)
    if method == "zero_pad":
        if pad < 1:
            raise ValueError(f"pad must be >= 1, got {pad}")
        return _zero_padded_t(chi, spacing_mm, b0_t, b0_dir, pad)
    if method != "alias_subtraction":
        raise ValueError(f"unknown field method {method!r}; use alias_subtraction, zero_pad or periodic")
    f = int(coarse_factor)
    if f < 1:
        raise ValueError(f"coarse_factor must be >= 1, got {coarse_factor}")
    fine = field_shift_periodic_t(chi, spacing_mm, b0_t, b0_dir)
    coarse = block_mean(chi.astype(np.float64), f)
    big_h = f * spacing_mm
    periodic_c = field_shift_periodic_t(coarse, big_h, b0_t, b0_dir)
    if far_chi is None:
        far = coarse
        o = (0, 0, 0)
    else:
        far = np.array(far_chi, dtype=np.float64)
        o = tuple(int(v) for v in far_origin)
        blk = tuple(slice(a, a + n) for a, n in zip(o, coarse.shape, strict=True))
        if any(s.stop > m or s.start < 0 for s, m in zip(blk, far.shape, strict=True)):
            raise ValueError(f"fine block at coarse origin {o} of shape {coarse.shape} leaves far_chi {far.shape}")
        far[blk] = coarse
    padded = tuple(int(np.ceil(n * coarse_pad)) for n in far.shape)
    spec = scipy.fft.rfftn(far, padded, workers=_WORKERS)
    spec *= dipole_kernel(padded, big_h, b0_dir)
    full_c = scipy.fft.irfftn(spec, padded, workers=_WORKERS) * b0_t
    # One coarse voxel beyond each face, so interpolation covers the outer half voxel: the padded field is
    # physical there, the periodic one continues smoothly into the next period (wrap).
    ring = [np.arange(-1, m + 1) for m in coarse.shape]
    box_c = full_c[np.ix_(*[(r + a) % p for r, a, p in zip(ring, o, padded, strict=True)])]
    periodic_ring = periodic_c[np.ix_(*[r % m for r, m in zip(ring, coarse.shape, strict=True)])]
    up = _upsample_linear(box_c - periodic_ring, f, chi.shape)
    return fine + up


def _upsample_linear(ext: np.ndarray, f: int, shape: tuple[int, int, int]) -> np.ndarray:
    """Separable linear interpolation from a coarse grid with a one-voxel ring to the fine grid.

    Coarse voxel ``m`` (ring index ``m + 1``) covers fine voxels ``f m .. f m + f - 1``.
    """
    out = ext
    for axis, n in enumerate(shape):
        x = (np.arange(n) - (f - 1) / 2) / f + 1.0
        i0 = np.floor(x).astype(int)
        w1 = x - i0
        mat = np.zeros((n, ext.shape[axis]))
        mat[np.arange(n), i0] = 1 - w1
        mat[np.arange(n), i0 + 1] = w1
        out = np.moveaxis(np.tensordot(mat, out, axes=([1], [axis])), 0, axis)
    return out


def sphere_field_t(
    points_mm: np.ndarray,
    center_mm,
    radius_mm: float,
    delta_chi: float,
    b0_t: float,
    b0_dir=(0.0, 0.0, 1.0),
) -> np.ndarray:
    """Analytic field shift of a uniformly magnetised sphere (tesla), the oracle of the Fourier method.

    Outside: ``delta_chi B0 / 3 (a / r)^3 (3 cos^2 theta - 1)``, theta the angle to B0; inside: 0 (with the
    Lorentz correction, Schenck, Med Phys 23:815, 1996). ``points_mm``: ``(..., 3)``; returns ``(...)``.
    """
    b = _b0_unit(b0_dir)
    d = np.asarray(points_mm, dtype=np.float64) - np.asarray(center_mm, dtype=np.float64)
    r2 = np.sum(d * d, axis=-1)
    out = np.zeros(r2.shape)
    outside = r2 > radius_mm**2
    r2o = r2[outside]
    cos2 = (d[outside] @ b) ** 2 / r2o
    out[outside] = delta_chi * b0_t / 3 * radius_mm**3 / r2o**1.5 * (3 * cos2 - 1)
    return out


def device_field_t(
    device,
    shape: tuple[int, int, int],
    spacing_mm: float,
    b0_t: float,
    b0_grid,
    *,
    offset_mm=(0.0, 0.0, 0.0),
    axes: np.ndarray | None = None,
    coarse_factor: int = 4,
    supersample: int = 4,
    margin_coarse: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Rasterize a device and compute its field on a grid, including its parts outside the grid.

    When the device reaches beyond the grid (a needle shaft), the fine field grid gets a margin of
    ``margin_coarse`` coarse voxels and the device is also rasterized on a coarse grid covering all of it
    (``extent_mm``), whose far parts add their field (:func:`field_shift_t` with ``far_chi``). The field
    grid is rounded up to a multiple of ``coarse_factor`` on the high side.

    Parameters
    ----------
    device : DeviceModel
        Anything with ``rasterize_materials`` and ``extent_mm`` (:mod:`smarttrack.forward.devices`).
    shape, spacing_mm, offset_mm, axes
        The grid as in ``DeviceModel.rasterize_materials``.
    b0_t : float
        Main field (tesla).
    b0_grid : (3,) float
        B0 direction in the grid-axes frame.

    Returns
    -------
    field_t : (n0, n1, n2) float64 tesla
    fraction : (n0, n1, n2) float32 metal fraction
    """
    f = int(coarse_factor)
    axes = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64)
    n = np.array(shape)
    big_h = f * spacing_mm
    ext = device.extent_mm() @ axes.T + np.asarray(offset_mm, dtype=np.float64)  # grid frame
    half = (n - 1) / 2 * spacing_mm
    leaves = bool(np.any(ext.min(axis=0) < -half) or np.any(ext.max(axis=0) > half))
    # Where the device leaves the grid, a fine margin keeps the coarse far part away from the spins.
    m = int(np.ceil(margin_coarse * big_h / spacing_mm)) if leaves else 0
    ext_n = -(-(n + 2 * m) // f) * f
    extra_hi = ext_n - n - 2 * m
    # The field grid's centre sits (extra_hi / 2) voxels above the requested grid's centre.
    off = np.asarray(offset_mm, dtype=np.float64) - extra_hi / 2 * spacing_mm
    chi, frac = device.rasterize_materials(tuple(int(v) for v in ext_n), spacing_mm, off, axes, supersample)
    if leaves:
        ext_f = ext - extra_hi / 2 * spacing_mm
        half_f = ext_n * spacing_mm / 2
        lo_pad = np.maximum(0, np.ceil((-half_f - ext_f.min(axis=0)) / big_h + 1)).astype(int)
        hi_pad = np.maximum(0, np.ceil((ext_f.max(axis=0) - half_f) / big_h + 1)).astype(int)
        far_shape = tuple(int(v) for v in ext_n // f + lo_pad + hi_pad)
        shift = (hi_pad - lo_pad) / 2 * big_h  # far-grid centre relative to the field-grid centre
        far_chi, _ = device.rasterize_materials(far_shape, big_h, off - shift, axes, supersample)
        field = field_shift_t(
            chi, spacing_mm, b0_t, b0_grid, coarse_factor=f, far_chi=far_chi, far_origin=tuple(int(v) for v in lo_pad)
        )
    else:
        field = field_shift_t(chi, spacing_mm, b0_t, b0_grid, coarse_factor=f)
    sl = tuple(slice(m, m + int(v)) for v in n)
    return field[sl], frac[sl]
