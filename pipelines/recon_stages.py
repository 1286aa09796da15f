"""Reconstruction stages: readout preparation, density compensation, anatomical image, phase correlation.

Outputs they leave in ``frame.outputs``:

- ``"kspace"``: (n_echoes, n_coils, P, n_samples) complex64, the working k-space (forward order once
  ``readout_reversal`` ran, ``n_samples`` without oversampling once ``readout_oversampling`` ran).
- ``"pattern"``: the frame's :class:`~smarttrack.pipelines.patterns.Pattern` (its spokes and what is cached
  with them: points, weights, template samples).
- ``"dcf"``: (n_echoes, P, n_samples) float32 density weights of the frame's pattern (read-only).
- ``"anatomical"``: (ny, nx) float32 sliding-window sum-of-squares image of one echo, once the window is
  full (or every frame with ``emit_partial``).
- ``"pc_template"``: (n_echoes, P, n_samples) complex64 working-readout template samples of the frame's
  spokes (cached with the pattern; read-only by convention).
- ``"pc_images"``: (n_echoes, ny, nx) float32 coil-combined PC magnitudes per echo.
- ``"pc_product"``: (ny, nx) float32 product over the configured echoes.
- ``"pc_product_echoes"``: tuple of the 0-based echoes multiplied into ``pc_product``.
- ``"motion_compensation_mm_s"``: (3,) the scanner-frame velocity whose motion ``phase_correlation`` undid
  (set only when it compensated: ``frame.previous["motion_hint_mm_s"]``, the tracker's, was there).
- ``"images"``: list of protocol ``Image`` to publish.
- ``"predicted_profiles"``: (P,) int64 profile order ``density_compensation`` predicted for the frame from its
  first line (None: none predicted), against which its lines were gridded (pipelines/incremental.py).
- ``"recon_path"``: which reconstruction ``phase_correlation`` used: ``"incremental"`` or
  ``"whole_frame:<why>"``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smarttrack.protocol.messages import Image, PlaneGeometry, SequenceHeader

from .cache import cache_subdir
from .correlation import coil_combine_sos, echo_product, phase_correlate
from .density import DCF_METHODS, isolated_spoke_dcf, pipe_menon_dcf, radial_dcf
from .frame import Frame, header_spokes
from .incremental import INCREMENTAL, WHOLE_FRAME, IncrementalGridder, LineReadouts, LineState, PatternPredictor
from .nufft import FFTW_PLANNING, AdjointPlan, PlanPool
from .patterns import DcfDiskCache, Pattern, PatternCache
from .readout import remove_readout_oversampling, to_forward_order
from .registry import ChainContext, Stage, check, param, register_stage

__all__ = [
    "AnatomicalImage",
    "DensityCompensation",
    "EchoProduct",
    "PhaseCorrelation",
    "ReadoutOversampling",
    "ReadoutReversal",
]


def working_kspace(frame: Frame) -> np.ndarray:
    """The current k-space of a frame: the latest stage's ``outputs["kspace"]`` or the raw readouts."""
    return frame.outputs.get("kspace", frame.kspace)


def _image(frame: Frame, kind: str, data: np.ndarray) -> Image:
    header = frame.header
    return Image(
        measurement_uid=header.measurement_uid,
        frame=frame.frame,
        plane=frame.plane,
        kind=kind,
        data=data,
        pixel_spacing_mm=header.pixel_mm,
        geometry=frame.geometry,
    )


def _require(condition: bool, stage: str, reason: str) -> None:
    if not condition:
        raise ValueError(f"stage {stage!r}: {reason}")


@register_stage("readout_reversal")
class ReadoutReversal(Stage):
    """Flip ACQ_IS_REVERSE lines (the odd echoes of the bipolar readout) into forward sample order."""

    consumes_optional = ("kspace",)  # else the frame's raw readouts
    produces = ("kspace",)

    @dataclass(frozen=True)
    class Params:
        pass

    def configure(self, ctx: ChainContext) -> None:
        _require(ctx.n_samples == ctx.header.n_samples, self.name, "must run before readout_oversampling")
        ctx.forward_order = True

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        frame.outputs["kspace"] = to_forward_order(working_kspace(frame), frame.reversed & frame.received)

    def on_line(self, state: LineState, ctx: ChainContext) -> None:
        if state.reversed:
            state.data = state.data[:, ::-1]


