"""Candidate device positions in a PC image: local maxima above the noise, and sub-pixel refinement.

Zijlstra et al. 2019, Appendix A: candidates are local maxima in a 7 x 7 region; the authors' code keeps
those above one standard deviation of the image and the 50 strongest. The Discussion names sub-pixel PC
matching as the way past the 1-pixel limit; :func:`refine_peak` fits each axis through the peak and its
two neighbours (:func:`peak_offset`, also used by :mod:`~smarttrack.pipelines.refinement`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

__all__ = ["Candidates", "find_candidates", "peak_offset", "refine_peak"]

# Above this fraction of pixels over the threshold, one maximum filter of the image is cheaper than
# testing each pixel's neighbourhood (measured: ~100 pixels test in 0.05 ms, the filter takes 0.6 ms).
_DENSE_FRACTION = 0.05


@dataclass(frozen=True)
class Candidates:
    """Candidate peaks, strongest first.

    ``rows``, ``cols``: (K,) float64 pixel indices (sub-pixel once refined) in the (ny, nx) image;
    ``values``: (K,) float32 PC values at the integer peak.
    """

    rows: np.ndarray
    cols: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return int(self.values.shape[0])

    @property
    def rc(self) -> np.ndarray:
        """(K, 2) float64 (row, col)."""
        return np.stack([self.rows, self.cols], axis=-1)


def find_candidates(
    image: np.ndarray, n_max: int = 50, neighbourhood_px: int = 7, threshold_std: float = 1.0
) -> Candidates:
    """Local maxima of a PC image in a square neighbourhood, above ``threshold_std`` image std.

    Parameters
    ----------
    image : (ny, nx) float
        PC magnitude (product over echoes).
    n_max : int
        Keep at most this many, strongest first.
    neighbourhood_px : int
        Side of the square (odd) in which a candidate must be the maximum.
    threshold_std : float
        Minimum value in units of the image's standard deviation (the noise floor).

    Returns
    -------
    Candidates with integer-valued rows / cols.
    """
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"image must be (ny, nx), got shape {image.shape}")
    if neighbourhood_px < 1 or neighbourhood_px % 2 == 0:
        raise ValueError(f"neighbourhood_px must be a positive odd number, got {neighbourhood_px}")
    if n_max < 1:
        raise ValueError(f"n_max must be >= 1, got {n_max}")
    if not np.all(np.isfinite(image)):
        raise ValueError("PC image contains non-finite values")
    above = image > max(threshold_std * float(image.std()), 0.0)
    n_above = int(np.count_nonzero(above))
    h = neighbourhood_px // 2
    if n_above > _DENSE_FRACTION * image.size:
        local_max = ndimage.maximum_filter(image, size=neighbourhood_px, mode="nearest")
        rows, cols = np.nonzero(above & (image == local_max))
    else:
        # A PC product is peaky (~100 of 37k pixels above 1 std): test only those against their
        # neighbourhood instead of filtering the whole image. Clipped indices = the filter's "nearest" mode
        # (a padded copy of the image cost more than the test itself).
        ny, nx = image.shape
        flat = np.flatnonzero(above)
        rows, cols = np.divmod(flat, nx)
        offsets = np.arange(-h, h + 1)
        near_rows = np.clip(rows[:, None] + offsets, 0, ny - 1)  # (n, w)
        near_cols = np.clip(cols[:, None] + offsets, 0, nx - 1)
        is_max = image.ravel()[flat] >= image[near_rows[:, :, None], near_cols[:, None, :]].max(axis=(1, 2))
        rows, cols = rows[is_max], cols[is_max]
    values = image[rows, cols]
    order = np.argsort(values, kind="stable")[::-1][:n_max]
    return Candidates(rows.astype(np.float64)[order], cols.astype(np.float64)[order], values[order].astype(np.float32))


def peak_offset(left: np.ndarray, mid: np.ndarray, right: np.ndarray, method: str = "gaussian") -> np.ndarray:
    """Sub-pixel offset of a peak from three equally spaced samples, clipped to half a pixel.

    ``method``: ``"gaussian"`` (vertex of the parabola through the log values: exact for a Gaussian peak)
    or ``"parabola"`` (through the values). A triple that is not a maximum (no downward curvature) gives 0.

    Parameters
    ----------
    left, mid, right : (K,) float
        Values at offsets -1, 0, +1 pixel (cast to float64).
    method : str
        ``"gaussian"`` or ``"parabola"``.

    Returns
    -------
    (K,) float64 offsets in [-0.5, 0.5] pixel.
    """
    left, mid, right = (np.asarray(v, dtype=np.float64) for v in (left, mid, right))
    if method == "gaussian":
        tiny = np.finfo(np.float64).tiny
        left, mid, right = (np.log(np.maximum(v, tiny)) for v in (left, mid, right))
    elif method != "parabola":
        raise ValueError(f"method must be 'gaussian' or 'parabola', got {method!r}")
    denom = left - 2.0 * mid + right
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(denom < 0, 0.5 * (left - right) / denom, 0.0)
    return np.clip(off, -0.5, 0.5)


def refine_peak(image: np.ndarray, candidates: Candidates, method: str = "gaussian") -> Candidates:
    """Sub-pixel peak positions from a 3-point fit along each axis through every candidate.

    ``method``: ``"gaussian"`` (parabola through the log values: exact for a Gaussian peak) or
    ``"parabola"``. Candidates on the image border keep their integer position along that axis.
    """
    if method not in ("gaussian", "parabola"):
        raise ValueError(f"method must be 'gaussian' or 'parabola', got {method!r}")
    image = np.asarray(image)  # only the stencil pixels are cast to float64 below, not the whole image
    if len(candidates) == 0:
        return candidates
    r = candidates.rows.round().astype(np.int64)
    c = candidates.cols.round().astype(np.int64)
    ny, nx = image.shape
    inner_r = (r > 0) & (r < ny - 1)
    inner_c = (c > 0) & (c < nx - 1)
    rp, rm = np.clip(r + 1, 0, ny - 1), np.clip(r - 1, 0, ny - 1)
    cp, cm = np.clip(c + 1, 0, nx - 1), np.clip(c - 1, 0, nx - 1)

    def at(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return image[rows, cols].astype(np.float64)

    mid = at(r, c)
    dr = np.where(inner_r, peak_offset(at(rm, c), mid, at(rp, c), method), 0.0)
    dc = np.where(inner_c, peak_offset(at(r, cm), mid, at(r, cp), method), 0.0)
    return Candidates(r + dr, c + dc, candidates.values)
