"""Sampling density compensation for non-Cartesian k-space: the Pipe-Menon fixed-point iteration, and
the analytic weights of radial spokes.

Pipe & Menon, "Sampling density compensation in MRI: rationale and an iterative numerical solution",
MRM 41:179-186 (1999): find weights ``w`` with ``sum_j w_j C(k_i - k_j) = 1`` at every sample ``i`` for a
compact, positive kernel ``C`` by iterating ``w <- w / (C w)``. The kernel interactions are an explicit
sparse matrix over sample pairs closer than the kernel radius (scipy's k-d tree), computed once per
trajectory, so the iteration is a handful of sparse mat-vecs.

Weights come out in k-space area units (cycles/pixel squared): a uniform density of samples with spacing
``dk`` gets ``w = dk**2``, so ``sum(w)`` is the sampled area (``pi / 4`` for a fully sampled disk of
radius 0.5) and the weighted adjoint NUFFT of a point object of unit amplitude peaks at ``sum(w)``.

:func:`radial_dcf` gives radial spokes their weights in closed form, ~50 times faster than Pipe-Menon's
kernel matrix: the choice where every frame is a new pattern (golden angle). Each sample stands for the
area it covers, ``|k|`` times its spoke's share of the angles, up to the Pipe-Menon weight of a spoke with
no other spoke within the kernel (:func:`isolated_spoke_dcf`). The cap matters: in an undersampled frame
the spokes part further than the kernel over most of k-space, where Pipe-Menon (and so the chain's
phase correlation, whose samples all have magnitude 1) weighs each sample by the kernel and not by the
gap. Without it the outer samples outweigh the inner ones 15 to 1 and a PC image is mostly streaks.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree
from scipy.special import i0

__all__ = ["DCF_METHODS", "isolated_spoke_dcf", "kaiser_bessel_kernel", "pipe_menon_dcf", "radial_dcf"]

DCF_METHODS = ("auto", "pipe_menon", "radial")  # the density_compensation stage's choices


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


def radial_dcf(
    angles_rad: np.ndarray, centers: np.ndarray, n_samples: int, cap: np.ndarray | None = None
) -> np.ndarray:
    """Analytic density weights of straight radial spokes: the k-space area each sample stands for.

    Sample ``s`` of spoke ``j`` sits at the signed radius ``r = (s - centers[j]) / n_samples`` along
    ``angles_rad[j]``; it stands for the annular sector between ``r -+ 1 / (2 n_samples)`` over the spoke's
    share of the angles, the half gaps to its neighbours (a spoke is a line through k = 0, so angles count
    modulo pi; per-spoke Voronoi in angle; spokes on one line split its share). The sector area is
    ``share * integral |k| dk`` over the sample's radial cell, which is ``|r| share / n_samples`` away from
    the centre and a small positive area at k = 0, so evenly spread full spokes sum to the disk area
    ``pi / 4``.

    Parameters
    ----------
    angles_rad : (P,) float
        Spoke directions.
    centers : (P,) float
        Sample index of k = 0 of each spoke (fractional allowed).
    n_samples : int
        Samples per spoke; the step along it is ``1 / n_samples`` cycles/pixel.
    cap : (n_samples,) or (P, n_samples) float, optional
        Upper bound of each weight (:func:`isolated_spoke_dcf`: where the spokes part further than a
        density kernel, a sample stands for the kernel's area, not the gap's).

    Returns
    -------
    (P, n_samples) float32 weights in cycles/pixel squared.
    """
    angles = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1)
    if angles.shape != centers.shape or angles.size < 1:
        raise ValueError(f"need one centre per spoke, got angles {angles.shape} and centres {centers.shape}")
    if n_samples < 2:
        raise ValueError(f"n_samples must be >= 2, got {n_samples}")
    theta = np.mod(angles, np.pi)
    order = np.argsort(theta, kind="stable")
    sorted_theta = theta[order]
    gaps = np.diff(np.concatenate([sorted_theta, sorted_theta[:1] + np.pi]))  # gap to the next spoke
    share = np.empty_like(theta)
    share[order] = 0.5 * (gaps + np.roll(gaps, 1)) if angles.size > 1 else np.pi
    # Spokes on one line (a direction and its reverse, or a repeat) split that line's share evenly.
    lines, which = np.unique(np.round(theta, 9) % np.round(np.pi, 9), return_inverse=True)
    if lines.size < theta.size:
        share = (np.bincount(which, share) / np.bincount(which))[which]
    dk = 1.0 / n_samples
    r = (np.arange(n_samples, dtype=np.float64)[None, :] - centers[:, None]) * dk
    lo, hi = r - dk / 2, r + dk / 2
    ring = 0.5 * (hi * np.abs(hi) - lo * np.abs(lo))  # integral of |k| over the sample's cell
    w = share[:, None] * ring
    if cap is not None:
        w = np.minimum(w, cap)
    return w.astype(np.float32)


def isolated_spoke_dcf(
    n_samples: int,
    shape: tuple[int, int],
    angle_rad: float = 0.0,
    n_iter: int = 30,
    kernel_width_px: float = 4.0,
    beta: float = 8.0,
) -> np.ndarray:
    """Pipe-Menon weights ``(n_samples,)`` float32 of one spoke with no other spoke within the kernel.

    What Pipe-Menon gives a sample of a radial frame far enough from k = 0 that its neighbours on other
    spokes are outside the kernel: the kernel's area over the sum of the kernel at its neighbours on its
    own spoke (the ends of the spoke, with fewer neighbours, weigh more). It depends on the step along the
    spoke in grid cells (``angle_rad`` matters for a non-square matrix only), not on where k = 0 sits.
    """
    r = (np.arange(n_samples, dtype=np.float64) - n_samples / 2) / n_samples
    k = r[:, None] * np.array([np.cos(angle_rad), np.sin(angle_rad)])[None, :]
    return pipe_menon_dcf(k, shape, n_iter=n_iter, kernel_width_px=kernel_width_px, beta=beta)
