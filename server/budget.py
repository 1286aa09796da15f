"""What a header's pipeline will cost, from the shapes alone, before anything is allocated.

A header is a few kilobytes that can ask for gigabytes: one at the protocol's limits (matrix 2048, 65536
profiles) asks for 1 GiB of k-space per frame and 8 GiB of template tables. :func:`estimate_resources`
adds up the big arrays a configured chain holds (:class:`ResourceEstimate.parts_mib`) and the work of one
frame, so the session manager can refuse such a header at once (``session_refused``) instead of finding out
by running out of memory.

Memory terms, per session (bytes; ``C`` coils, ``E`` echoes, ``P`` profiles per frame, ``N`` profiles of
the table, ``n`` working and ``n_raw`` raw samples, ``G = (sigma ny)(sigma nx)`` a finufft fine grid at the
chain's ``upsampfac`` sigma, ``L`` planes):

- k-space: the frame being assembled, those queued, one being processed and the catch-up bound's worth of
  lines are counted by the line bounds; here ``(max_queued_frames + 2) * E P C n_raw * 8``;
- templates: ``L * n_centres * n_theta * (n_raw + 2 pad) * 8`` (the provider's tables, ``n_theta`` as the
  provider chooses it), and while a cold start simulates them, the same again;
- patterns: ``min(acceleration, max_patterns)`` of ``P`` spokes, each with its points (float64 and the
  float32 copy finufft holds), weights and template samples per plane (``E P n 8 L``); the header's whole
  table once more for the anatomical window's weights;
- NUFFT plans: one per repeating pattern (up to 32) per batch size, each a fine grid per batch
  (``maxbatchsize``), finufft's sort indices and the plan's output buffer (``n_trans`` images: the largest
  term of the paper protocol, 16 plans x 2.9 MB); the anatomical stage's own plan;
- images: the anatomical sliding window ``(slots + 1) C ny nx 8`` per plane and the PC images.

Compute: a type-1 NUFFT per frame of ``E C`` (+ ``C``) transforms: spreading ``w^2`` kernel points per
sample and an FFT of ``5 G log2 G`` flops per transform, plus per-pixel work on the ``E`` images. The rates
below were fitted on the development machine to the paper protocol's measured ~20 ms a frame.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

from smarttrack.protocol.messages import SequenceHeader

__all__ = ["ResourceEstimate", "default_memory_budget_mib", "estimate_resources"]

MIB = 2**20
# Interpreter, numpy, finufft, Zenoh: what an idle server holds; not counted per session.
SPREAD_NS_PER_POINT = 2.0  # one kernel point of the spreader, per transform
FFT_NS_PER_FLOP = 0.25  # FFTW MEASURE, one thread
PIXEL_NS = 20.0  # per pixel of each echo image: PC, echo product, candidate detection
FRAME_OVERHEAD_MS = 3.0  # Python per frame (stages, tracker, publishing)
KERNEL_WIDTH = 5  # finufft's kernel width at eps 1e-3
MAX_POOLED_PLANS = 32  # as pipelines.recon_stages
MAX_AUTO_WINDOW = 32  # as pipelines.recon_stages


def default_memory_budget_mib() -> float:
    """The memory all pipelines together may take: a quarter of the machine's memory, at most 4 GiB."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / MIB
    except (ValueError, OSError, AttributeError):
        total = 8192.0
    return float(min(4096.0, max(512.0, total / 4)))


@dataclass(frozen=True)
class ResourceEstimate:
    """The memory and per-frame work of a configured pipeline for one header.

    Attributes
    ----------
    memory_mib : float
        Sum of :attr:`parts_mib`.
    compute_ms_per_frame : float
        Processing of one frame on one core of the development machine.
    frame_ms : float
        How often a frame arrives (``profiles_per_frame * tr_ms``).
    parts_mib : dict
        The terms of the module docstring, by name.
    """

    memory_mib: float
    compute_ms_per_frame: float
    frame_ms: float
    parts_mib: dict[str, float] = field(default_factory=dict)

    @property
    def compute_ratio(self) -> float:
        """Processing time over frame time (above 1 the pipeline falls behind)."""
        return self.compute_ms_per_frame / self.frame_ms if self.frame_ms > 0 else math.inf

    def context(self) -> dict[str, float]:
        """As event context."""
        return {
            "estimate_mib": round(self.memory_mib, 1),
            "estimate_ms_per_frame": round(self.compute_ms_per_frame, 1),
            "frame_ms": round(self.frame_ms, 1),
        }


def _stage_params(chain: Any, name: str) -> Any:
    for stage_name, params in getattr(chain, "stages", ()):
        if stage_name == name:
            return params
    return None


