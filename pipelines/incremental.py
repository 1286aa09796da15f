"""Gridding as lines arrive: each readout is phase-correlated, weighted and spread when it comes, so that a
frame's last line leaves only its own spreading, one batched FFT, the deapodization and the crop.

finufft's type 1 (the adjoint NUFFT the whole-frame path calls) is three steps: spread every weighted sample
onto an oversampled grid with its kernel, FFT the grid, divide the central modes by the kernel's Fourier
transform. The spreading is linear and each sample touches only ``ns x ns`` grid cells, so it can be done one
line at a time into a grid that accumulates the frame. :class:`FineGrid` reproduces finufft's own steps: its
grid size and kernel are finufft's (the kernel weights come from finufft's ``spreadinterponly`` mode, the
deapodization from the ratio of a type-1 transform to the spread grid's FFT), so the images agree with
:class:`~smarttrack.pipelines.nufft.AdjointPlan` within float32 rounding.

Spreading a line uses a precomputed sparse interpolation matrix per profile (scipy.sparse, CSR over the grid
cells the profile touches): measured against ``spreadinterponly`` per line in pipelines/README.md.

What a line needs is known before its frame is complete only when the frame's sampling pattern is: the
:class:`PatternPredictor` maps a line's profile number to a pattern it has seen (the header table's patterns
at configure, and every pattern a processed frame had since). A frame whose pattern could not be predicted,
or turned out other than predicted once it completed (foreign numbering, missing profiles, a motion hint
that changed while it was filling), is reconstructed by the whole-frame path, and the frame says which path
served it (``outputs["recon_path"]``).
"""

from __future__ import annotations

import ctypes
import logging
import threading
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import finufft
import numpy as np
import scipy.fft
import scipy.sparse

from smarttrack.forward.planner import FFTW_PLANNER, Plan
from smarttrack.protocol.messages import AcqFlag, ReadoutLine

from .correlation import coil_combine_sos
from .nufft import FFTW_PLANNING

if TYPE_CHECKING:
    from .frame import Frame
    from .patterns import Pattern

__all__ = [
    "INCREMENTAL",
    "MAX_OPEN_FRAMES",
    "FineGrid",
    "IncrementalGridder",
    "LineReadouts",
    "LineState",
    "PatternPredictor",
    "SpreadOperator",
    "line_key",
]

log = logging.getLogger(__name__)

INCREMENTAL = "incremental"  # outputs["recon_path"] of a frame gridded line by line
WHOLE_FRAME = "whole_frame"
MAX_OPEN_FRAMES = 8  # frames whose lines are being gridded at once; older ones are given up (counted)
MAX_SPARE_GRIDS = 2  # zeroed grids kept for the next frames (4.6 MB each at the paper protocol)
# Spreading operators kept for the whole process (every pipeline of it), so that a protocol configured again
# (a new measurement, a changed header, another scanner running it) builds none: ~56 kB an operator, 192 (10.7
# MB) a paper-protocol plane.
OPERATOR_CACHE_BYTES = 64 * 1024 * 1024


def line_key(line: ReadoutLine) -> tuple[int, int]:
    """``(plane, repetition)``: the frame a line belongs to (as :class:`~smarttrack.pipelines.frame.Frame`)."""
    return (int(line.idx.slice), int(line.idx.repetition))


@dataclass
class LineState:
    """One readout line on its way through the stages' ``on_line``: what each stage leaves for the next.

    Attributes
    ----------
    line : ReadoutLine
        The line as received (never modified).
    key : (plane, repetition)
        Its frame.
    profile, echo : int
        ``kspace_encode_step_1`` and ``contrast``.
    data : (n_coils, n) complex64
        The working readout: forward order once ``readout_reversal`` ran, without oversampling once
        ``readout_oversampling`` ran.
    pattern : Pattern or None
        The frame's predicted sampling pattern (``density_compensation``); None: not predicted.
    slot : int
        The line's profile within the pattern (its acquisition-order index in the frame).
    profiles : (P,) int64 or None
        The frame's predicted profile numbers in acquisition order.
    anatomical_weights : (n,) float32 or None
        Weights of this line in the anatomical image's transform when it rides in the PC's batch.
    skip : str
        Why the line's frame goes to the whole-frame path (empty while it does not).
    previous : dict
        What earlier frames left (the Pipeline's ``frame.previous`` as it stands when the line arrives: for the
        first line of a frame, what its ``process`` will see, unless an older frame is processed in between).
    """

    line: ReadoutLine
    key: tuple[int, int]
    profile: int
    echo: int
    data: np.ndarray
    pattern: Pattern | None = None
    slot: int = -1
    profiles: np.ndarray | None = None
    anatomical_weights: np.ndarray | None = None
    skip: str = ""
    previous: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, line: ReadoutLine, previous: dict[str, Any] | None = None) -> LineState:
        idx = line.idx
        state = cls(line, line_key(line), int(idx.kspace_encode_step_1), int(idx.contrast), line.data)
        if previous is not None:
            state.previous = previous
        return state

    @property
    def reversed(self) -> bool:
        return self.line.has(AcqFlag.IS_REVERSE)