@register_stage("readout_oversampling")
class ReadoutOversampling(Stage):
    """Remove readout oversampling (FFT, crop the central FOV, FFT back), halving the NUFFT work.

    Any echo centre works, on or off the sample grid: k = 0 of the working readout is the raw centre
    over the oversampling (:func:`~smarttrack.pipelines.readout.remove_readout_oversampling`)."""

    consumes = ("kspace",)
    produces = ("kspace",)

    @dataclass(frozen=True)
    class Params:
        pass

    def configure(self, ctx: ChainContext) -> None:
        _require(ctx.forward_order, self.name, "needs readout_reversal earlier in the chain")
        os_factor = ctx.oversampling
        self._factor = os_factor
        self._lines: LineReadouts | None = None
        if os_factor == 1:
            return
        n = ctx.n_samples
        # Fail now, with the header's numbers, rather than on the first frame.
        remove_readout_oversampling(np.zeros((1, n), np.complex64), os_factor)
        ctx.sample_transforms.append(lambda x: remove_readout_oversampling(x, os_factor))
        ctx.n_samples = n // os_factor
        if ctx.line_readouts:
            # Each line's crop as it arrives makes the frame's at its end (the chain before this stage does to
            # each line what it does to the frame).
            h = ctx.header
            self._lines = LineReadouts((h.n_echoes, h.n_coils, h.profiles_per_frame, ctx.n_samples))
        ctx.oversampling = 1
        ctx.decimation *= os_factor

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        if self._factor > 1:
            held = None if self._lines is None else self._lines.take(frame)
            frame.outputs["kspace"] = (
                held if held is not None else remove_readout_oversampling(working_kspace(frame), self._factor)
            )

    def on_line(self, state: LineState, ctx: ChainContext) -> None:
        if self._factor > 1:
            state.data = remove_readout_oversampling(state.data, self._factor)
            if self._lines is not None:
                self._lines.add(state)

    @property
    def counters(self) -> dict[str, int]:
        """Frames whose working k-space came from their lines as they arrived, and frames cropped whole."""
        return {} if self._lines is None else dict(self._lines.counters)


@register_stage("density_compensation")
class DensityCompensation(Stage):
    """Density weights per sampling pattern, cached with the pattern (bounded LRU, optionally on disk).

    Puts the frame's :class:`~smarttrack.pipelines.patterns.Pattern` in ``outputs["pattern"]`` and its
    weights in ``outputs["dcf"]``; samples beyond ``|k| = 0.5`` get none. At configure it builds the
    header table's own patterns (``acceleration`` of them, when they fit the cache) with Pipe-Menon's
    weights, so a stream in the header's order never computes weights while it runs. With ``auto`` a
    pattern first met while streaming (every frame of a golden-angle stream) gets the closed-form radial
    weights, within 5-7 % of Pipe-Menon's, at a 30th of the cost; if it comes again it repeats, and gets
    Pipe-Menon's."""

    consumes = ()  # the frame's own spokes (angles, centres, TRs)
    produces = ("pattern", "dcf", "predicted_profiles")

    @dataclass(frozen=True)
    class Params:
        method: str = param(
            "auto",
            "'pipe_menon' (~2.7 ms a pattern), 'radial' (closed form, ~0.1 ms) or 'auto' "
            "(radial for a pattern first met while streaming, pipe_menon once it repeats)",
        )
        n_iter: int = param(30, "fixed-point iterations")
        kernel_width_px: float = param(4.0, "kernel diameter in recon-grid cells")
        beta: float = param(8.0, "Kaiser-Bessel shape parameter of the kernel")
        max_patterns: int = param(64, "sampling patterns kept in memory (least recently used go first)")
        disk_cache: bool = param(True, "keep pipe_menon weights under the pipeline's cache_dir/dcf")

        def __post_init__(self) -> None:
            check(self.method in DCF_METHODS, "method", f"must be one of {DCF_METHODS}, got {self.method!r}")
            check(1 <= self.n_iter <= 1000, "n_iter", f"must be in [1, 1000], got {self.n_iter}")
            check(
                0.5 <= self.kernel_width_px <= 16,
                "kernel_width_px",
                f"must be in [0.5, 16], got {self.kernel_width_px}",
            )
            check(self.beta > 0, "beta", f"must be positive, got {self.beta}")
            check(1 <= self.max_patterns <= 4096, "max_patterns", f"must be in [1, 4096], got {self.max_patterns}")

    def configure(self, ctx: ChainContext) -> None:
        p = self.params
        header = ctx.header
        _require(
            header.trajectory == "radial", self.name, f"only radial trajectories, header has {header.trajectory!r}"
        )
        shape, n = ctx.shape, ctx.n_samples
        kw = {"n_iter": p.n_iter, "kernel_width_px": p.kernel_width_px, "beta": p.beta}
        caps: dict[float, np.ndarray] = {}  # by the step along a spoke in grid cells
        ny, nx = shape

        def radial(k: np.ndarray, angles: np.ndarray, centers: np.ndarray) -> np.ndarray:
            steps = np.round(np.hypot(np.cos(angles) * nx, np.sin(angles) * ny) / n, 6)
            cap = np.empty((angles.size, n), np.float32)
            for step in np.unique(steps):
                pick = steps == step
                if step not in caps:
                    caps[step] = isolated_spoke_dcf(n, shape, float(angles[pick][0]), **kw)
                cap[pick] = caps[step]
            return radial_dcf(angles, centers, n, cap)

        def pipe_menon(k: np.ndarray, angles: np.ndarray, centers: np.ndarray) -> np.ndarray:
            return pipe_menon_dcf(k, shape, **kw)

        precise, first_sight = {
            "pipe_menon": (pipe_menon, None),
            "radial": (radial, None),
            "auto": (pipe_menon, radial),
        }[p.method]
        disk = None
        if ctx.cache_dir is not None and p.disk_cache and precise is pipe_menon:
            settings = f"pipe_menon|n_iter={p.n_iter}|kernel_width_px={p.kernel_width_px!r}|beta={p.beta!r}"
            disk = DcfDiskCache(cache_subdir(ctx.cache_dir, "dcf"), header, settings)
        ctx.patterns = PatternCache(
            n,
            ctx.decimation,
            shape,
            header.tr_ms,
            precise,
            first_sight,
            capacity=p.max_patterns,
            disk=disk,
            disk_writes=p.max_patterns,
        )
        # A line's frame has a known pattern when its profile was seen in one: the header's own now, then
        # every frame's (pipelines/incremental.py).
        self._predictor = PatternPredictor()
        if header.acceleration <= p.max_patterns:
            tr_index = np.arange(header.profiles_per_frame)
            for s in range(header.acceleration):
                angles, centers = header_spokes(header, ctx.segment_profiles(s))
                pattern = ctx.patterns.get(angles, centers, tr_index, precise=True)
                self._predictor.learn(pattern, ctx.segment_profiles(s), seed=True)

    @property
    def predictor(self) -> PatternPredictor:
        return self._predictor

    def on_line(self, state: LineState, ctx: ChainContext) -> None:
        self._predictor.on_line(state)

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        assert ctx.patterns is not None  # set by configure
        pattern = ctx.patterns.get(frame.angles_rad, frame.centers, frame.tr_index)
        frame.outputs["pattern"] = pattern
        frame.outputs["dcf"] = pattern.dcf
        key = (frame.plane, frame.frame)
        frame.outputs["predicted_profiles"] = self._predictor.predicted_profiles(key)
        self._predictor.forget(key)
        self._predictor.learn(pattern, frame.profiles)


