"""Sampling density compensation for non-Cartesian k-space: the Pipe-Menon fixed-point iteration.

Pipe & Menon, "Sampling density compensation in MRI: rationale and an iterative numerical solution",
MRM 41:179-186 (1999): find weights ``w`` with ``sum_j w_j C(k_i - k_j) = 1`` at every sample ``i`` for a
compact, positive kernel ``C`` by iterating ``w <- w / (C w)``. The kernel interactions are an explicit
sparse matrix over sample pairs closer than the kernel radius (scipy's k-d tree), computed once per
trajectory, so the iteration is a handful of sparse mat-vecs.

Weights come out in k-space area units (cycles/pixel squared): a uniform density of samples with spacing
``dk`` gets ``w = dk**2``, so ``sum(w)`` is the sampled area (``pi / 4`` for a fully sampled disk of
radius 0.5) and the weighted adjoint NUFFT of a point object of unit amplitude peaks at ``sum(w)``.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree
from scipy.special import i0

__all__ = ["kaiser_bessel_kernel", "pipe_menon_dcf"]


def kaiser_bessel_kernel(distance_px: np.ndarray, width_px: float, beta: float) -> np.ndarray:
    """Radial Kaiser-Bessel kernel ``I0(beta sqrt(1 - (2 d / W)^2)) / I0(beta)``, zero for ``d >= W / 2``.

    ``distance_px``: any shape, distances in recon-grid cells (k * matrix). Returns float64, same shape.
    """
    d = np.asarray(distance_px, dtype=np.float64)
    arg = 1.0 - (2.0 * d / width_px) ** 2
    return np.where(arg > 0, i0(beta * np.sqrt(np.clip(arg, 0.0, None))) / i0(beta), 0.0)


def _kernel_area_px2(width_px: float, beta: float) -> float:
    """Integral of the radial kernel over the plane, in grid cells squared."""
    r = np.linspace(0.0, width_px / 2, 2001)
    f = kaiser_bessel_kernel(r, width_px, beta) * 2 * np.pi * r
    return float(np.sum((f[1:] + f[:-1]) * np.diff(r)) / 2)


def pipe_menon_dcf(
    traj: np.ndarray,
    shape: tuple[int, int],
    n_iter: int = 30,
    kernel_width_px: float = 4.0,
    beta: float = 8.0,
) -> np.ndarray:
    """Density compensation weights for arbitrary 2D k-space points (Pipe-Menon iteration).

    Parameters
    ----------
    traj : (..., 2) float
        k-space points (k_read, k_phase) in cycles/pixel.
    shape : (ny, nx)
        Recon matrix; sets the grid cell that ``kernel_width_px`` is measured in.
    n_iter : int
        Fixed-point iterations (the residual ``max |C w - 1|`` falls below a percent within ~20).
    kernel_width_px : float
        Diameter of the convolution kernel in recon-grid cells; wider is smoother and more regularised,
        narrower follows the local density more closely.
    beta : float
        Kaiser-Bessel shape parameter.

    Returns
    -------
    (traj.shape[:-1]) float32 weights in cycles/pixel squared, all positive.
    """
    traj = np.asarray(traj, dtype=np.float64)
    if traj.ndim < 2 or traj.shape[-1] != 2:
        raise ValueError(f"traj must be (..., 2) cycles/pixel, got shape {traj.shape}")
    if not np.all(np.isfinite(traj)):
        raise ValueError("traj contains non-finite k-space coordinates")
    if len(shape) != 2 or min(shape) < 2:
        raise ValueError(f"shape must be (ny, nx) with both >= 2, got {shape}")
    if n_iter < 1:
        raise ValueError(f"n_iter must be >= 1, got {n_iter}")
    if kernel_width_px <= 0:
        raise ValueError(f"kernel_width_px must be positive, got {kernel_width_px}")
    ny, nx = shape
    # Distances in grid cells: k_read scales with nx, k_phase with ny.
    pts = traj.reshape(-1, 2) * np.array([nx, ny], dtype=np.float64)
    tree = cKDTree(pts)
    # coo output keeps zero distances (the self pair, coincident points such as k = 0 of every spoke).
    pairs = tree.sparse_distance_matrix(tree, kernel_width_px / 2, output_type="coo_matrix")
    n = pts.shape[0]
    values = kaiser_bessel_kernel(pairs.data, kernel_width_px, beta)
    kernel = sparse.csr_matrix((values, (pairs.row, pairs.col)), shape=(n, n))
    kernel.sum_duplicates()

    w = np.ones(n, dtype=np.float64)
    for _ in range(n_iter):
        w = w / (kernel @ w)
    # Fixed point has C w = 1 in units of one kernel area; convert to cycles/pixel squared.
    w *= _kernel_area_px2(kernel_width_px, beta) / (nx * ny)
    return w.reshape(traj.shape[:-1]).astype(np.float32)