@dataclass
class _HeldFrame:
    """One frame's readouts as its lines arrived: profile slots in arrival order."""

    kspace: np.ndarray  # (n_echoes, n_coils, P, n) complex64, zeros where no line came
    have: np.ndarray  # (n_echoes, P) bool
    slots: dict[int, int] = field(default_factory=dict)  # profile number -> slot
    broken: bool = False  # a line that did not fit: the frame is cropped whole

    def order(self, frame: Frame) -> np.ndarray | None:
        """(P,) the held slot of each of the frame's profiles, in its order, when the held lines are exactly
        the frame's (None: they are not)."""
        profiles = frame.profiles.tolist()
        if self.broken or len(self.slots) != len(profiles):
            return None
        order = [self.slots.get(p, -1) for p in profiles]
        if -1 in order or not np.array_equal(self.have[:, order], frame.received):
            return None
        return np.array(order)


class LineReadouts:
    """Each open frame's working readouts as its lines arrived (``LineState.data`` at one point of the chain),
    and the frame's working k-space made of them once it completes.

    A stage that transforms each line as it comes (``readout_oversampling``) keeps its results here, so that
    at the frame's end it hands on the same k-space without transforming the frame again: one reordering of
    the profiles into the frame's acquisition order. The k-space is the frame's only if the lines held are
    exactly the lines it holds (the first copy of each; :meth:`take`); otherwise the stage transforms the
    frame whole (``counters["frames_whole"]``).

    Parameters
    ----------
    shape : (n_echoes, n_coils, profiles_per_frame, n_samples)
        A frame's working k-space at most.
    """

    def __init__(self, shape: tuple[int, int, int, int], frames_kept: int = MAX_OPEN_FRAMES):
        self.shape = shape
        self._frames: OrderedDict[tuple[int, int], _HeldFrame] = OrderedDict()
        self._frames_kept = frames_kept
        self.counters: Counter[str] = Counter()

    def add(self, state: LineState) -> None:
        """Copy ``state.data`` (n_coils, n) into its frame's slot of the line's profile."""
        held = self._frames.get(state.key)
        if held is None:
            n_e, _, n_p, _ = self.shape
            held = self._frames[state.key] = _HeldFrame(np.zeros(self.shape, np.complex64), np.zeros((n_e, n_p), bool))
            while len(self._frames) > self._frames_kept:  # frames that never completed
                self._frames.popitem(last=False)
        slot = held.slots.get(state.profile)
        if slot is None:
            slot = held.slots[state.profile] = len(held.slots)
        if slot >= self.shape[2] or not 0 <= state.echo < self.shape[0] or state.data.shape != self.shape[1::2]:
            held.broken = True
            return
        held.kspace[state.echo, :, slot] = state.data
        held.have[state.echo, slot] = True

    def take(self, frame: Frame) -> np.ndarray | None:
        """``(n_echoes, n_coils, P, n_samples)`` complex64 of ``frame`` from its held lines, zeros where it has
        none (None: its lines were not all held, or others were); forgets the frame."""
        held = self._frames.pop((frame.plane, frame.frame), None)
        order = None if held is None else held.order(frame)
        if held is None or order is None:
            self.counters["frames_whole"] += 1
            return None
        self.counters["frames_from_lines"] += 1
        return held.kspace[:, :, order]


# -- FFTW, as finufft carries it -------------------------------------------------------------------------------
#
# The frame's end is one batched FFT of the fine grid: measured, scipy's pocketfft takes about twice what
# finufft's whole type 1 (spreading included) takes with FFTW (pipelines/README.md). finufft's library exports
# the single-precision FFTW it is linked with, so the grid is transformed by that FFTW, planned like finufft's
# own FFT (2D, in place, MEASURE, two transforms a plan: the same problem as finufft's, so FFTW's wisdom from
# finufft's plans serves it). Without those symbols, scipy.fft does it.

_FFTW_BACKWARD = 1  # FFTW's sign +1: finufft's type 1 with isign = +1
_FFTW_MEASURE = 0
_FFTW_ALIGN = 64  # bytes; grids are allocated at this alignment, so a plan made on one serves every other


def _load_fftw() -> ctypes.CDLL | None:
    try:
        lib = ctypes.CDLL(str(Path(finufft.__file__).parent / "libfinufft.so"))
        lib.fftwf_plan_many_dft.restype = ctypes.c_void_p
        lib.fftwf_plan_many_dft.argtypes = [
            ctypes.c_int, ctypes.POINTER(ctypes.c_int), ctypes.c_int,
            ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_int,
            ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int, ctypes.c_int,
            ctypes.c_int, ctypes.c_uint,
        ]  # fmt: skip
        lib.fftwf_execute_dft.restype = None
        lib.fftwf_execute_dft.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        lib.fftwf_destroy_plan.restype = None
        lib.fftwf_destroy_plan.argtypes = [ctypes.c_void_p]
        # finufft plans in whichever thread configures a pipeline; so may this module: one planner lock.
        lib.fftwf_make_planner_thread_safe()
        return lib
    except (OSError, AttributeError) as exc:
        log.info("finufft's FFTW is not reachable (%s): the grid's FFT uses scipy.fft", exc)
        return None


_FFTW = _load_fftw()