class _PlannedStage(Stage):
    """Shared configure checks and finufft options."""

    def _options(self) -> dict:
        p = self.params
        return {
            "eps": p.eps,
            "nthreads": p.nthreads,
            "upsampfac": p.upsampfac,
            "fftw": p.fftw,
            "maxbatchsize": p.maxbatchsize,
        }

    def _new_plan(self, shape: tuple[int, int], n_trans: int) -> AdjointPlan:
        return AdjointPlan(None, shape, n_trans=n_trans, **self._options())

    def _check_ready(self, ctx: ChainContext) -> None:
        _require(ctx.forward_order, self.name, "needs readout_reversal earlier in the chain")
        _require(ctx.patterns is not None, self.name, "needs density_compensation earlier in the chain")
        assert ctx.patterns is not None  # _require raised otherwise
        _require(
            ctx.patterns.n_samples == ctx.n_samples,
            self.name,
            "density_compensation ran on a different readout length (put it after readout_oversampling)",
        )

    @staticmethod
    def _pattern(frame: Frame, ctx: ChainContext, k: np.ndarray) -> Pattern:
        if k.shape[-1] != ctx.n_samples:
            raise ValueError(f"frame readouts have {k.shape[-1]} samples, the chain expects {ctx.n_samples}")
        pattern: Pattern = frame.outputs["pattern"]
        if k.shape[2] != pattern.n_profiles:
            raise ValueError(f"frame holds {k.shape[2]} profiles, its pattern {pattern.n_profiles}")
        return pattern


def _nufft_params(eps: float, nthreads: int, upsampfac: float, fftw: str, maxbatchsize: int) -> None:
    check(1e-6 <= eps <= 0.1, "eps", f"must be in [1e-6, 0.1] for float32 transforms, got {eps}")
    check(0 <= nthreads <= 64, "nthreads", f"must be in [0, 64], got {nthreads}")
    check(upsampfac in (1.25, 2.0), "upsampfac", f"must be 1.25 or 2.0, got {upsampfac}")
    check(fftw in FFTW_PLANNING, "fftw", f"must be one of {sorted(FFTW_PLANNING)}, got {fftw!r}")
    check(0 <= maxbatchsize <= 64, "maxbatchsize", f"must be in [0, 64], got {maxbatchsize}")


