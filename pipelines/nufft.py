"""finufft operators on radial k-space: one-off functions and a reusable adjoint plan.

k is in cycles per recon pixel (protocol.trajectory), images are ``(ny, nx) = (phase, read)`` with pixel
``(iy, ix)`` at ``r = (ix - nx // 2, iy - ny // 2)`` pixels from the FOV centre (finufft's default mode
order). The forward model is ``s(k) = sum_r rho(r) exp(-2 pi i k . r)``, so the forward operator is
finufft type 2 with ``isign=-1`` and the adjoint (gridding) is type 1 with ``isign=+1``. Points may reach
``|k| = MAX_TRAJ_K = 1`` cycle/pixel (a measured trajectory a little past the grid edge); finufft treats k
periodically, so weight such samples zero where they must not alias (the density compensation does).
"""

from __future__ import annotations

from collections import OrderedDict

import finufft
import numpy as np

from smarttrack.forward.planner import FFTW_PLANNER, Plan
from smarttrack.protocol.limits import MAX_TRAJ_K
from smarttrack.protocol.trajectory import to_finufft_points

__all__ = ["FFTW_PLANNING", "AdjointPlan", "NufftPoints", "PlanPool", "nufft_adjoint", "nufft_forward"]

# FFTW planner flags (fftw3.h) for finufft's ``fftw`` option. MEASURE times candidate FFT algorithms once
# per size in a process (~0.6 s, then FFTW's wisdom makes later plans of that size instant) and halves the
# 240^2 batched FFT against finufft's default ESTIMATE on the development machine (README, Numbers).
FFTW_PLANNING = {"estimate": 64, "measure": 0, "patient": 32}


def _check_traj(traj: np.ndarray) -> np.ndarray:
    traj = np.asarray(traj)
    if traj.ndim < 2 or traj.shape[-1] != 2:
        raise ValueError(f"traj must be (..., 2) (k_read, k_phase) cycles/pixel, got shape {traj.shape}")
    if not np.all(np.isfinite(traj)):
        raise ValueError("traj contains non-finite k-space coordinates")
    if np.abs(traj).max(initial=0.0) > MAX_TRAJ_K + 1e-6:
        raise ValueError(
            f"traj exceeds the range [-{MAX_TRAJ_K:g}, {MAX_TRAJ_K:g}] cycles/pixel (max |k| {np.abs(traj).max()})"
        )
    return traj


def _check_shape(shape: tuple[int, int]) -> tuple[int, int]:
    if len(shape) != 2 or min(shape) < 2:
        raise ValueError(f"image shape must be (ny, nx) with both >= 2, got {shape}")
    return int(shape[0]), int(shape[1])


