"""Reconstruction stages: readout preparation, density compensation, anatomical image, phase correlation.

Outputs they leave in ``frame.outputs``:

- ``"kspace"``: (n_echoes, n_coils, P, n_samples) complex64, the working k-space (forward order once
  ``readout_reversal`` ran, ``n_samples`` without oversampling once ``readout_oversampling`` ran).
- ``"dcf"``: (P, n_samples) float32 density weights of the frame's undersampling pattern.
- ``"anatomical"``: (ny, nx) float32 sliding-window sum-of-squares image of one echo, once the window is
  full (or every frame with ``emit_partial``).
- ``"pc_images"``: (n_echoes, ny, nx) float32 coil-combined PC magnitudes per echo.
- ``"pc_product"``: (ny, nx) float32 product over the configured echoes.
- ``"images"``: list of protocol ``Image`` to publish.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smarttrack.protocol.messages import Image

from .correlation import coil_combine_sos, echo_product, phase_correlate
from .density import pipe_menon_dcf
from .frame import Frame
from .nufft import FFTW_PLANNING, AdjointPlan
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
        geometry=header.planes[frame.plane],
    )


def _require(condition: bool, stage: str, reason: str) -> None:
    if not condition:
        raise ValueError(f"stage {stage!r}: {reason}")


@register_stage("readout_reversal")
class ReadoutReversal(Stage):
    """Flip ACQ_IS_REVERSE lines (the odd echoes of the bipolar readout) into forward sample order."""

    @dataclass(frozen=True)
    class Params:
        pass

    def configure(self, ctx: ChainContext) -> None:
        _require(ctx.n_samples == ctx.header.n_samples, self.name, "must run before readout_oversampling")
        ctx.forward_order = True

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        frame.outputs["kspace"] = to_forward_order(working_kspace(frame), frame.reversed & frame.received)


@register_stage("readout_oversampling")
class ReadoutOversampling(Stage):
    """Remove readout oversampling (FFT, crop the central FOV, FFT back), halving the NUFFT work."""

    @dataclass(frozen=True)
    class Params:
        pass

    def configure(self, ctx: ChainContext) -> None:
        _require(ctx.forward_order, self.name, "needs readout_reversal earlier in the chain")
        os_factor, center = ctx.oversampling, ctx.center_sample
        self._factor, self._center = os_factor, center
        if os_factor == 1:
            return
        n = ctx.n_samples
        # Fail now, with the header's numbers, rather than on the first frame.
        remove_readout_oversampling(np.zeros((1, n), np.complex64), os_factor, center)
        ctx.sample_transforms.append(lambda x: remove_readout_oversampling(x, os_factor, center))
        ctx.n_samples = n // os_factor
        ctx.oversampling = 1

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        if self._factor > 1:
            frame.outputs["kspace"] = remove_readout_oversampling(working_kspace(frame), self._factor, self._center)


@register_stage("density_compensation")
class DensityCompensation(Stage):
    """Pipe-Menon density weights per undersampling pattern and for the fully sampled frame."""

    @dataclass(frozen=True)
    class Params:
        n_iter: int = param(30, "fixed-point iterations")
        kernel_width_px: float = param(4.0, "kernel diameter in recon-grid cells")
        beta: float = param(8.0, "Kaiser-Bessel shape parameter of the kernel")

        def __post_init__(self) -> None:
            check(1 <= self.n_iter <= 1000, "n_iter", f"must be in [1, 1000], got {self.n_iter}")
            check(0.5 <= self.kernel_width_px <= 16, "kernel_width_px",
                  f"must be in [0.5, 16], got {self.kernel_width_px}")
            check(self.beta > 0, "beta", f"must be positive, got {self.beta}")

    def configure(self, ctx: ChainContext) -> None:
        p = self.params
        header = ctx.header
        _require(header.trajectory == "radial", self.name,
                 f"only radial trajectories, header has {header.trajectory!r}")
        kw = {"n_iter": p.n_iter, "kernel_width_px": p.kernel_width_px, "beta": p.beta}
        ctx.dcf_pattern = [
            pipe_menon_dcf(ctx.trajectory(ctx.segment_profiles(s)), ctx.shape, **kw) for s in range(header.acceleration)
        ]
        ctx.dcf_full = pipe_menon_dcf(ctx.trajectory(np.arange(header.n_profiles)), ctx.shape, **kw)

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        frame.outputs["dcf"] = ctx.dcf_pattern[frame.segment]


class _PlannedStage(Stage):
    """Shared configure checks and one AdjointPlan per undersampling pattern."""

    def _plans(self, ctx: ChainContext, n_trans: int) -> list[AdjointPlan]:
        p = self.params
        return [
            AdjointPlan(ctx.trajectory(ctx.segment_profiles(s)), ctx.shape, n_trans=n_trans, eps=p.eps,
                        nthreads=p.nthreads, upsampfac=p.upsampfac, fftw=p.fftw,
                        maxbatchsize=p.maxbatchsize)
            for s in range(ctx.header.acceleration)
        ]

    def _check_ready(self, ctx: ChainContext) -> None:
        _require(ctx.forward_order, self.name, "needs readout_reversal earlier in the chain")
        _require(ctx.dcf_pattern is not None, self.name, "needs density_compensation earlier in the chain")
        _require(ctx.dcf_pattern[0].shape[-1] == ctx.n_samples, self.name,
                 "density_compensation ran on a different readout length (put it after readout_oversampling)")

    @staticmethod
    def _check_frame(frame: Frame, ctx: ChainContext, k: np.ndarray) -> None:
        expected = ctx.segment_profiles(frame.segment)
        if not np.array_equal(frame.profiles, expected):
            raise ValueError(
                f"frame {frame.frame} of plane {frame.plane} holds profiles {frame.profiles[:3]}..., "
                f"pattern {frame.segment} expects {expected[:3]}..."
            )
        if k.shape[-1] != ctx.n_samples:
            raise ValueError(f"frame readouts have {k.shape[-1]} samples, the chain expects {ctx.n_samples}")


def _nufft_params(eps: float, nthreads: int, upsampfac: float, fftw: str, maxbatchsize: int) -> None:
    check(1e-6 <= eps <= 0.1, "eps", f"must be in [1e-6, 0.1] for float32 transforms, got {eps}")
    check(0 <= nthreads <= 64, "nthreads", f"must be in [0, 64], got {nthreads}")
    check(upsampfac in (1.25, 2.0), "upsampfac", f"must be 1.25 or 2.0, got {upsampfac}")
    check(fftw in FFTW_PLANNING, "fftw", f"must be one of {sorted(FFTW_PLANNING)}, got {fftw!r}")
    check(0 <= maxbatchsize <= 64, "maxbatchsize", f"must be in [0, 64], got {maxbatchsize}")


@register_stage("anatomical_image")
class AnatomicalImage(_PlannedStage):
    """Sliding-window image of one echo: the last ``acceleration`` frames, full-frame density weights,
    adjoint NUFFT per coil, sum of squares over coils (Zijlstra et al. 2019, Methods)."""

    @dataclass(frozen=True)
    class Params:
        echo: int = param(0, "0-based echo with anatomical contrast")
        eps: float = param(1e-3, "finufft precision")
        nthreads: int = param(1, "finufft threads")
        upsampfac: float = param(2.0, "finufft grid upsampling (2.0 or 1.25)")
        fftw: str = param("measure", "FFTW planning: 'estimate', 'measure' or 'patient'")
        maxbatchsize: int = param(0, "finufft transforms per spread / FFT batch (0: finufft decides)")
        emit_partial: bool = param(False, "publish before the window holds every pattern")
        publish: bool = param(True, "add the image to the frame's published images")
        share_pc_transform: bool = param(True, "grid in phase_correlation's execute when its finufft options match")

        def __post_init__(self) -> None:
            check(self.echo >= 0, "echo", f"must be >= 0, got {self.echo}")
            _nufft_params(self.eps, self.nthreads, self.upsampfac, self.fftw, self.maxbatchsize)

    def configure(self, ctx: ChainContext) -> None:
        self._check_ready(ctx)
        header = ctx.header
        _require(self.params.echo < header.n_echoes, self.name,
                 f"echo {self.params.echo} but the header has {header.n_echoes} echoes")
        self._plans_ = self._plans(ctx, header.n_coils)
        self._weights = [ctx.dcf_full[ctx.segment_profiles(s)] for s in range(header.acceleration)]
        shape = (header.acceleration, header.n_coils, *ctx.shape)
        self._window = {pl: np.zeros(shape, np.complex64) for pl in range(len(header.planes))}
        self._sum = {pl: np.zeros(shape[1:], np.complex64) for pl in range(len(header.planes))}
        self._filled = {pl: np.zeros(header.acceleration, bool) for pl in range(len(header.planes))}
        self._rows: np.ndarray | None = None
        self._pending: Frame | None = None
        if self.params.share_pc_transform:
            ctx.adjoint_rider = self

    @property
    def n_coils(self) -> int:
        return self._window[0].shape[1]

    def ride_in(self, rows: np.ndarray) -> None:
        """Called by phase_correlation's configure: from now on ``process`` only writes this frame's weighted
        segment to ``rows: (n_coils, P * n_samples)`` complex64 (part of its batch) and :meth:`finish` takes
        the coil images of that batch; one ``execute`` of 10 transforms costs far less than 8 plus 2."""
        self._rows = rows

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        k = working_kspace(frame)
        self._check_frame(frame, ctx, k)
        seg = frame.segment
        if self._rows is not None:
            np.multiply(k[self.params.echo], self._weights[seg], out=self._rows.reshape(k.shape[1:]))
            self._pending = frame
            return
        self._accumulate(frame, self._plans_[seg](k[self.params.echo] * self._weights[seg]))

    def finish(self, frame: Frame, coil_images: np.ndarray) -> None:
        """The ridden transform's result ``coil_images: (n_coils, ny, nx)`` complex64 for ``frame``."""
        if self._pending is frame:  # not when this stage failed on the frame
            self._pending = None
            self._accumulate(frame, coil_images)

    def _accumulate(self, frame: Frame, new: np.ndarray) -> None:
        seg, pl = frame.segment, frame.plane
        window, total = self._window[pl], self._sum[pl]
        if seg == 0:
            window[seg] = new
            np.sum(window, axis=0, out=total)  # refresh once per window against float32 drift
        else:
            total -= window[seg]  # in place: no (n_coils, ny, nx) temporary
            total += new
            window[seg] = new
        self._filled[pl][seg] = True
        if self.params.emit_partial or self._filled[pl].all():
            img = coil_combine_sos(total, axis=0)
            frame.outputs["anatomical"] = img
            if self.params.publish:
                frame.outputs.setdefault("images", []).append(_image(frame, "anatomical", img))