MAX_AUTO_WINDOW = 32  # frames of the default sliding window when the header's acceleration is larger
MAX_POOLED_PLANS = 32  # finufft plans kept per batch size, one per repeating pattern (~1 MB each)


class _Window:
    """The sliding window of one plane: one slot per frame, a frame of a pattern already in the window
    replaces that pattern's slot (a dropped frame leaves its older data, as a fixed segment slot did),
    a new pattern takes a free slot or the oldest."""

    def __init__(self, n_slots: int, n_coils: int, shape: tuple[int, int]):
        self.images = np.zeros((n_slots, n_coils, *shape), np.complex64)
        self.total = np.zeros((n_coils, *shape), np.complex64)
        self.keys: list[tuple | None] = [None] * n_slots
        self._slot_of: dict[tuple | None, int] = {}  # None: an empty slot's key, never stored
        self.age = np.zeros(n_slots, np.int64)  # update count when each slot was last written
        self.updates = 0

    def put(self, key: tuple, new: np.ndarray) -> None:
        slot = self._slot_of.get(key)
        if slot is None:
            slot = len(self._slot_of) if len(self._slot_of) < len(self.keys) else int(np.argmin(self.age))
            self._slot_of.pop(self.keys[slot], None)
            self.keys[slot] = key
            self._slot_of[key] = slot
        self.updates += 1
        self.age[slot] = self.updates
        if self.updates % len(self.keys) == 0:
            self.images[slot] = new
            np.sum(self.images, axis=0, out=self.total)  # refresh once per window against float32 drift
        else:
            self.total -= self.images[slot]  # in place: no (n_coils, ny, nx) temporary
            self.total += new
            self.images[slot] = new

    @property
    def full(self) -> bool:
        return len(self._slot_of) == len(self.keys)