def nufft_forward(traj: np.ndarray, image: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Sample the spectrum of images at non-uniform k (finufft type 2, one-off).

    Parameters
    ----------
    traj : (..., 2) float
        k-space points (k_read, k_phase) in cycles/pixel.
    image : (ny, nx) or (n_trans, ny, nx) complex
        Images on the recon grid.
    eps : float
        Requested relative precision.

    Returns
    -------
    (traj.shape[:-1]) or (n_trans, *traj.shape[:-1]) complex, same precision as ``image``.
    """
    traj = _check_traj(traj)
    image = np.asarray(image)
    single = image.dtype == np.complex64
    x_phase, x_read = to_finufft_points(traj, np.float32 if single else np.float64)
    with FFTW_PLANNER:  # a one-off transform makes and frees a plan
        out = finufft.nufft2d2(x_phase, x_read, np.ascontiguousarray(image), eps=eps, isign=-1)
    return out.reshape(image.shape[:-2] + traj.shape[:-1])


def nufft_adjoint(traj: np.ndarray, data: np.ndarray, shape: tuple[int, int], eps: float = 1e-6) -> np.ndarray:
    """Grid non-uniform samples onto the recon grid (finufft type 1, one-off; no density weighting).

    Parameters
    ----------
    traj : (..., 2) float
        k-space points (k_read, k_phase) in cycles/pixel.
    data : (*traj.shape[:-1]) or (n_trans, *traj.shape[:-1]) complex
        Samples (already density-weighted if a reconstruction is wanted).
    shape : (ny, nx)
        Output image size.

    Returns
    -------
    (ny, nx) or (n_trans, ny, nx) complex, same precision as ``data``.
    """
    traj = _check_traj(traj)
    shape = _check_shape(shape)
    data = np.asarray(data)
    n_pts = int(np.prod(traj.shape[:-1]))
    if data.size % n_pts or data.shape[data.ndim - (traj.ndim - 1) :] != traj.shape[:-1]:
        raise ValueError(f"data shape {data.shape} does not end in the trajectory shape {traj.shape[:-1]}")
    single = data.dtype == np.complex64
    x_phase, x_read = to_finufft_points(traj, np.float32 if single else np.float64)
    batch = data.shape[: data.ndim - (traj.ndim - 1)]
    flat = np.ascontiguousarray(data.reshape((-1, n_pts)) if batch else data.reshape(n_pts))
    with FFTW_PLANNER:  # a one-off transform makes and frees a plan
        img = finufft.nufft2d1(x_phase, x_read, flat, shape, eps=eps, isign=+1)
    return img.reshape(batch + shape)


class NufftPoints:
    """k-space points converted once to finufft's float32 radians, to set on an :class:`AdjointPlan`.

    ``traj``: (..., 2) (k_read, k_phase) cycles/pixel. finufft keeps pointers to the arrays while they are
    a plan's points, so the object holds them for as long as any plan may use it.
    """

    __slots__ = ("x_phase", "x_read", "shape", "n_points")

    def __init__(self, traj: np.ndarray):
        traj = _check_traj(traj)
        self.shape = tuple(traj.shape[:-1])
        self.n_points = int(np.prod(self.shape))
        self.x_phase, self.x_read = to_finufft_points(traj, np.float32)


class AdjointPlan:
    """A finufft type-1 plan, reused for every frame; its points change only when a frame's pattern does.

    The plan (and FFTW's planning) is made once; :meth:`set_points` calls finufft's ``setpts`` when the
    points differ from the current ones (~0.05 ms for 12 x 192 points against ~2.2 ms for the
    10-transform ``execute``; :class:`PlanPool` keeps one plan per repeating pattern). Each call executes
    ``n_trans`` transforms at once, so all echoes x coils of one frame go through one ``execute``.

    Parameters
    ----------
    traj : (..., 2) float or NufftPoints or None
        Initial k-space points (k_read, k_phase) in cycles/pixel; None: set them with :meth:`set_points`
        before the first call.
    shape : (ny, nx)
        Output image size.
    n_trans : int
        Transforms per call.
    eps : float
        Requested relative precision (float32: about 1e-6 is the floor).
    nthreads : int
        finufft threads; 0 lets finufft decide.
    upsampfac : float
        finufft grid upsampling, 2.0 or 1.25 (smaller FFT, wider kernel).
    fftw : str
        FFTW planning, a key of ``FFTW_PLANNING`` (``"measure"``: slower first plan, faster transforms).
    maxbatchsize : int
        Transforms finufft spreads and FFTs together; 0 lets finufft decide (one per thread).
    """

    def __init__(
        self,
        traj: np.ndarray | NufftPoints | None,
        shape: tuple[int, int],
        n_trans: int,
        eps: float = 1e-3,
        nthreads: int = 1,
        upsampfac: float = 2.0,
        fftw: str = "measure",
        maxbatchsize: int = 0,
    ):
        self.shape = _check_shape(shape)
        if n_trans < 1:
            raise ValueError(f"n_trans must be >= 1, got {n_trans}")
        if not 1e-7 <= eps < 1:
            raise ValueError(f"eps must be in [1e-7, 1) for float32 transforms, got {eps}")
        if fftw not in FFTW_PLANNING:
            raise ValueError(f"fftw must be one of {sorted(FFTW_PLANNING)}, got {fftw!r}")
        if maxbatchsize < 0:
            raise ValueError(f"maxbatchsize must be >= 0, got {maxbatchsize}")
        self.n_trans = int(n_trans)
        opts = {
            "nthreads": int(nthreads),
            "upsampfac": float(upsampfac),
            "fftw": FFTW_PLANNING[fftw],
            "maxbatchsize": int(maxbatchsize),
        }
        self._plan = Plan(1, self.shape, n_trans=self.n_trans, eps=eps, isign=+1, dtype="complex64", **opts)
        self._points: NufftPoints | None = None
        self.setpts_calls = 0
        self._out = np.empty((self.n_trans, *self.shape), dtype=np.complex64)
        if traj is not None:
            self.set_points(traj if isinstance(traj, NufftPoints) else NufftPoints(traj))

    @property
    def points(self) -> NufftPoints | None:
        return self._points

    @property
    def n_points(self) -> int:
        return 0 if self._points is None else self._points.n_points

    @property
    def points_shape(self) -> tuple[int, ...]:
        return () if self._points is None else self._points.shape

    def set_points(self, points: NufftPoints) -> None:
        """Make ``points`` the plan's points (``setpts`` only if they are not the current object)."""
        if points is self._points:
            return
        self._plan.setpts(points.x_phase, points.x_read)
        self._points = points  # finufft holds pointers into these arrays: keep them alive
        self.setpts_calls += 1

    def __call__(self, data: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Grid ``data: (n_trans, *points_shape)`` complex64 to ``(n_trans, ny, nx)`` complex64.

        Without ``out`` the result is written to a buffer owned by the plan and overwritten next call.
        """
        if self._points is None:
            raise ValueError("AdjointPlan has no points: call set_points first")
        if data.dtype != np.complex64:
            raise ValueError(f"AdjointPlan takes complex64 data, got {data.dtype}")
        if data.size != self.n_trans * self.n_points:
            raise ValueError(
                f"data shape {data.shape} does not hold n_trans={self.n_trans} x {self.points_shape} samples"
            )
        flat = np.ascontiguousarray(data).reshape(self.n_trans, self.n_points)
        target = self._out if out is None else out
        self._plan.execute(flat, out=target)
        return target


class PlanPool:
    """Up to ``size`` :class:`AdjointPlan` s of one batch size, each left pointing at its last points.

    :meth:`plan_for` returns the plan that already has the given points (no ``setpts``), else re-points
    the least recently used one (or makes a new plan while fewer than ``size`` exist). With ``size`` at
    least the number of repeating patterns, each has its own plan: measured on the 16 bit-reversed
    patterns, 0.05 ms (p50) and 0.3 ms (p99) less per frame than re-pointing one plan every frame. A
    stream of new patterns (golden angle) needs ``size = 1``: a plan costs ~0.3 ms and ~1 MB to make,
    ``setpts`` 0.05 ms. The first plan is made at once (FFTW's planning then, not on the first frame).
    """

    def __init__(self, shape: tuple[int, int], n_trans: int, size: int, **options):
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.shape, self.n_trans, self.size = shape, n_trans, size
        self._options = options
        self._plans = [AdjointPlan(None, shape, n_trans, **options)]
        self._by_points: OrderedDict[int, AdjointPlan] = OrderedDict()  # id(points) -> plan, least recent first

    def __len__(self) -> int:
        return len(self._plans)

    @property
    def setpts_calls(self) -> int:
        return sum(p.setpts_calls for p in self._plans)

    def plan_for(self, points: NufftPoints) -> AdjointPlan:
        """A plan whose points are ``points``."""
        key = id(points)
        plan = self._by_points.get(key)
        if plan is not None and plan.points is points:
            self._by_points.move_to_end(key)
            return plan
        idle = [p for p in self._plans if p.points is None]
        if idle:
            plan = idle[0]
        elif len(self._plans) < self.size:
            plan = AdjointPlan(None, self.shape, self.n_trans, **self._options)
            self._plans.append(plan)
        else:
            _, plan = self._by_points.popitem(last=False)
        for k, p in list(self._by_points.items()):  # a stale entry (the plan was re-pointed)
            if p is plan:
                del self._by_points[k]
        plan.set_points(points)
        self._by_points[key] = plan
        return plan