def aligned_zeros(n_rows: int, n_cells: int) -> np.ndarray:
    """A zeroed ``(n_rows, n_cells)`` complex64 array whose data starts on a 64-byte boundary."""
    raw = np.zeros(n_rows * n_cells * 8 + _FFTW_ALIGN, np.uint8)
    offset = (-raw.ctypes.data) % _FFTW_ALIGN
    return raw[offset : offset + n_rows * n_cells * 8].view(np.complex64).reshape(n_rows, n_cells)


class _FftwGrid:
    """In-place batched 2D FFTs (sign +1, unnormalised) of ``(n_rows, nf_y * nf_x)`` aligned grids."""

    def __init__(self, lib: ctypes.CDLL, nf: tuple[int, int]):
        self._lib = lib
        self._n_cells = nf[0] * nf[1]
        dims = (ctypes.c_int * 2)(*nf)
        self._plans: dict[int, int] = {}
        with FFTW_PLANNER:
            for howmany in (2, 1):
                scratch = aligned_zeros(howmany, self._n_cells)
                ptr = scratch.ctypes.data
                plan = lib.fftwf_plan_many_dft(
                    2, dims, howmany, ptr, None, 1, self._n_cells, ptr, None, 1, self._n_cells,
                    _FFTW_BACKWARD, _FFTW_MEASURE,
                )  # fmt: skip
                if not plan:
                    raise RuntimeError(f"FFTW could not plan a {nf} transform")
                self._plans[howmany] = plan

    def __del__(self) -> None:
        plans, self._plans = self._plans, {}
        with FFTW_PLANNER:  # freeing a plan is the planner's work too
            for plan in plans.values():
                self._lib.fftwf_destroy_plan(plan)

    def __call__(self, grid: np.ndarray) -> None:
        """Transform ``grid`` in place (its rows two by two, then the odd one)."""
        base = grid.ctypes.data
        if grid.dtype != np.complex64 or not grid.flags.c_contiguous or base % _FFTW_ALIGN:
            raise ValueError("the FFTW grid transform needs a C-contiguous, 64-byte aligned complex64 grid")
        step = self._n_cells * 8
        n_rows = grid.shape[0]
        for r in range(0, n_rows - 1, 2):
            self._lib.fftwf_execute_dft(self._plans[2], base + r * step, base + r * step)
        if n_rows % 2:
            ptr = base + (n_rows - 1) * step
            self._lib.fftwf_execute_dft(self._plans[1], ptr, ptr)


# -- the oversampled grid ----------------------------------------------------------------------------------


def _smooth_even_sizes(n: int, count: int) -> list[int]:
    """The ``count`` smallest even integers >= n with no prime factor above 5 (FFT-friendly sizes)."""
    out: list[int] = []
    m = n + (n % 2)
    while len(out) < count:
        r = m
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        if r == 1:
            out.append(m)
        m += 2
    return out


