"""Tracking stages: candidate detection, sub-pixel refinement and the multi-device tracker.

Outputs they leave in ``frame.outputs``:

- ``"candidates"``: :class:`~smarttrack.pipelines.peaks.Candidates` in pixel (row, col) of the PC product.
- ``"candidates_mm"``: (K, 2) float64 candidate (u, v) mm in the frame's plane.
- ``"candidate_neighbourhood_px"``: int, the side of the square a candidate is the maximum of.
- ``"poses"``: tuple of protocol ``DevicePose``, one per device once the tracker is initialized.
- ``"motion_hint_mm_s"``: (3,) float64 mean scanner-frame velocity of the devices tracking in this frame, or
  None; ``phase_correlation`` of the next frame reads it (``frame.previous``) to undo that motion.
- ``"events"``: list of protocol ``Event`` (track lost / re-acquired, initialization).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from smarttrack.protocol.messages import DevicePose, DeviceState, Level, SequenceHeader

from .checkpoints import WRITER, checkpoint_path, write_checkpoint
from .frame import Frame
from .peaks import Candidates, find_candidates, refine_peak
from .refinement import StencilPhasors, refine_with_cancellation
from .registry import ChainContext, Stage, check, event, param, register_stage
from .tracking import Tracker, TrackerSettings, assign, assignment_cost, motion_coupling, usable_covariances

__all__ = [
    "CandidateDetection",
    "PeakRefinement",
    "TrackerStage",
    "checkpoint_path",
    "pixels_to_plane_mm",
    "write_checkpoint",
]


def _read_only(a: np.ndarray) -> np.ndarray:
    """``a``, no longer writeable (a memo shared by frames; the tracker may then key on its identity)."""
    a.setflags(write=False)
    return a


def pixels_to_plane_mm(header: SequenceHeader, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Image pixel indices (row along phase, col along read; sub-pixel allowed) to (K, 2) (u, v) mm."""
    nx, ny = header.matrix
    du, dv = header.pixel_mm
    return np.stack([(np.asarray(cols) - nx // 2) * du, (np.asarray(rows) - ny // 2) * dv], axis=-1)


@register_stage("candidate_detection")
class CandidateDetection(Stage):
    """Local maxima of the PC product in a square neighbourhood above a noise threshold, strongest first."""

    consumes = ("pc_product",)
    produces = ("candidates", "candidates_mm", "candidate_neighbourhood_px")

    @dataclass(frozen=True)
    class Params:
        n_max: int = param(50, "keep at most this many candidates")
        neighbourhood_px: int = param(7, "side of the square a candidate must be the maximum of (odd)")
        threshold_std: float = param(1.0, "minimum value in image standard deviations")

        def __post_init__(self) -> None:
            check(1 <= self.n_max <= 10000, "n_max", f"must be in [1, 10000], got {self.n_max}")
            check(
                self.neighbourhood_px >= 1 and self.neighbourhood_px % 2 == 1,
                "neighbourhood_px",
                f"must be a positive odd number, got {self.neighbourhood_px}",
            )
            check(self.threshold_std >= 0, "threshold_std", f"must be >= 0, got {self.threshold_std}")

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        p = self.params
        cands = find_candidates(frame.outputs["pc_product"], p.n_max, p.neighbourhood_px, p.threshold_std)
        frame.outputs["candidates"] = cands
        frame.outputs["candidates_mm"] = pixels_to_plane_mm(ctx.header, cands.rows, cands.cols)
        frame.outputs["candidate_neighbourhood_px"] = p.neighbourhood_px


@register_stage("peak_refinement")
class PeakRefinement(Stage):
    """Sub-pixel candidate positions: a 3-point fit along each image axis, and with ``"cancellation"`` the
    strongest ``n_devices + n_extra`` candidates re-fitted each from its own PC with the others' signal
    subtracted (:mod:`~smarttrack.pipelines.refinement`), which removes the peak shifts several devices
    cause one another."""

    consumes = ("pc_product", "candidates")
    consumes_when = (("method", "cancellation", ("kspace", "pattern", "pc_template", "pc_product_echoes")),)
    produces = ("candidates", "candidates_mm")

    @dataclass(frozen=True)
    class Params:
        method: str = param("gaussian", "'gaussian' / 'parabola' 3-point fit, or 'cancellation'")
        n_iter: int = param(2, "cancellation passes")
        n_extra: int = param(0, "candidates beyond n_devices that the cancellation models")

        def __post_init__(self) -> None:
            check(
                self.method in ("gaussian", "parabola", "cancellation"),
                "method",
                f"must be 'gaussian', 'parabola' or 'cancellation', got {self.method!r}",
            )
            check(1 <= self.n_iter <= 10, "n_iter", f"must be in [1, 10], got {self.n_iter}")
            check(0 <= self.n_extra <= 20, "n_extra", f"must be in [0, 20], got {self.n_extra}")

    def configure(self, ctx: ChainContext) -> None:
        self._n_model = ctx.n_devices + self.params.n_extra

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        p = self.params
        fit = "gaussian" if p.method == "cancellation" else p.method
        cands = refine_peak(frame.outputs["pc_product"], frame.outputs["candidates"], fit)
        if p.method == "cancellation" and len(cands):
            n = min(self._n_model, len(cands))
            nx, ny = ctx.header.matrix
            start = np.stack([cands.cols[:n] - nx // 2, cands.rows[:n] - ny // 2], axis=-1)
            pattern = frame.outputs["pattern"]
            k = frame.outputs["kspace"]
            e, c = k.shape[:2]
            # One k for all echoes: the first echo group's (other groups differ by a fraction of a sample
            # along each spoke, far below what moves a stencil phasor).
            group = pattern.groups[0]
            stencil = pattern.memo("cancellation_stencil", lambda: StencilPhasors(group.k))
            refined = refine_with_cancellation(
                k.reshape(e, c, -1),
                frame.outputs["pc_template"].reshape(e, -1),
                group.dcf.reshape(-1),
                stencil,
                start,
                frame.outputs["pc_product_echoes"],  # the echoes the product, and so the peaks, came from
                p.n_iter,
            )
            # A fit that wanders off its peak (a weak or false candidate) keeps the 3-point position.
            keep = np.linalg.norm(refined - start, axis=-1) <= 1.0
            refined[~keep] = start[~keep]
            cols, rows = cands.cols.copy(), cands.rows.copy()
            cols[:n] = refined[:, 0] + nx // 2
            rows[:n] = refined[:, 1] + ny // 2
            cands = Candidates(rows, cols, cands.values)
        frame.outputs["candidates"] = cands
        frame.outputs["candidates_mm"] = pixels_to_plane_mm(ctx.header, cands.rows, cands.cols)


@register_stage("tracker")
class TrackerStage(Stage):
    """Kalman tracking of ``n_devices`` devices in scanner coordinates with Hungarian assignment.

    Initialized from the PC products of the first ``init_frames`` frames of a plane summed (the paper:
    the first fully sampled frame), taking the ``n_devices`` strongest local maxima.
    """

    consumes = ("pc_product", "candidates", "candidates_mm", "candidate_neighbourhood_px")
    consumes_when = (
        ("motion_coupling", True, ("pattern",)),
        # Each refined candidate's inverse Fisher (ml_refinement with noise_estimation before it).
        ("measurement_noise", "fisher", ("candidates_cov_mm2",)),
    )
    # the motion phase_correlation undid, when it did; whether the candidates passed a test against the noise
    consumes_optional = ("motion_compensation_mm_s", "candidates_vetted")
    # The devices' mean velocity, for phase_correlation's motion compensation of the next frame.
    produces = ("poses", "motion_hint_mm_s", "events")

    @dataclass(frozen=True)
    class Params(TrackerSettings):
        """The tracker's own settings (:class:`~smarttrack.pipelines.tracking.TrackerSettings`) and these."""

        init_frames: int = param(
            1,
            "frames summed for initialization; 0: one fully sampled frame (acceleration, "
            "the paper); 1 measured: moving devices do not smear",
        )
        init_search_mm: float = param(20.0, "init positions snap to the last init frame's candidates within (mm)")
        motion_coupling: bool = param(True, "model the PC peak's velocity-dependent offset within a frame")
        measurement_noise: str = param(
            "fixed",
            "'fixed': meas_std_mm for every candidate; 'fisher': each candidate's candidates_cov_mm2 "
            "(ml_refinement), meas_std_mm where it has none",
        )
        resume_max_gap_s: float = param(
            30.0,
            "a checkpoint of the same measurement at most this old (wall s) is "
            "resumed by a new pipeline (changed header, restarted server)",
        )

        resume_velocity_max_gap_s: float = param(
            0.5,
            "over a longer resume gap (s) the checkpoint's velocities are forgotten: zero, with "
            "init_vel_std_mm_s (a 1.7 s restart across a breathing reversal otherwise lost 3 of 5 tracks)",
        )

        def __post_init__(self) -> None:
            super().__post_init__()
            check(
                self.resume_velocity_max_gap_s >= 0,
                "resume_velocity_max_gap_s",
                f"must be >= 0, got {self.resume_velocity_max_gap_s}",
            )
            check(self.resume_max_gap_s >= 0, "resume_max_gap_s", f"must be >= 0, got {self.resume_max_gap_s}")
            check(self.init_frames >= 0, "init_frames", f"must be >= 0, got {self.init_frames}")
            check(self.init_search_mm >= 0, "init_search_mm", f"must be >= 0, got {self.init_search_mm}")
            check(
                self.measurement_noise in ("fixed", "fisher"),
                "measurement_noise",
                f"must be 'fixed' or 'fisher', got {self.measurement_noise!r}",
            )

    def configure(self, ctx: ChainContext) -> None:
        p = self.params
        header = ctx.header
        self.tracker = Tracker(
            p,
            ctx.n_devices,
            float(np.mean(header.pixel_mm)),
            fov_mm=header.fov_mm,
            slice_thickness_mm=header.slice_thickness_mm,
        )
        self._init_frames = p.init_frames or header.acceleration
        self._init_sum: dict[int, np.ndarray] = {}
        self._init_count: dict[int, int] = {}
        self._init_uv: dict[int, np.ndarray] = {}  # per plane: its prescribed centre in the summed frames' (u, v)
        self._motion_coupling = p.motion_coupling
        self._fisher = p.measurement_noise == "fisher"
        self._state_path = checkpoint_path(ctx.state_dir, header.measurement_uid) if ctx.state_dir else None
        self._checkpoint_failed = False
        # Read at the first frame, not here: a pipeline configured while another one of the same measurement
        # still processes its frames (a bridged header change) resumes that one's latest state.
        self._resume: dict | None = None
        self._resume_pending = self._state_path is not None

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        header = ctx.header
        # The frame's own plane: a plane the scanner moved between frames maps its in-plane positions from
        # where it now is, so the tracks (in scanner mm) stay where the device is.
        geometry = frame.geometry
        events = frame.outputs.setdefault("events", [])
        if self._resume_pending and self._state_path is not None:
            self._resume_pending = False
            if not self.tracker.initialized:
                self._resume = self._load_checkpoint(self._state_path, header)
        if not self.tracker.initialized and self._resume is not None:
            data, self._resume = self._resume, None
            try:
                self._resume_from(data, frame, events)
            except (KeyError, TypeError, ValueError) as exc:
                # A checkpoint of another version or a damaged one: track afresh, and say so.
                self.tracker.tracks = []
                events.append(
                    event(
                        Level.WARNING,
                        "checkpoint_failed",
                        f"tracker state not resumed: {type(exc).__name__}: {exc}",
                        frame=frame.frame,
                        plane=frame.plane,
                    )
                )
        if not self.tracker.initialized:
            self._accumulate(frame, ctx, events)
            if not self.tracker.initialized:
                frame.outputs["poses"] = ()
                return
        else:
            cands: Candidates = frame.outputs["candidates"]
            coupling = None
            if self._motion_coupling:
                # Where the PC peak of a moving device lands depends on the frame's spokes and their TRs.
                pattern = frame.outputs["pattern"]
                coupling = pattern.memo(
                    "motion_coupling", lambda: _read_only(motion_coupling(pattern.angles_rad, pattern.tau_s))
                )
            measured = frame.outputs["candidates_mm"]
            v_comp = frame.outputs.get("motion_compensation_mm_s")
            if v_comp is not None and coupling is not None:
                # The PC removed v_comp's motion: the peak sits at R p + B R (v - v_comp).
                rows = self.tracker.plane_rows(geometry)
                measured = measured + coupling @ (rows @ v_comp)
            # NaN rows (candidates ml_refinement left unrefined) take meas_std_mm in the tracker.
            cov = frame.outputs["candidates_cov_mm2"] if self._fisher else None
            if cov is not None:
                self._report_unusable_covariances(cov, frame, events)
            steps = self.tracker.step(frame.time_s, geometry, measured, cands.values, coupling, cov)
            for e in steps:
                level = Level.INFO if e.code in ("track_reacquired", "track_in_slab") else Level.WARNING
                where = {} if e.track_id is None else {"device": e.track_id}
                events.append(
                    event(level, e.code, e.message, **where, **e.context, frame=frame.frame, plane=frame.plane)
                )
        tracks = self.tracker.tracks
        # One array op per quantity for all devices, from the tracker's stack (row i: track i).
        x = self.tracker.states()
        moving = [i for i, t in enumerate(tracks) if t.state == DeviceState.TRACKING]
        # np.mean's sum and division, without its dispatch
        frame.outputs["motion_hint_mm_s"] = x[moving, 3:].sum(axis=0) / len(moving) if moving else None
        position = x[:, :3].tolist()
        plane_mm = self.tracker.to_plane_mm(x[:, :3], geometry).tolist()
        velocity = x[:, 3:].tolist()
        sd = self.tracker.position_sds_mm(frame.time_s).tolist()
        frame.outputs["poses"] = tuple(
            DevicePose(
                id=t.id,
                position_mm=tuple(position[i]),
                plane_mm=tuple(plane_mm[i]),
                velocity_mm_s=tuple(velocity[i]),
                score=float(t.score),
                state=t.state,
                position_sd_mm=tuple(sd[i]),
            )
            for i, t in enumerate(tracks)
        )
        if self._state_path is not None:
            self._save_checkpoint(self._state_path, ctx.header, frame, events)

    @staticmethod
    def _report_unusable_covariances(cov: np.ndarray, frame: Frame, events: list) -> None:
        """Finite covariances that are not positive definite are a refinement's fault: named, not silent."""
        bad = np.flatnonzero(np.isfinite(cov).all(axis=(1, 2)) & ~usable_covariances(cov))
        if bad.size:
            events.append(
                event(
                    Level.WARNING,
                    "covariance_not_positive_definite",
                    f"candidates {bad.tolist()}: measurement covariance not positive definite; "
                    "the tracker takes meas_std_mm for them",
                    candidates=",".join(map(str, bad.tolist())),
                    frame=frame.frame,
                    plane=frame.plane,
                )
            )

    def _load_checkpoint(self, path: Path, header: SequenceHeader) -> dict | None:
        WRITER.flush(path)  # a previous session of this process may still be writing it
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return None  # a torn or foreign file: start afresh (writes are atomic, so it is not ours)
        age_s = (time.time_ns() - int(data.get("wall_ns", 0))) / 1e9
        if (
            data.get("measurement_uid") != header.measurement_uid
            or not 0 <= age_s <= self.params.resume_max_gap_s
            or data.get("tracker", {}).get("n_devices") != self.tracker.n_devices
        ):
            return None
        data["age_s"] = age_s
        return data

    def _resume_from(self, data: dict, frame: Frame, events: list) -> None:
        """Continue the checkpointed tracker: its devices, ids and covariances, grown over the gap."""
        last_s = float(data["time_s"])
        gap_s = frame.time_s - last_s
        shift_s = 0.0
        if gap_s < 0:
            # Frame times restarted (a new time base): the gap is the wall time since the checkpoint.
            shift_s = frame.time_s - float(data["age_s"]) - last_s
            gap_s = float(data["age_s"])
        self.tracker.restore(data["tracker"], shift_s)
        forget = gap_s > self.params.resume_velocity_max_gap_s
        if forget:
            self.tracker.forget_velocities(frame.time_s)
        ids = ",".join(str(t.id) for t in self.tracker.tracks)
        events.append(
            event(
                Level.INFO,
                "tracking_resumed",
                f"{len(self.tracker.tracks)} devices resumed from the state of {gap_s:.2f} s before"
                + (", velocities forgotten" if forget else ""),
                gap_s=float(gap_s),
                velocities_forgotten=forget,
                ids=ids,
                frame=frame.frame,
                plane=frame.plane,
            )
        )

    def _save_checkpoint(self, path: Path, header: SequenceHeader, frame: Frame, events: list) -> None:
        if not self.tracker.initialized:
            return
        data = {
            "measurement_uid": header.measurement_uid,
            "wall_ns": time.time_ns(),
            "time_s": float(self.tracker.last_time_s),
            "tracker": self.tracker.to_dict(),
        }
        WRITER.submit(path, data)  # written on the writer's thread: no file I/O before the pose goes out
        exc = WRITER.take_error(path)  # an earlier frame's write that failed
        if exc is not None:
            if not self._checkpoint_failed:  # once: every later frame would say the same
                events.append(
                    event(
                        Level.WARNING,
                        "checkpoint_failed",
                        f"tracker state not saved: {exc}",
                        frame=frame.frame,
                        plane=frame.plane,
                    )
                )
            self._checkpoint_failed = True

    def _accumulate(self, frame: Frame, ctx: ChainContext, events: list) -> None:
        pl = frame.plane
        product = frame.outputs["pc_product"]
        # The sum is in pixels of the plane: a plane moved in-plane during the initialization would smear it,
        # so the sum starts again from the moved plane (a through-plane move keeps the pixels).
        uv = np.asarray(frame.geometry.to_plane_mm(np.asarray(ctx.header.planes[pl].position_mm)))
        if pl in self._init_sum and not np.allclose(self._init_uv.get(pl, uv), uv, atol=1e-3):
            del self._init_sum[pl]
        self._init_uv[pl] = uv
        if pl not in self._init_sum:
            self._init_sum[pl] = np.zeros_like(product, dtype=np.float64)
            self._init_count[pl] = 0
        self._init_sum[pl] += product
        self._init_count[pl] += 1
        if self._init_count[pl] < self._init_frames:
            return
        summed = self._init_sum[pl]
        n = ctx.n_devices
        cands = refine_peak(
            summed,
            find_candidates(
                summed, n_max=n, neighbourhood_px=frame.outputs["candidate_neighbourhood_px"], threshold_std=0.0
            ),
        )

        def incomplete(message: str) -> None:  # keep accumulating over the next frames
            events.append(event(Level.WARNING, "init_incomplete", message, frame=frame.frame, plane=pl))

        if len(cands) < n:
            incomplete(f"found {len(cands)} of {n} devices")  # not enough peaks yet
            return
        geometry = frame.geometry
        plane_mm = pixels_to_plane_mm(ctx.header, cands.rows, cands.cols)
        scores = cands.values / self._init_count[pl]
        # The sum says which devices there are; moving devices are where this frame's candidates put them.
        latest_mm, latest = frame.outputs["candidates_mm"], frame.outputs["candidates"]
        matched: dict[int, int] = {}
        if len(latest):
            cost = assignment_cost(plane_mm / self.tracker.pixel_mm, latest_mm / self.tracker.pixel_mm, latest.values)
            near = np.linalg.norm(plane_mm[:, None] - latest_mm[None], axis=-1) <= self.params.init_search_mm
            matched = assign(cost, near)
            for i, j in matched.items():
                plane_mm[i] = latest_mm[j]
                scores[i] = latest.values[j]
        supported: np.ndarray | None = None
        if frame.outputs.get("candidates_vetted"):
            # The candidates passed a test against the noise: a peak of the sum that none of them supports is
            # not known to be a device (on noise alone every peak is one). None supported: no track starts;
            # some: the others start lost, to be re-acquired on a candidate that passes.
            supported = np.zeros(n, bool)
            supported[list(matched)] = True
            if not supported.any():
                incomplete(f"0 of {n} devices supported by candidates that passed the noise test")
                return
        self.tracker.initialize(geometry.to_scanner_mm(plane_mm), scores, frame.time_s, supported)
        message = f"{n} devices from {self._init_count[pl]} frames of plane {pl}"
        if supported is not None and not supported.all():
            message += f", {int(supported.sum())} supported by this frame's tested candidates (the others lost)"
        events.append(event(Level.INFO, "tracking_initialized", message, frame=frame.frame, plane=pl))