@register_stage("anatomical_image")
class AnatomicalImage(_PlannedStage):
    """Sliding-window image of one echo over the last ``window_frames`` frames: density-weighted adjoint
    NUFFT per coil, sum of squares over coils (Zijlstra et al. 2019, Methods).

    Weights: when the window is one fully sampled frame of the header's table (``acceleration`` frames)
    and a frame's spokes are the table's, its share of the Pipe-Menon weights of the whole table;
    otherwise its pattern's own weights over the window length (each frame a reconstruction of its own,
    averaged)."""

    consumes = ("kspace", "pattern")
    produces_after_pose = ("anatomical", "images")

    @dataclass(frozen=True)
    class Params:
        echo: int = param(0, "0-based echo with anatomical contrast")
        eps: float = param(1e-3, "finufft precision")
        nthreads: int = param(1, "finufft threads")
        upsampfac: float = param(
            1.25,
            "finufft grid upsampling (1.25 or 2.0); 1.25 measured: the smaller FFT "
            "halves the time (pipelines/README.md)",
        )
        fftw: str = param("measure", "FFTW planning: 'estimate', 'measure' or 'patient'")
        maxbatchsize: int = param(
            2,
            "finufft transforms per spread / FFT batch (0: finufft decides); 2 measured fastest (pipelines/README.md)",
        )
        emit_partial: bool = param(False, "publish before the window holds every pattern")
        publish: bool = param(True, "add the image to the frame's published images")
        share_pc_transform: bool = param(True, "grid in phase_correlation's execute when its finufft options match")
        window_frames: int = param(0, f"frames in the window; 0: the header's acceleration, at most {MAX_AUTO_WINDOW}")

        def __post_init__(self) -> None:
            check(self.echo >= 0, "echo", f"must be >= 0, got {self.echo}")
            check(0 <= self.window_frames <= 1024, "window_frames", f"must be in [0, 1024], got {self.window_frames}")
            _nufft_params(self.eps, self.nthreads, self.upsampfac, self.fftw, self.maxbatchsize)

    def configure(self, ctx: ChainContext) -> None:
        self._check_ready(ctx)
        header = ctx.header
        echo = self.params.echo
        _require(echo < header.n_echoes, self.name, f"echo {echo} but the header has {header.n_echoes} echoes")
        n_slots = self.params.window_frames or min(header.acceleration, MAX_AUTO_WINDOW)
        self._n_slots = n_slots
        self._decimation = ctx.decimation
        self._table_dcf: np.ndarray | None = None
        if n_slots == header.acceleration:
            angles, centers = header_spokes(header, np.arange(header.n_profiles))
            assert ctx.patterns is not None  # _check_ready
            self._table_dcf = ctx.patterns.table(angles, centers[echo : echo + 1]).groups[0].dcf
        self._own_plan = self._new_plan(ctx.shape, header.n_coils)
        self._windows = {pl: _Window(n_slots, header.n_coils, ctx.shape) for pl in range(len(header.planes))}
        self._riding = False
        self._pending: tuple[Frame, np.ndarray] | None = None
        self._own: tuple[Frame, Pattern, np.ndarray] | None = None  # not riding: the weighted echo to transform
        if self.params.share_pc_transform:
            ctx.adjoint_rider = self

    @property
    def n_coils(self) -> int:
        return self._windows[0].images.shape[1]

    @property
    def riding(self) -> bool:
        """Whether this stage's transform rides in phase_correlation's batched execute."""
        return self._riding

    def ride_in(self) -> None:
        """Called by phase_correlation's configure: from now on ``process`` only weighs this frame's echo and
        phase_correlation's batch takes it (:meth:`fill`), returning the coil images (:meth:`finish`); one
        ``execute`` of 10 transforms costs far less than 8 plus 2."""
        self._riding = True

    def _weights(self, frame: Frame, pattern: Pattern) -> np.ndarray:
        """(P, n_samples) float32 weights of this frame's echo in the window."""
        share = self._table_share(frame.header, frame.profiles, pattern)
        if share is not None:
            return share
        # Not memoized: the pattern's weights may still be refined.
        dcf = pattern.group_of(self.params.echo).dcf
        assert dcf is not None  # PatternCache hands out patterns with their weights
        return dcf * np.float32(1.0 / self._n_slots)

    def _table_share(self, header: SequenceHeader, profiles: np.ndarray, pattern: Pattern) -> np.ndarray | None:
        echo = self.params.echo
        table_dcf = self._table_dcf
        if table_dcf is None:
            return None

        def table_share() -> np.ndarray | None:
            angles = np.asarray(header.angles_rad)[profiles]
            turn = np.abs((pattern.angles_rad - angles + np.pi) % (2 * np.pi) - np.pi)
            shift = np.abs(pattern.centers[echo] * self._decimation - header.echo_center(echo))
            on_table = turn.max() < 1e-6 and shift.max() < 1e-3
            return np.ascontiguousarray(table_dcf[profiles]) if on_table else None

        share: np.ndarray | None = pattern.memo(("anatomical_table_share", echo, profiles.tobytes()), table_share)
        return share

    def on_line(self, state: LineState, ctx: ChainContext) -> None:
        """The line's weights in the PC's batch, when this stage rides in it and the line is of its echo."""
        pattern = state.pattern
        if not self._riding or pattern is None or state.echo != self.params.echo or state.profiles is None:
            return
        share = self._table_share(ctx.header, state.profiles, pattern)
        if share is not None:
            state.anatomical_weights = share[state.slot]
            return
        dcf = pattern.group_of(self.params.echo).dcf
        assert dcf is not None  # PatternCache hands out patterns with their weights
        state.anatomical_weights = dcf[state.slot] * np.float32(1.0 / self._n_slots)

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        k = working_kspace(frame)
        pattern = self._pattern(frame, ctx, k)
        weights = self._weights(frame, pattern)
        if self._riding:
            self._pending = (frame, weights)
            return
        self._own = (frame, pattern, k[self.params.echo] * weights)  # transformed after the poses

    def after_pose(self, frame: Frame, ctx: ChainContext) -> None:
        """Not riding in phase_correlation's transform: this frame's own, into the window (the image no pose
        needs, made once the poses are out; riding, phase_correlation's after_pose hands it over)."""
        own, self._own = self._own, None
        if own is None or own[0] is not frame:
            return
        _, pattern, weighted = own
        self._own_plan.set_points(pattern.group_of(self.params.echo).points)
        self._accumulate(frame, pattern, self._own_plan(weighted))

    def rides_with(self, frame: Frame) -> bool:
        """Whether ``frame``'s weighted echo waits for phase_correlation's batch (not when this stage failed)."""
        return self._pending is not None and self._pending[0] is frame

    def fill(self, frame: Frame, rows: np.ndarray) -> None:
        """Write the weighted echo into ``rows: (n_coils, P * n_samples)`` complex64 of the PC's batch."""
        k = working_kspace(frame)[self.params.echo]
        assert self._pending is not None  # rides_with(frame) held
        np.multiply(k, self._pending[1], out=rows.reshape(k.shape))

    def finish(self, frame: Frame, coil_images: np.ndarray) -> None:
        """The ridden transform's result ``coil_images: (n_coils, ny, nx)`` complex64 for ``frame``."""
        if self.rides_with(frame):
            self._pending = None
            self._accumulate(frame, frame.outputs["pattern"], coil_images)

    def _accumulate(self, frame: Frame, pattern: Pattern, new: np.ndarray) -> None:
        window = self._windows[frame.plane]
        window.put(pattern.key, new)
        if self.params.emit_partial or window.full:
            img = coil_combine_sos(window.total, axis=0)
            frame.outputs["anatomical"] = img
            if self.params.publish:
                frame.outputs.setdefault("images", []).append(_image(frame, "anatomical", img))