def _padded(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nonzero entries of each row of ``w (n, nf)``: cell indices and weights, ``(n, k)`` each, zero-padded."""
    rows, cols = np.nonzero(w)
    counts = np.bincount(rows, minlength=w.shape[0])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(rows.size) - starts[rows]
    k = max(int(counts.max(initial=0)), 1)
    cells = np.zeros((w.shape[0], k), np.int64)
    weights = np.zeros((w.shape[0], k), np.float32)
    cells[rows, pos] = cols
    weights[rows, pos] = w[rows, cols]
    return cells, weights


class _Spreader1D:
    """finufft's 1D kernel weights on a grid of ``nf`` cells, for ``n`` points at a time (``spreadinterponly``)."""

    def __init__(self, nf: int, n: int, eps: float, upsampfac: float):
        self.n = n
        self._plan = Plan(
            1, (nf,), n_trans=n, eps=eps, isign=+1, dtype="complex64", upsampfac=upsampfac, spreadinterponly=1
        )
        self._eye = np.eye(n, dtype=np.complex64)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(n, nf) float32 weights of points ``x (n,)`` in radians."""
        x = np.ascontiguousarray(x, dtype=np.float32)
        self._plan.setpts(x)
        return np.ascontiguousarray(self._plan.execute(self._eye).real, dtype=np.float32)


@dataclass(frozen=True)
class SpreadOperator:
    """Spreading of one profile's samples: ``grid[:, cells] += (matrix @ samples.T).T``.

    ``cells``: (n_cells,) int64 flat indices of the grid cells the profile touches, ascending; ``matrix``:
    CSR (n_cells, n_samples) float32 kernel weights.
    """

    cells: np.ndarray
    matrix: scipy.sparse.csr_matrix

    def spread(self, grid: np.ndarray, rows: slice, samples: np.ndarray) -> None:
        """Add ``samples: (n_rows, n_samples)`` complex64 into ``grid[rows]`` of a ``(n, nf_y * nf_x)`` grid."""
        grid[rows, self.cells] += self.values(samples)

    def values(self, samples: np.ndarray) -> np.ndarray:
        """``(n_rows, n_cells)`` complex64: what ``samples: (n_rows, n_samples)`` add to the profile's cells."""
        return (self.matrix @ samples.T).T

    @property
    def nbytes(self) -> int:
        m = self.matrix
        return int(self.cells.nbytes + m.data.nbytes + m.indices.nbytes + m.indptr.nbytes)


class OperatorCache:
    """Spreading operators by grid and points, shared by the process's pipelines: least recently used out
    beyond ``max_bytes``. Operators are immutable, so threads share them; two that build the same one at once
    both build it (the second is kept)."""

    def __init__(self, max_bytes: int = OPERATOR_CACHE_BYTES):
        self.max_bytes = max_bytes
        self._ops: OrderedDict[tuple, SpreadOperator] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.counters: Counter[str] = Counter()  # hits, misses, evicted

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get(self, key: tuple) -> SpreadOperator | None:
        with self._lock:
            op = self._ops.get(key)
            if op is None:
                self.counters["misses"] += 1
                return None
            self._ops.move_to_end(key)
            self.counters["hits"] += 1
            return op

    def put(self, key: tuple, op: SpreadOperator) -> None:
        with self._lock:
            old = self._ops.pop(key, None)
            if old is not None:
                self._bytes -= old.nbytes
            self._ops[key] = op
            self._bytes += op.nbytes
            while self._bytes > self.max_bytes and len(self._ops) > 1:
                _, gone = self._ops.popitem(last=False)
                self._bytes -= gone.nbytes
                self.counters["evicted"] += 1


OPERATORS = OperatorCache()


class FineGrid:
    """finufft's oversampled grid, kernel and deapodization for type-1 transforms onto ``shape``.

    Built once per (shape, eps, upsampfac): a few small finufft transforms find the fine grid size finufft
    uses and the per-mode correction it applies, so :meth:`images` of a grid spread with
    :meth:`operator` equals finufft's type 1 of the same samples within float32 rounding.
    """

    def __init__(self, shape: tuple[int, int], eps: float, upsampfac: float):
        self.shape = (int(shape[0]), int(shape[1]))
        self.eps = float(eps)
        self.upsampfac = float(upsampfac)
        ny, nx = self.shape
        self._spreaders: dict[int, tuple[_Spreader1D, _Spreader1D]] = {}
        # The reference transforms only give the correction: FFTW's estimate plans them fastest.
        opts = {"upsampfac": self.upsampfac, "nthreads": 1, "fftw": FFTW_PLANNING["estimate"]}
        rng = np.random.default_rng(0)
        m = 64
        x_phase = rng.uniform(-np.pi, np.pi, m).astype(np.float32)
        x_read = rng.uniform(-np.pi, np.pi, m).astype(np.float32)
        c = (rng.standard_normal(m) + 1j * rng.standard_normal(m)).astype(np.complex64)
        ref = Plan(1, self.shape, n_trans=1, eps=eps, isign=+1, dtype="complex64", **opts)
        zero = np.zeros(1, np.float32)
        ref.setpts(zero, zero)
        ones = ref.execute(np.ones(1, np.complex64)).copy()
        ref.setpts(x_phase, x_read)
        want = ref.execute(c).copy()
        self.nf: tuple[int, int] = (0, 0)
        # finufft's fine grid is the smallest FFT-friendly even size >= upsampfac * n (at least twice the
        # kernel width); which one is checked, not assumed: the correction only fits at finufft's size.
        for nf_y in _smooth_even_sizes(int(np.ceil(self.upsampfac * ny)), 3):
            for nf_x in _smooth_even_sizes(int(np.ceil(self.upsampfac * nx)), 3):
                self._set_size((nf_y, nf_x))
                point = self._spread_2d(zero, zero, np.ones(1, np.complex64))
                correction = ones / self._modes(point)[0]
                got = self._modes(self._spread_2d(x_phase, x_read, c))[0] * correction
                if np.abs(got - want).max() <= 1e-4 * np.abs(want).max():
                    self.nf = (nf_y, nf_x)
                    self.correction = correction.astype(np.complex64)
                    self._correction_magnitude = np.abs(self.correction).astype(np.float32)
                    self._fftw = _FftwGrid(_FFTW, self.nf) if _FFTW is not None else None
                    return
        raise ValueError(f"no fine grid reproduces finufft's type 1 onto {shape} (eps {eps}, upsampfac {upsampfac})")

    def _set_size(self, nf: tuple[int, int]) -> None:
        ny, nx = self.shape
        self._nf = nf
        # The grid is stored times (-1)^(iy + ix) (folded into the spreading weights): its FFT is then shifted
        # by half the fine grid, and finufft's modes -n/2 .. n/2 - 1 are one slice, no gather.
        self._pick_y = slice(nf[0] // 2 - ny // 2, nf[0] // 2 - ny // 2 + ny)
        self._pick_x = slice(nf[1] // 2 - nx // 2, nf[1] // 2 - nx // 2 + nx)
        iy, ix = np.indices(nf)
        self._checker = np.where((iy + ix) % 2 == 0, 1.0, -1.0).astype(np.float32).ravel()

    def _spread_2d(self, x_phase: np.ndarray, x_read: np.ndarray, c: np.ndarray) -> np.ndarray:
        plan = Plan(
            1, self._nf, n_trans=1, eps=self.eps, isign=+1, dtype="complex64", upsampfac=self.upsampfac,
            spreadinterponly=1,
        )  # fmt: skip
        plan.setpts(x_phase, x_read)
        return plan.execute(c).reshape(1, -1) * self._checker

    @property
    def n_cells(self) -> int:
        return self.nf[0] * self.nf[1]

    def _modes(self, grid: np.ndarray) -> np.ndarray:
        """(n_rows, ny, nx) complex64 central modes of ``grid: (n_rows, nf_y * nf_x)`` (finufft's sign +1)."""
        n_rows = grid.shape[0]
        g = grid.reshape(n_rows, *self._nf)
        # Along the read axis first, keeping only the modes that survive the crop: the second FFT is smaller.
        a = scipy.fft.ifft(g, axis=2, norm="forward")[:, :, self._pick_x]
        b = scipy.fft.ifft(a, axis=1, norm="forward", overwrite_x=True)
        return b[:, self._pick_y]

    @property
    def backend(self) -> str:
        """What transforms the grid: ``"fftw"`` (finufft's) or ``"scipy"``."""
        return "fftw" if self._fftw is not None else "scipy"

    def new_grid(self, n_rows: int) -> np.ndarray:
        """A zeroed ``(n_rows, nf_y * nf_x)`` complex64 grid that :meth:`images` transforms in place."""
        return aligned_zeros(n_rows, self.n_cells)

    def images(self, grid: np.ndarray) -> np.ndarray:
        """Batched FFT, crop and deapodization: ``(n_rows, nf_y * nf_x)`` -> ``(n_rows, ny, nx)`` complex64.

        With FFTW the grid is transformed in place (it holds the FFT afterwards); a grid from
        :meth:`new_grid` is aligned for it, any other goes through scipy.fft and is left as it was."""
        fftw = self._fftw
        if fftw is None or grid.ctypes.data % _FFTW_ALIGN or not grid.flags.c_contiguous:
            out = self._modes(grid)
            out *= self.correction
            return out
        fftw(grid)
        spectrum = grid.reshape(grid.shape[0], *self.nf)
        return np.multiply(spectrum[:, self._pick_y, self._pick_x], self.correction)

    def coil_magnitudes(self, grid: np.ndarray, n_coils: int) -> np.ndarray:
        """The root sum of squares of :meth:`images` over each ``n_coils`` consecutive rows: ``(n_rows, nf_y *
        nf_x)`` -> ``(n_rows // n_coils, ny, nx)`` float32, without forming the complex images: the
        deapodization is one factor per pixel, common to the coils, so it scales the sum (the PC's coil
        combination at the frame's end). Transforms ``grid`` in place as :meth:`images` does."""
        n_rows = grid.shape[0]
        if n_rows % n_coils:
            raise ValueError(f"{n_rows} rows are not whole groups of {n_coils} coils")
        groups = (n_rows // n_coils, n_coils, *self.shape)
        fftw = self._fftw
        if fftw is None or grid.ctypes.data % _FFTW_ALIGN or not grid.flags.c_contiguous:
            return coil_combine_sos(self.images(grid).reshape(groups), axis=1)
        fftw(grid)
        spectrum = grid.reshape(n_rows, *self.nf)[:, self._pick_y, self._pick_x]  # the crop, a view
        sos = coil_combine_sos(spectrum.reshape(groups), axis=1)
        sos *= self._correction_magnitude
        return sos

    def operator(self, x_phase: np.ndarray, x_read: np.ndarray) -> SpreadOperator:
        """The :class:`SpreadOperator` of one profile's points (finufft radians, ``(n_samples,)`` each), from
        the process's :data:`OPERATORS` when another pipeline built it."""
        x_phase = np.ascontiguousarray(x_phase, dtype=np.float32)
        x_read = np.ascontiguousarray(x_read, dtype=np.float32)
        key = (self.nf, self.eps, self.upsampfac, x_phase.tobytes(), x_read.tobytes())
        op = OPERATORS.get(key)
        if op is None:
            op = self._build_operator(x_phase, x_read)
            OPERATORS.put(key, op)
        return op

    def _build_operator(self, x_phase: np.ndarray, x_read: np.ndarray) -> SpreadOperator:
        n = x_phase.size
        spreaders = self._spreaders.get(n)
        if spreaders is None:
            spreaders = (
                _Spreader1D(self.nf[0], n, self.eps, self.upsampfac),
                _Spreader1D(self.nf[1], n, self.eps, self.upsampfac),
            )
            self._spreaders[n] = spreaders
        w_y, w_x = spreaders[0](x_phase), spreaders[1](x_read)  # (n, nf_y), (n, nf_x)
        cell_y, weight_y = _padded(w_y)  # (n, k_y): the cells each sample touches along y, and the weights
        cell_x, weight_x = _padded(w_x)
        # the kernel is a tensor product: every (y, x) pair of one sample
        flat = (cell_y[:, :, None] * self.nf[1] + cell_x[:, None, :]).reshape(n, -1)
        vals = (weight_y[:, :, None] * weight_x[:, None, :]).reshape(n, -1)
        vals = vals * self._checker[flat]
        keep = vals != 0
        samples = np.broadcast_to(np.arange(n)[:, None], keep.shape)[keep]
        cells, inverse = np.unique(flat[keep], return_inverse=True)
        matrix = scipy.sparse.csr_matrix((vals[keep], (inverse, samples)), shape=(cells.size, n), dtype=np.float32)
        matrix.sum_duplicates()
        return SpreadOperator(cells.astype(np.int64), matrix)


# -- which pattern a frame will have -------------------------------------------------------------------------


class PatternPredictor:
    """The sampling pattern of a frame from its first line: profile number -> (pattern, slot).

    Seeded with the header table's patterns in the header's numbering (:meth:`learn_table`) and taught every
    pattern a processed frame had (:meth:`learn`). A profile number seen in two patterns is ambiguous (a
    numbering that restarts every frame) and predicts nothing from then on. Only patterns whose density
    weights are final are predicted (first-sight weights are replaced when the pattern repeats).
    """

    def __init__(self, capacity: int = 4096):
        self._of_profile: dict[int, tuple[Pattern, np.ndarray]] = {}
        self._ambiguous: set[int] = set()
        self._seeded: set[int] = set()
        self._capacity = capacity
        self._open: OrderedDict[tuple[int, int], tuple[Pattern, dict[int, int], np.ndarray] | None] = OrderedDict()
        self.counters: Counter[str] = Counter()

    def learn(self, pattern: Pattern, profiles: np.ndarray, seed: bool = False) -> None:
        """``profiles (P,)``: the profile numbers of a frame of ``pattern``, in its acquisition order.

        ``seed``: a guess (the header table in its own numbering) that the first processed frame of another
        pattern with the profile replaces; two processed frames that disagree make the profile ambiguous."""
        profiles = np.asarray(profiles, dtype=np.int64)
        if profiles.size != pattern.n_profiles:
            return
        numbers = profiles.tolist()
        if not seed and self._knows(pattern, profiles, numbers):
            return
        for p in numbers:
            if p in self._ambiguous:
                continue
            known = self._of_profile.get(p)
            if known is not None and (known[0].key != pattern.key or not np.array_equal(known[1], profiles)):
                if p in self._seeded and not seed:
                    self._seeded.discard(p)
                    self._of_profile[p] = (pattern, profiles)
                    self.counters["profiles_relearned"] += 1
                    continue
                del self._of_profile[p]
                self._ambiguous.add(p)
                self.counters["profiles_ambiguous"] += 1
                continue
            if seed:
                self._seeded.add(p)
            elif known is not None:
                self._seeded.discard(p)
            if known is None and len(self._of_profile) >= self._capacity:
                self._of_profile.pop(next(iter(self._of_profile)))
            self._of_profile[p] = (pattern, profiles)

    def _knows(self, pattern: Pattern, profiles: np.ndarray, numbers: list[int]) -> bool:
        """Every profile of the frame already predicts this pattern in this order, as one earlier
        :meth:`learn` set them (the same stored array), none of them a seed: learning again changes nothing
        (the repeating pattern's usual frame, which then costs a few lookups instead of a pass)."""
        first = self._of_profile.get(numbers[0])
        if first is None or first[0] is not pattern or not np.array_equal(first[1], profiles):
            return False
        stored = first[1]
        for p in numbers:
            known = self._of_profile.get(p)
            if known is None or known[0] is not pattern or known[1] is not stored:
                return False
        return self._seeded.isdisjoint(numbers)

    def on_line(self, state: LineState) -> None:
        """Set ``state.pattern`` and ``state.slot`` (or ``state.skip``) for a line."""
        key = state.key
        if key not in self._open:
            self._open[key] = self._predict(state.profile)
            while len(self._open) > MAX_OPEN_FRAMES:
                self._open.popitem(last=False)
                self.counters["frames_given_up"] += 1
        entry = self._open[key]
        if entry is None:
            state.skip = "pattern_unknown"
            return
        pattern, slots, profiles = entry
        slot = slots.get(state.profile)
        if slot is None:
            state.skip = "profile_not_in_pattern"
            return
        state.pattern, state.slot, state.profiles = pattern, slot, profiles

    def _predict(self, profile: int) -> tuple[Pattern, dict[int, int], np.ndarray] | None:
        known = self._of_profile.get(profile)
        if known is None or not known[0].precise:
            self.counters["frames_unpredicted"] += 1
            return None
        self.counters["frames_predicted"] += 1
        pattern, profiles = known
        return pattern, {int(p): j for j, p in enumerate(profiles.tolist())}, profiles

    def predicted_profiles(self, key: tuple[int, int]) -> np.ndarray | None:
        """The profile order predicted for the frame of ``key`` (None: none predicted, or no line seen)."""
        entry = self._open.get(key)
        return None if entry is None else entry[2]

    def forget(self, key: tuple[int, int]) -> None:
        self._open.pop(key, None)


# -- the per-frame accumulation -----------------------------------------------------------------------------


@dataclass
class _Accumulation:
    """One frame being gridded: its pattern, the velocity its phases used and a grid per echo group."""

    pattern: Pattern
    velocity: np.ndarray | None
    grids: list[np.ndarray]
    rides: list[bool]  # whether each group's grid holds the anatomical rows
    seen: set[tuple[int, int]] = field(default_factory=set)  # (echo, slot) of the lines spread
    failed: str = ""
    # A profile's lines add into a buffer over its own cells (a plain slice add), scattered into the grid once
    # the profile's last echo is in (or at the frame's end): one scatter a profile instead of one a line.
    local: dict[tuple[int, int], tuple[SpreadOperator, np.ndarray, int]] = field(default_factory=dict)

    def scatter(self, group: int, slot: int) -> None:
        op, values, _ = self.local.pop((group, slot))
        grid = self.grids[group]
        # One flat index over every row: measured, 0.6x the time of grid[:, cells] (a slice and an index).
        # The grids are the gridder's own C-contiguous arrays, so the flat reshape is a view.
        assert grid.flags.c_contiguous
        flat = (np.arange(grid.shape[0])[:, None] * grid.shape[1] + op.cells).ravel()
        grid.reshape(-1)[flat] += values.reshape(-1)

    def scatter_all(self) -> None:
        for group, slot in list(self.local):
            self.scatter(group, slot)


class IncrementalGridder:
    """The PC's batched adjoint, line by line: for each echo group of a frame a fine grid of its echoes x coils
    (plus the anatomical image's coils when it rides), filled as lines arrive, transformed at the frame's end.

    Parameters
    ----------
    shape : (ny, nx)
        Image shape.
    n_coils : int
        Coils of the data.
    eps, upsampfac
        finufft options of the whole-frame transform it stands in for.
    ride_echo : int or None
        The echo whose data also feeds the anatomical image's rows (None: no rider).
    ride_coils : int
        Coils of the anatomical rows.
    """

    def __init__(
        self,
        shape: tuple[int, int],
        n_coils: int,
        eps: float,
        upsampfac: float,
        ride_echo: int | None = None,
        ride_coils: int = 0,
    ):
        self.grid = FineGrid(shape, eps, upsampfac)
        self.n_coils = n_coils
        self.ride_echo = ride_echo
        self.ride_coils = ride_coils
        self._open: OrderedDict[tuple[int, int], _Accumulation] = OrderedDict()
        self._spare: list[np.ndarray] = []  # zeroed grids to reuse
        # The frame taken with defer: its grids, whose anatomical rows are transformed (and every grid zeroed)
        # by finish(), after the frame's poses.
        self._deferred: tuple[tuple[int, int], _Accumulation] | None = None
        self.counters: Counter[str] = Counter()

    # operators per (pattern, group, slot), memoized on the pattern, each built when first needed
    def _operator(self, pattern: Pattern, group: int, slot: int) -> SpreadOperator:
        key = ("spread_operators", self.grid.nf, self.grid.eps, group)
        ops: list[SpreadOperator | None] = pattern.memo(key, lambda: [None] * pattern.n_profiles)
        op = ops[slot]
        if op is None:
            g = pattern.groups[group]
            n = pattern.n_samples
            rows = slice(slot * n, (slot + 1) * n)
            op = ops[slot] = self.grid.operator(g.points.x_phase[rows], g.points.x_read[rows])
            self.counters["operators_built"] += 1
        return op

    def prepare(self, pattern: Pattern) -> None:
        """Build a pattern's spreading operators now (configure time), not at its lines."""
        for g in range(len(pattern.groups)):
            for j in range(pattern.n_profiles):
                self._operator(pattern, g, j)

    def _rows(self, pattern: Pattern, group: int) -> tuple[int, bool]:
        echoes = pattern.groups[group].echoes
        ride = self.ride_echo is not None and self.ride_echo in echoes
        return len(echoes) * self.n_coils + (self.ride_coils if ride else 0), ride

    def _new_grid(self, n_rows: int) -> np.ndarray:
        for i, g in enumerate(self._spare):
            if g.shape[0] == n_rows:
                return self._spare.pop(i)
        return self.grid.new_grid(n_rows)

    def _release(self, acc: _Accumulation) -> None:
        for g in acc.grids:
            g.fill(0)
            if len(self._spare) < MAX_SPARE_GRIDS:
                self._spare.append(g)

    def invalidate(self, key: tuple[int, int], reason: str) -> None:
        """The frame of ``key`` goes to the whole-frame path (``reason`` says why)."""
        acc = self._open.get(key)
        if acc is not None and not acc.failed:
            acc.failed = reason
        elif acc is None:
            self._open[key] = _Accumulation(None, None, [], [], failed=reason)  # type: ignore[arg-type]
            self._trim()

    def _trim(self) -> None:
        while len(self._open) > MAX_OPEN_FRAMES:
            _, old = self._open.popitem(last=False)
            if old.pattern is not None:
                self._release(old)
            self.counters["frames_given_up"] += 1

    def add(
        self,
        state: LineState,
        pc_samples: np.ndarray,
        velocity: np.ndarray | None,
    ) -> None:
        """Spread one line: ``pc_samples (n_coils, n)`` complex64 its weighted phase-correlated samples;
        ``state.anatomical_weights`` its anatomical weights when the rider takes it."""
        pattern = state.pattern
        assert pattern is not None  # callers pass predicted lines only
        acc = self._open.get(state.key)
        if acc is None:
            grids, rides = [], []
            for g in range(len(pattern.groups)):
                n_rows, ride = self._rows(pattern, g)
                grids.append(self._new_grid(n_rows))
                rides.append(ride)
            acc = self._open[state.key] = _Accumulation(
                pattern, None if velocity is None else velocity.copy(), grids, rides
            )
            self._trim()
        if acc.failed:
            return
        if acc.pattern is not pattern:
            acc.failed = "pattern_changed"
            return
        if (state.echo, state.slot) in acc.seen:
            self.counters["lines_duplicate"] += 1  # the assembler keeps the first copy: so does the grid
            return
        acc.seen.add((state.echo, state.slot))
        g = int(pattern.echo_group[state.echo])
        echoes = pattern.groups[g].echoes
        i = echoes.index(state.echo)
        c = self.n_coils
        rider_line = acc.rides[g] and state.echo == self.ride_echo
        if rider_line and state.anatomical_weights is None:
            acc.failed = "anatomical_weights_missing"
            return
        slot = state.slot
        entry = acc.local.get((g, slot))
        if entry is None:
            op = self._operator(pattern, g, slot)
            entry = (op, np.zeros((acc.grids[g].shape[0], op.cells.size), np.complex64), 0)
        op, local, n_lines = entry
        if rider_line:
            assert state.anatomical_weights is not None  # checked above
            n_e = len(echoes)
            both = np.empty((c + self.ride_coils, pc_samples.shape[1]), np.complex64)
            both[:c] = pc_samples
            np.multiply(state.data, state.anatomical_weights, out=both[c:])
            # PC rows and anatomical rows of one line in one sparse product
            values = op.values(both)
            local[i * c : (i + 1) * c] += values[:c]
            local[n_e * c : n_e * c + self.ride_coils] += values[c:]
        else:
            local[i * c : (i + 1) * c] += op.values(pc_samples)
        acc.local[(g, slot)] = (op, local, n_lines + 1)
        if n_lines + 1 == len(echoes):  # the profile's every echo of this group is in
            acc.scatter(g, slot)
        self.counters["lines_spread"] += 1

    def take(
        self, frame: Frame, pattern: Pattern, velocity: np.ndarray | None, profiles: np.ndarray | None
    ) -> tuple[list[np.ndarray] | None, str]:
        """The frame's PC rows per echo group, combined over the coils: ``(n_echoes, ny, nx)`` float32
        (:meth:`FineGrid.coil_magnitudes`), or None and why not. The grids stay with the gridder until
        :meth:`finish`, after the frame's poses, transforms their anatomical rows and zeroes them.

        ``profiles``: the profile order the lines were gridded for; the grid is only the frame's when its
        pattern, its profile order and the velocity its phases used are the frame's."""
        self._release_deferred()
        key = (frame.plane, frame.frame)
        acc = self._open.pop(key, None)
        if acc is None:
            return None, "no_lines"
        parked = False
        try:
            if acc.failed:
                return None, acc.failed
            if acc.pattern.key != pattern.key:
                return None, "pattern_mismatch"
            if profiles is None or not np.array_equal(profiles, frame.profiles):
                return None, "profile_order_mismatch"
            same_velocity = (velocity is None and acc.velocity is None) or (
                velocity is not None and acc.velocity is not None and np.array_equal(velocity, acc.velocity)
            )
            if not same_velocity:
                return None, "motion_hint_changed"
            received = {(int(e), int(j)) for e, j in zip(*np.nonzero(frame.received), strict=True)}
            if acc.seen != received:
                return None, "lines_not_gridded"  # a line the frame has never reached the grid, or the reverse
            rides_ok = all(r == self._rows(pattern, g)[1] for g, r in enumerate(acc.rides))
            if not rides_ok:
                return None, "rider_changed"
            acc.scatter_all()  # profiles that lost a line
            self._deferred, parked = (key, acc), True
            return [
                self.grid.coil_magnitudes(g[: self._pc_rows(g, ride)], self.n_coils)
                for g, ride in zip(acc.grids, acc.rides, strict=True)
            ], INCREMENTAL
        finally:
            if acc.pattern is not None and not parked:
                self._release(acc)

    def _pc_rows(self, grid: np.ndarray, ride: bool) -> int:
        return grid.shape[0] - (self.ride_coils if ride else 0)

    def finish(self, key: tuple[int, int], anatomical: bool = True) -> list[np.ndarray | None]:
        """The anatomical rows of the frame ``key`` that :meth:`take` left, per echo group ``(ride_coils, ny,
        nx)`` complex64 (None for a group without them; empty for a frame not taken, or with ``anatomical``
        False: the anatomical stage sat the frame out); its grids are zeroed for the next frames."""
        deferred = self._deferred
        if deferred is None or deferred[0] != key:
            return []
        self._deferred = None
        acc = deferred[1]
        try:
            if not anatomical:
                return []
            return [
                self.grid.images(g[self._pc_rows(g, ride) :]) if ride else None
                for g, ride in zip(acc.grids, acc.rides, strict=True)
            ]
        finally:
            self._release(acc)

    def _release_deferred(self) -> None:
        """A deferred frame whose :meth:`finish` never came (it failed after the PC): its grids back."""
        if self._deferred is not None:
            self._release(self._deferred[1])
            self._deferred = None
            self.counters["deferred_unfinished"] += 1

    def forget(self, key: tuple[int, int]) -> None:
        acc = self._open.pop(key, None)
        if acc is not None and acc.pattern is not None:
            self._release(acc)