@register_stage("phase_correlation")
class PhaseCorrelation(_PlannedStage):
    """Per-echo phase correlation against the plane's template subset, density-weighted adjoint NUFFT of
    all echoes x coils in one batched call, sum of squares over coils."""

    @dataclass(frozen=True)
    class Params:
        eps: float = param(1e-3, "finufft precision")
        nthreads: int = param(1, "finufft threads")
        upsampfac: float = param(2.0, "finufft grid upsampling (2.0 or 1.25)")
        fftw: str = param("measure", "FFTW planning: 'estimate', 'measure' or 'patient'")
        maxbatchsize: int = param(0, "finufft transforms per spread / FFT batch (0: finufft decides)")
        motion_compensation: bool = param(False, "undo the tracked devices' mean motion within the frame")

        def __post_init__(self) -> None:
            _nufft_params(self.eps, self.nthreads, self.upsampfac, self.fftw, self.maxbatchsize)

    def configure(self, ctx: ChainContext) -> None:
        self._check_ready(ctx)
        header = ctx.header
        _require(bool(ctx.templates), self.name, "no template configured (the chain's [template] section)")
        # Per pattern: 2 pi k * tau (cycles/pixel x s) of every sample, for the motion compensation.
        p_frame = header.profiles_per_frame
        tau_s = (np.arange(p_frame) - (p_frame - 1) / 2) * header.tr_ms / 1000
        self._k_tau = [
            (2 * np.pi * ctx.trajectory(ctx.segment_profiles(s)) * tau_s[:, None, None]).astype(np.float32)
            for s in range(header.acceleration)
        ]
        n_pc = header.n_echoes * header.n_coils
        rider = ctx.adjoint_rider
        keys = ("eps", "nthreads", "upsampfac", "fftw", "maxbatchsize")
        if rider is not None and any(getattr(self.params, key) != getattr(rider.params, key) for key in keys):
            rider = None  # different finufft options: it runs its own transforms
        self._rider = rider
        n_rows = n_pc + (rider.n_coils if rider is not None else 0)
        self._plans_ = self._plans(ctx, n_rows)
        self._batch = np.zeros((n_rows, header.profiles_per_frame * ctx.n_samples), np.complex64)
        if rider is not None:
            rider.ride_in(self._batch[n_pc:])
        self._templates: dict[int, list[np.ndarray]] = {}
        for plane, template in ctx.templates.items():
            raw = np.asarray(template.kspace)
            expect = (header.n_echoes, header.n_profiles, header.n_samples)
            _require(raw.shape == expect, self.name, f"template of plane {plane} is {raw.shape}, header needs {expect}")
            full = ctx.transform_samples(raw.astype(np.complex64))
            self._templates[plane] = [
                np.ascontiguousarray(full[:, ctx.segment_profiles(s)]) for s in range(header.acceleration)
            ]
        missing = set(range(len(header.planes))) - set(self._templates)
        _require(not missing, self.name, f"no template for planes {sorted(missing)}")
        ctx.pc_templates = self._templates

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        k = working_kspace(frame)
        self._check_frame(frame, ctx, k)
        seg = frame.segment
        velocity = ctx.motion_hint_mm_s if self.params.motion_compensation else None
        if velocity is not None:
            # Shift every profile back to the frame's mid-time: S_j e^{+2 pi i k . v tau_j}.
            geometry = ctx.header.planes[frame.plane]
            v_px = np.array([geometry.read_dir, geometry.phase_dir]) @ velocity / np.array(ctx.header.pixel_mm)
            k = k * np.exp(1j * (self._k_tau[seg] @ v_px.astype(np.float32))).astype(np.complex64)
            frame.outputs["motion_compensation_mm_s"] = velocity
        m = phase_correlate(k, self._templates[frame.plane][seg])
        e, c = m.shape[:2]
        np.multiply(m, ctx.dcf_pattern[seg], out=self._batch[: e * c].reshape(m.shape))
        images = self._plans_[seg](self._batch)
        frame.outputs["pc_images"] = coil_combine_sos(images[: e * c].reshape(e, c, *ctx.shape), axis=1)
        if self._rider is not None:
            self._rider.finish(frame, images[e * c:])


@register_stage("echo_product")
class EchoProduct(Stage):
    """Pixel-wise product of the PC images of the configured echoes."""

    @dataclass(frozen=True)
    class Params:
        echoes: tuple[int, ...] = param((), "0-based echoes to multiply; empty: all")
        publish: bool = param(False, "publish the product as a 'pc' image")

        def __post_init__(self) -> None:
            check(all(e >= 0 for e in self.echoes), "echoes", f"must be >= 0, got {self.echoes}")
            check(len(set(self.echoes)) == len(self.echoes), "echoes", f"repeats an echo: {self.echoes}")

    def configure(self, ctx: ChainContext) -> None:
        _require("phase_correlation" in ctx.configured, self.name, "needs phase_correlation earlier in the chain")
        bad = [e for e in self.params.echoes if e >= ctx.header.n_echoes]
        _require(not bad, self.name, f"echoes {bad} but the header has {ctx.header.n_echoes} echoes")

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        product = echo_product(frame.outputs["pc_images"], self.params.echoes or None)
        frame.outputs["pc_product"] = product
        if self.params.publish:
            frame.outputs.setdefault("images", []).append(_image(frame, "pc", product))