@dataclass
class _RiderImages:
    """What phase_correlation's after_pose finishes for one frame: the anatomical rider's coil images per echo
    group (None where it does not ride; filled later for a frame gridded line by line)."""

    frame: Frame
    rider: AnatomicalImage | None
    images: list[np.ndarray | None]
    incremental: bool


@register_stage("phase_correlation")
class PhaseCorrelation(_PlannedStage):
    """Per-echo phase correlation against the template samples of the frame's spokes, density-weighted
    adjoint NUFFT of all echoes x coils in one batched call per group of echoes with the same points,
    sum of squares over coils."""

    consumes = ("kspace", "pattern")
    # the profile order the frame's lines were gridded for; a per-line failure (set by the Pipeline)
    consumes_optional = ("predicted_profiles", "line_failure")
    # The tracked devices' mean velocity, known when the frame starts (the tracker's, of an earlier frame).
    consumes_previous = ("motion_hint_mm_s",)
    produces = ("pc_template", "pc_images", "motion_compensation_mm_s", "recon_path")

    @dataclass(frozen=True)
    class Params:
        eps: float = param(1e-3, "finufft precision")
        nthreads: int = param(1, "finufft threads")
        upsampfac: float = param(
            1.25,
            "finufft grid upsampling (1.25 or 2.0); 1.25 measured: the smaller FFT "
            "halves the time (pipelines/README.md)",
        )
        fftw: str = param("measure", "FFTW planning: 'estimate', 'measure' or 'patient'")
        maxbatchsize: int = param(
            2,
            "finufft transforms per spread / FFT batch (0: finufft decides); 2 measured fastest (pipelines/README.md)",
        )
        motion_compensation: bool = param(
            True,
            "undo the tracked devices' mean motion within the frame; measured "
            "at 60 mm/s: 1.07 -> 0.30 mm (pipelines/README.md)",
        )
        incremental: bool = param(
            True,
            "grid each line as it arrives (pipelines/incremental.py) when its frame's pattern is known; "
            "the frame's end then only transforms the grid",
        )

        def __post_init__(self) -> None:
            _nufft_params(self.eps, self.nthreads, self.upsampfac, self.fftw, self.maxbatchsize)

    def configure(self, ctx: ChainContext) -> None:
        self._check_ready(ctx)
        header = ctx.header
        provider = ctx.templates
        _require(provider is not None, self.name, "no template configured (the chain's [template] section)")
        assert provider is not None  # _require raised otherwise
        _require(
            provider.header.reconstruction_hash() == header.reconstruction_hash(),
            self.name,
            f"template provider is for header {provider.header.reconstruction_hash()}, "
            f"not this header {header.reconstruction_hash()}",
        )
        _require(
            provider.n_planes >= len(header.planes),
            self.name,
            f"template provider has {provider.n_planes} planes, the header {len(header.planes)}",
        )
        self._provider = provider
        self._shape = ctx.shape
        self._transform = ctx.transform_samples
        self._decimation = ctx.decimation
        rider = ctx.adjoint_rider
        keys = ("eps", "nthreads", "upsampfac", "fftw", "maxbatchsize")
        if rider is not None and any(getattr(self.params, key) != getattr(rider.params, key) for key in keys):
            rider = None  # different finufft options: it runs its own transforms
        self._rider = rider
        c = header.n_coils
        n_rows = header.n_echoes * c + (rider.n_coils if rider is not None else 0)
        self._buffer = np.zeros(n_rows * header.profiles_per_frame * ctx.n_samples, np.complex64)
        # Plans per batch size, the first made now (FFTW planning) for each of the header's own echo groups;
        # a frame whose echoes group otherwise gets its pool on first sight. A pool holds a plan per repeating
        # pattern (the header's acceleration of them, up to MAX_POOLED_PLANS) and re-points one plan for a
        # stream of new ones.
        self._pool_size = header.acceleration if header.acceleration <= MAX_POOLED_PLANS else 1
        self._pools: dict[int, PlanPool] = {}
        by_center: dict[float, list[int]] = {}
        for e in range(header.n_echoes):
            by_center.setdefault(header.echo_center(e), []).append(e)
        for echoes in by_center.values():
            self._pool_for(self._group_rows(tuple(echoes), c))
        if rider is not None:
            rider.ride_in()
        self._gridder: IncrementalGridder | None = None
        self._after: _RiderImages | None = None
        if self.params.incremental:
            # The batched adjoint of the PC (and of the anatomical image riding in it) is this stage's, on
            # either path: line by line here, or whole-frame in process.
            self._gridder = IncrementalGridder(
                ctx.shape,
                c,
                self.params.eps,
                self.params.upsampfac,
                ride_echo=rider.params.echo if rider is not None else None,
                ride_coils=rider.n_coils if rider is not None else 0,
            )
        assert ctx.patterns is not None  # _check_ready
        for pattern in ctx.patterns:  # the header's own patterns: template samples and plans now, not on frame 1
            for plane in range(len(header.planes)):
                self._template(pattern, plane)
            for group in pattern.groups:
                self._pool_for(self._group_rows(group.echoes, c)).plan_for(group.points)
            if self._gridder is not None:
                self._gridder.prepare(pattern)

    def _group_rows(self, echoes: tuple[int, ...], n_coils: int) -> int:
        """Transforms of one echo group's batch: its echoes x coils, plus the anatomical image's coils when
        its echo is one of them."""
        ride = self._rider is not None and self._rider.params.echo in echoes
        return len(echoes) * n_coils + (self._rider.n_coils if ride else 0)

    @property
    def gridder(self) -> IncrementalGridder | None:
        """The line-by-line gridder (None with ``incremental = false``)."""
        return self._gridder

    @staticmethod
    def _velocity_px(geometry: PlaneGeometry, pixel_mm: tuple[float, ...], velocity: np.ndarray) -> np.ndarray:
        v_px = np.array([geometry.read_dir, geometry.phase_dir]) @ velocity / np.array(pixel_mm)
        return v_px.astype(np.float32)

    def on_line(self, state: LineState, ctx: ChainContext) -> None:
        """Phase-correlate, weight and spread one line onto its frame's grid (pipelines/incremental.py)."""
        gridder = self._gridder
        if gridder is None:
            return
        pattern = state.pattern
        if state.skip or pattern is None:
            gridder.invalidate(state.key, state.skip or "pattern_unknown")
            return
        k = state.data
        slot, echo = state.slot, state.echo
        g = int(pattern.echo_group[echo])
        velocity = state.previous.get("motion_hint_mm_s") if self.params.motion_compensation else None
        if velocity is not None:
            # the row of process's phases: the same numbers, one profile of one echo group
            # A line's plane directions are its header plane's (protocol.consistency.line_geometry; only the
            # position may move), the directions frame.geometry gives process.
            v_px = self._velocity_px(ctx.header.planes[state.key[0]], ctx.header.pixel_mm, velocity)
            k = k * np.exp(1j * (self._k_tau(pattern)[g, slot] @ v_px)).astype(np.complex64)
        template = self._template(pattern, state.key[0])[echo, slot]
        cross = k * np.conj(template)
        mag = np.abs(cross)
        np.divide(cross, mag, out=cross, where=mag > 0)  # as phase_correlate: no phase where a sample is 0
        dcf = pattern.groups[g].dcf
        assert dcf is not None  # PatternCache hands out patterns with their weights
        gridder.add(state, (cross * dcf[slot]).astype(np.complex64, copy=False), velocity)

    @property
    def plan_pools(self) -> dict[int, PlanPool]:
        """The finufft plans, by batch size (transforms per execute)."""
        return dict(self._pools)

    def _pool_for(self, n_trans: int) -> PlanPool:
        pool = self._pools.get(n_trans)
        if pool is None:
            pool = self._pools[n_trans] = PlanPool(self._shape, n_trans, self._pool_size, **self._options())
        return pool

    def _template(self, pattern: Pattern, plane: int) -> np.ndarray:
        """(n_echoes, P, n_samples) complex64 working-readout template samples of the pattern's spokes."""

        def build() -> np.ndarray:
            raw = np.asarray(self._provider.spokes(plane, pattern.angles_rad, pattern.centers * self._decimation))
            expect = (pattern.n_echoes, pattern.n_profiles, self._provider.header.n_samples)
            if raw.shape != expect:
                raise ValueError(f"template provider gave {raw.shape} samples for plane {plane}, expected {expect}")
            return np.ascontiguousarray(self._transform(raw.astype(np.complex64, copy=False)))

        return pattern.memo(("pc_template", plane), build)

    def _k_tau(self, pattern: Pattern) -> np.ndarray:
        """(n_groups, P, n_samples, 2) float32: 2 pi k tau of every sample (cycles/pixel x s)."""
        tau = pattern.tau_s[:, None, None]
        return pattern.memo(
            "k_tau", lambda: np.stack([(2 * np.pi * g.k * tau).astype(np.float32) for g in pattern.groups])
        )

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        k = working_kspace(frame)
        pattern = self._pattern(frame, ctx, k)
        velocity = frame.previous.get("motion_hint_mm_s") if self.params.motion_compensation else None
        gridded: list[np.ndarray] | None = None
        path = "disabled"
        if self._gridder is not None:
            failure = frame.outputs.get("line_failure")
            gridded, path = self._gridder.take(frame, pattern, velocity, frame.outputs.get("predicted_profiles"))
            if failure:
                gridded, path = None, "line_failed"
        frame.outputs["recon_path"] = INCREMENTAL if gridded is not None else f"{WHOLE_FRAME}:{path}"
        if velocity is not None:
            frame.outputs["motion_compensation_mm_s"] = velocity
        template = self._template(pattern, frame.plane)
        frame.outputs["pc_template"] = template
        e, c, p, n = k.shape
        m: np.ndarray | None = None
        if gridded is None:
            if velocity is not None:
                # Shift every profile back to the frame's mid-time: S_j e^{+2 pi i k . v tau_j}.
                v_px = self._velocity_px(frame.geometry, ctx.header.pixel_mm, velocity)
                phase = np.exp(1j * (self._k_tau(pattern) @ v_px)).astype(np.complex64)
                k = k * (phase[0] if len(pattern.groups) == 1 else phase[pattern.echo_group][:, None])
            m = phase_correlate(k, template)
        rider = self._rider if self._rider is not None and self._rider.rides_with(frame) else None
        # What after_pose hands the rider: its coil images per group (whole-frame: computed here; incremental:
        # the grid's anatomical rows, transformed then).
        self._after = _RiderImages(frame, rider, [None] * len(pattern.groups), gridded is not None)
        single = len(pattern.groups) == 1
        pc_images: np.ndarray | None = None if single else np.empty((e, *ctx.shape), np.float32)
        for gi, group in enumerate(pattern.groups):
            sel = group.contiguous or list(group.echoes)
            n_e = len(group.echoes)
            ride = rider if rider is not None and rider.params.echo in group.echoes else None
            if gridded is not None:
                # the PC rows' coil combination, taken from the grid's spectrum (the grid's anatomical rows, when
                # the rider rides with this group, wait for after_pose)
                sos = gridded[gi]
            else:
                n_rows = n_e * c + (ride.n_coils if ride is not None else 0)  # not _group_rows: the rider may sit out
                rows = self._buffer[: n_rows * p * n].reshape(n_rows, p * n)
                assert group.dcf is not None and m is not None  # PatternCache hands out patterns with their weights
                np.multiply(m[sel], group.dcf, out=rows[: n_e * c].reshape(n_e, c, p, n))
                if ride is not None:
                    ride.fill(frame, rows[n_e * c :])
                images = self._pool_for(n_rows).plan_for(group.points)(rows)
                sos = coil_combine_sos(images[: n_e * c].reshape(n_e, c, *ctx.shape), axis=1)
                if ride is not None:
                    # the rider's, finished after the poses: a copy, as the plan's buffer may serve another group
                    self._after.images[gi] = images[n_e * c :].copy()
            if pc_images is None:  # single: the one group's images are the frame's
                pc_images = sos
            else:
                pc_images[sel] = sos
        frame.outputs["pc_images"] = pc_images

    def after_pose(self, frame: Frame, ctx: ChainContext) -> None:
        """The anatomical image riding in this frame's transform, once the poses are out: its rows of the
        line-by-line grid transformed (the grids zeroed for the next frames), or the whole-frame batch's."""
        after, self._after = self._after, None
        if after is None or after.frame is not frame:
            return
        images = after.images
        if after.incremental and self._gridder is not None:
            images = self._gridder.finish((frame.plane, frame.frame), anatomical=after.rider is not None)
        if after.rider is not None:
            rows = [im for im in images if im is not None]
            if rows:
                after.rider.finish(frame, rows[0])