def _template_entries(chain: Any, header: SequenceHeader, n_raw: int) -> float:
    """Complex samples of the provider's tables of every plane (0 when the chain uses no templates)."""
    config = getattr(chain, "template", None)
    if config is None:
        return 0.0
    from smarttrack.forward.provider import choose_n_theta

    settings = config.settings
    try:
        n_theta = settings.n_theta or choose_n_theta(header, settings.grid, settings.pad)
    except (ValueError, ZeroDivisionError, OverflowError):
        n_theta = header.n_profiles
    n_centres = header.n_echoes + len(getattr(settings, "extra_centers", ()))
    return float(len(header.planes) * n_centres * n_theta * (n_raw + 2 * settings.pad))


def estimate_resources(
    chain: Any, header: SequenceHeader, max_queued_frames: int = 2, templates_cached: bool | None = True
) -> ResourceEstimate:
    """The memory and compute a pipeline of ``chain`` for ``header`` will take (see the module docstring).

    Parameters
    ----------
    chain : Chain
        Its stages' parameters (``upsampfac``, ``maxbatchsize``, ``max_patterns``, ``window_frames``) and
        ``[template]`` are read; stages it lacks add nothing.
    header : SequenceHeader
    max_queued_frames : int
        The session's frame queue.
    templates_cached : bool or None
        False: the templates are simulated first (their tables held twice while being built).
    """
    C, E, L = header.n_coils, header.n_echoes, len(header.planes)
    P, N, A = header.profiles_per_frame, header.n_profiles, header.acceleration
    n_raw = header.n_samples
    n = max(1, n_raw // max(1, header.oversampling))
    ny, nx = header.matrix[1], header.matrix[0]
    names = {name for name, _ in getattr(chain, "stages", ())}
    dcf = _stage_params(chain, "density_compensation")
    anat = _stage_params(chain, "anatomical_image")
    pc = _stage_params(chain, "phase_correlation")
    parts: dict[str, float] = {}

    parts["kspace"] = (max_queued_frames + 2) * E * P * C * n_raw * 8
    entries = _template_entries(chain, header, n_raw)
    parts["templates"] = entries * 8 * (2 if templates_cached is False else 1)
    n_patterns = 0
    if dcf is not None:
        n_patterns = min(A, int(getattr(dcf, "max_patterns", 64)))  # the LRU fills up to that while streaming
        per_pattern = P * n * (16 + 8 + 4) + (E * P * n * 8 * L if entries else 0)
        parts["patterns"] = n_patterns * per_pattern
    plans = 0.0
    for params, n_trans in ((pc, E * C + (C if anat is not None else 0)), (anat, C)):
        if params is None:
            continue
        sigma = float(getattr(params, "upsampfac", 1.25))
        grid = math.ceil(sigma * ny) * math.ceil(sigma * nx)
        batch = int(getattr(params, "maxbatchsize", 2)) or n_trans
        # finufft's fine grid per batch and its sort indices, and the plan's own output (n_trans images)
        per_plan = grid * 8 * min(batch, n_trans) + P * n * 8 + n_trans * ny * nx * 8
        count = (min(A, MAX_POOLED_PLANS) if A <= MAX_POOLED_PLANS else 1) if params is pc else 1
        plans += count * per_plan + grid * 8 * min(batch, n_trans)  # + FFTW's work array of the first
    parts["nufft_plans"] = plans
    if anat is not None:
        slots = int(getattr(anat, "window_frames", 0)) or min(A, MAX_AUTO_WINDOW)
        parts["images"] = L * (slots + 1) * C * ny * nx * 8
        if slots == A:  # weights of the whole table, computed (Pipe-Menon on the grid) and kept
            parts["table_dcf"] = N * n * (16 + 8 + 4) + ny * nx * 8 * 4
    if pc is not None:
        parts["pc_buffers"] = (E * C + C) * P * n * 8 + E * ny * nx * (4 + 8)
    memory_mib = sum(parts.values()) / MIB

    compute_ms = FRAME_OVERHEAD_MS if names else 0.0
    for params, n_trans in ((pc, E * C + (C if anat is not None else 0)),):
        if params is None:
            continue
        sigma = float(getattr(params, "upsampfac", 1.25))
        grid = math.ceil(sigma * ny) * math.ceil(sigma * nx)
        spread = P * n * n_trans * KERNEL_WIDTH**2 * SPREAD_NS_PER_POINT
        fft = n_trans * 5 * grid * math.log2(max(2, grid)) * FFT_NS_PER_FLOP
        compute_ms += (spread + fft) / 1e6
    if pc is None and anat is not None:
        grid = math.ceil(1.25 * ny) * math.ceil(1.25 * nx)
        compute_ms += C * 5 * grid * math.log2(max(2, grid)) * FFT_NS_PER_FLOP / 1e6
    compute_ms += E * ny * nx * PIXEL_NS / 1e6
    return ResourceEstimate(
        memory_mib=memory_mib,
        compute_ms_per_frame=compute_ms,
        frame_ms=P * header.tr_ms,
        parts_mib={k: round(v / MIB, 2) for k, v in parts.items()},
    )