@register_stage("echo_product")
class EchoProduct(Stage):
    """Pixel-wise product of the PC images of the configured echoes; ``pc_product_echoes`` says which."""

    consumes = ("pc_images",)
    produces = ("pc_product", "pc_product_echoes", "images")

    @dataclass(frozen=True)
    class Params:
        echoes: tuple[int, ...] = param((), "0-based echoes to multiply; empty: all")
        publish: bool = param(False, "publish the product as a 'pc' image")

        def __post_init__(self) -> None:
            check(all(e >= 0 for e in self.echoes), "echoes", f"must be >= 0, got {self.echoes}")
            check(len(set(self.echoes)) == len(self.echoes), "echoes", f"repeats an echo: {self.echoes}")

    def configure(self, ctx: ChainContext) -> None:
        bad = [e for e in self.params.echoes if e >= ctx.header.n_echoes]
        _require(not bad, self.name, f"echoes {bad} but the header has {ctx.header.n_echoes} echoes")
        self._echoes = self.params.echoes or tuple(range(ctx.header.n_echoes))

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        product = echo_product(frame.outputs["pc_images"], self.params.echoes or None)
        frame.outputs["pc_product"] = product
        frame.outputs["pc_product_echoes"] = self._echoes
        if self.params.publish:
            frame.outputs.setdefault("images", []).append(_image(frame, "pc", product))
