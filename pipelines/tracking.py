"""Device tracking: a constant-velocity Kalman track per device, Hungarian assignment, loss and re-acquisition.

Zijlstra et al. 2019, Appendix A: a linear (position + velocity) Kalman filter per device, measurements
from the PC image's local maxima, the assignment cost ``(distance + 1) / PC`` solved with the Hungarian
method. Tracks live in scanner coordinates (mm, 3D) so that a coronal frame updates (x, z) and a sagittal
frame (y, z) of the same track: the measurement matrix of a frame is its plane's (read_dir, phase_dir).

The paper's noise settings (position 1 dt px, velocity 10 dt px/s, measurement 0.5 px standard deviation)
lag behind accelerating motion; the default model here is the discrete white-noise-acceleration model
(``accel_std_mm_s2``), which with sub-pixel measurements follows 40 mm/s back-and-forth motion.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np
from filterpy.common import Q_discrete_white_noise
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from smarttrack.protocol.messages import DeviceState, PlaneGeometry

from . import kalman
from .registry import check, param

__all__ = [
    "MOTION_MODELS",
    "ImmEstimator",
    "ImmModel",
    "KalmanEstimator",
    "MotionModel",
    "PaperModel",
    "Track",
    "TrackEvent",
    "Tracker",
    "TrackerSettings",
    "assign",
    "constellation_jump",
    "WhiteNoiseAcceleration",
    "assignment_cost",
    "gaussian_log_likelihood",
    "innovation_stats",
    "measurement_covariances",
    "usable_covariances",
    "measurement_matrix",
    "motion_coupling",
    "motion_model",
    "register_motion_model",
]

_FORBIDDEN = 1e12  # cost of a gated-out pair: never chosen over a real one
_MISS = 1e6  # cost of leaving a track unassigned in the identity check: above any gated pair, below forbidden


def _norm(d: np.ndarray) -> np.ndarray:
    """Euclidean norms along the last axis (``np.linalg.norm(d, axis=-1)``, without its dispatch)."""
    return np.sqrt((d * d).sum(axis=-1))


@functools.lru_cache(maxsize=16)
def _miss_block(n: int) -> np.ndarray:
    """(n, n) cost of leaving each of n tracks unassigned in the identity check (read-only)."""
    block = np.full((n, n), _FORBIDDEN)
    np.fill_diagonal(block, _MISS)
    block.setflags(write=False)
    return block


def assignment_cost(predicted_px: np.ndarray, candidates_px: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """The paper's cost of giving candidate ``j`` to track ``i``: ``(distance_px + 1) / score``.

    Parameters
    ----------
    predicted_px : (n_tracks, 2) float
        Predicted in-plane positions (pixels).
    candidates_px : (n_candidates, 2) float
        Candidate positions (pixels), same axes.
    scores : (n_candidates,) float
        PC values, positive.

    Returns
    -------
    (n_tracks, n_candidates) float64
    """
    predicted_px = np.asarray(predicted_px, dtype=np.float64).reshape(-1, 2)
    candidates_px = np.asarray(candidates_px, dtype=np.float64).reshape(-1, 2)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if scores.shape[0] != candidates_px.shape[0]:
        raise ValueError(f"{scores.shape[0]} scores for {candidates_px.shape[0]} candidates")
    if np.any(scores <= 0):
        raise ValueError("candidate scores must be positive")
    dist = np.linalg.norm(predicted_px[:, None, :] - candidates_px[None, :, :], axis=-1)
    return (dist + 1.0) / scores[None, :]


def assign(cost: np.ndarray, allowed: np.ndarray | None = None) -> dict[int, int]:
    """Optimal one-to-one assignment of tracks (rows) to candidates (columns).

    ``allowed``: optional (n_tracks, n_candidates) bool; pairs outside it are never assigned (a track may
    stay unassigned). Returns ``{track_index: candidate_index}``.
    """
    cost = np.asarray(cost, dtype=np.float64)
    if cost.ndim != 2:
        raise ValueError(f"cost must be (n_tracks, n_candidates), got shape {cost.shape}")
    if cost.size == 0:
        return {}
    if allowed is not None and allowed.shape != cost.shape:
        raise ValueError(f"allowed mask {allowed.shape} does not match cost {cost.shape}")
    work = cost if allowed is None else np.where(allowed, cost, _FORBIDDEN)
    rows, cols = linear_sum_assignment(work)
    keep = [True] * len(rows) if allowed is None else allowed[rows, cols].tolist()
    return {r: c for r, c, k in zip(rows.tolist(), cols.tolist(), keep, strict=True) if k}


def constellation_jump(
    predicted_mm: np.ndarray, candidates_mm: np.ndarray, min_jump_mm: float, tol_mm: float
) -> tuple[np.ndarray, dict[int, int]] | None:
    """The constellation check: did the devices jump together, all by one displacement?

    A rigid jump of every device within one frame (the patient or the phantom moved; a looped recording
    starting over) lets a track's gate take in a neighbour's new position: the assignment can then follow
    the wrong devices with nothing unusual in any single track. The constellation gives it away: one
    displacement puts more of the predictions on candidates than staying put does. Each track-candidate
    difference is tried as that displacement; its support is the number of tracks with a candidate within
    ``tol_mm`` of their displaced prediction.

    Parameters
    ----------
    predicted_mm : (n, 2) float
        Predicted in-plane positions (mm) of the live tracks.
    candidates_mm : (K, 2) float
        The frame's device-like candidates (mm, same axes).
    min_jump_mm : float
        Displacements at most this long are motion the tracks follow; 0 switches the check off.
    tol_mm : float
        How close a displaced prediction must come to a candidate to support the displacement.

    Returns
    -------
    None, or ``(shift_mm (2,), {track: candidate})``
        When some displacement longer than ``min_jump_mm`` is supported by both of two tracks, or by at
        least three and half of more, and by more than the zero displacement: that displacement (the mean
        of its supporting pairs) and the pairs it supports.
    """
    pred = np.asarray(predicted_mm, dtype=np.float64).reshape(-1, 2)
    cand = np.asarray(candidates_mm, dtype=np.float64).reshape(-1, 2)
    n = len(pred)
    if min_jump_mm <= 0 or n < 2 or len(cand) < 2:
        return None
    diff = cand[None, :, :] - pred[:, None, :]  # (n, K, 2): every displacement a pair would mean
    dist = _norm(diff)
    stay = int((dist.min(axis=1) <= tol_mm).sum())
    if stay == n:  # the usual frame: no displacement can be supported by more than every track
        return None
    shifts = diff.reshape(-1, 2)[dist.reshape(-1) > min_jump_mm]
    if not len(shifts):
        return None
    off = _norm(diff[None] - shifts[:, None, None, :])  # (M, n, K)
    support = (off.min(axis=2) <= tol_mm).sum(axis=1)
    best = int(np.argmax(support))
    # Two tracks suffice for a pair; of more, a coincidence of two is likely (neighbours' displacements).
    needed = 2 if n == 2 else max(3, math.ceil(n / 2))
    if support[best] < needed or support[best] <= stay:
        return None
    pairs = assign(off[best], off[best] <= tol_mm)
    shift = np.mean([diff[i, j] for i, j in pairs.items()], axis=0)
    return shift, pairs


@dataclass(frozen=True)
class TrackerSettings:
    """Every tunable setting of a :class:`Tracker`, with its default, help and validation (the tracker
    stage's parameters are this class plus the stage's own).

    Motion: ``model`` names a :data:`MOTION_MODELS` class; ``meas_std_mm`` is the std of one measured
    position per in-plane axis. Assignment: a candidate is only given to a track within ``gate_sigma``
    Mahalanobis distance of its predicted measurement, or within ``gate_min_mm``. Loss: after
    ``max_coast_frames`` frames without a measurement a track is ``lost``; it is re-acquired from a
    candidate not taken by a live track, at least ``min_separation_mm`` from every live track and scoring
    ``reacquire_min_score`` times the running reference score of accepted detections.
    """

    model: str = param(
        "imm", "'imm' (measured: follows manoeuvres, averages rest; make bench), 'white_noise_acceleration' or 'paper'"
    )
    accel_std_mm_s2: float = param(400.0, "white-noise acceleration std (mm/s^2; the manoeuvre model of 'imm')")
    accel_low_std_mm_s2: float = param(5.0, "acceleration std of the 'imm' model for a resting device (mm/s^2)")
    accel_mid_std_mm_s2: float = param(
        0.0,
        "acceleration std of a third 'imm' model between the resting and the manoeuvre one, for a device "
        "gliding or turning (mm/s^2; 0: two models)",
    )
    imm_switch_prob: float = param(0.05, "'imm' model switching probability per frame (to the other models, in all)")
    meas_std_mm: float = param(0.25, "measurement std per in-plane axis (mm)")
    init_pos_std_mm: float = param(2.0, "initial / re-acquisition position std (mm)")
    init_vel_std_mm_s: float = param(30.0, "initial / re-acquisition velocity std (mm/s)")
    paper_pos_std_px_s: float = param(1.0, "'paper' model: position std per second of step (px/s)")
    paper_vel_std_px_s2: float = param(10.0, "'paper' model: velocity std per second of step (px/s^2)")
    gate_sigma: float = param(4.0, "Mahalanobis gate of an assignment")
    gate_min_mm: float = param(2.0, "candidates this close to the prediction always pass the gate (mm)")
    max_coast_frames: int = param(2, "frames without a measurement before a device is lost")
    reacquire_min_score: float = param(0.25, "re-acquisition needs this fraction of the reference PC score")
    unsupported_min_score: float = param(
        0.1,
        "a coasting, re-acquired or resumed device is supported only by a candidate of this fraction of the "
        "reference PC score (spheres-chaos: noise peaks p90 0.08, devices back from coasting >= 0.22; 0: any)",
    )
    min_separation_mm: float = param(4.0, "a re-acquired device starts at least this far from the others (mm)")
    score_memory: float = param(0.9, "weight of the past in the running reference PC score, in [0, 1)")
    max_speed_mm_s: float = param(
        150.0, "divergence: a device faster than this is lost (mm/s; measured: the simulated scenarios reach 56 mm/s)"
    )
    max_accel_mm_s2: float = param(
        5000.0, "divergence: a velocity change faster than this between two supported updates is lost (mm/s^2)"
    )
    nis_window: int = param(5, "divergence: updates in the windowed innovation chi-square (NIS) test")
    nis_p: float = param(1e-6, "divergence: false-alarm probability of the windowed NIS test")
    nis_model: str = param(
        "mixture",
        "divergence: the NIS test's innovations against the 'mixture' of the IMM's filters, or against each "
        "update's 'best'-fitting filter (a device that starts to move is judged by the manoeuvre model)",
    )
    slab_margin_mm: float = param(
        10.0, "divergence: lost when farther than half the slice thickness plus this from the frame's plane (mm)"
    )
    slab_support_margin_mm: float = param(
        2.0,
        "support: a frame's candidates may update a device only while its prediction lies within half the "
        "slice thickness plus this of the frame's plane; beyond, the slab that frame excites does not hold the "
        "device, and what it detects there is something else (mm)",
    )
    constellation_jump_mm: float = param(
        5.0,
        "identity: when one displacement longer than this puts more devices on candidates than their "
        "predictions do (a rigid jump of the constellation), every identity is reset (mm; 0: off)",
    )
    constellation_accel_mm_s2: float = param(
        200.0,
        "identity: the constellation check's allowance for smooth motion over a gap: the jump must also "
        "exceed half this acceleration times the gap squared (mm/s^2)",
    )
    meas_scale_memory: float = param(
        0.0,
        "adaptive measurement noise: weight of the past in the running scale of R that makes the updates' "
        "innovations as large as their covariance says, in [0, 1) (0: off, R as given)",
    )
    meas_scale_max: float = param(25.0, "adaptive measurement noise: the largest scale of R (>= 1)")
    identity_margin: float = param(
        9.0,
        "identity is kept only when every other association is this much less "
        "likely, in -2 log likelihood (9: 90 times)",
    )

    def __post_init__(self) -> None:
        check(self.model in MOTION_MODELS, "model", f"must be one of {tuple(MOTION_MODELS)}, got {self.model!r}")
        check(0 < self.imm_switch_prob < 0.5, "imm_switch_prob", f"must be in (0, 0.5), got {self.imm_switch_prob}")
        for key in (
            "accel_std_mm_s2",
            "accel_low_std_mm_s2",
            "meas_std_mm",
            "init_pos_std_mm",
            "init_vel_std_mm_s",
            "paper_pos_std_px_s",
            "paper_vel_std_px_s2",
            "gate_sigma",
        ):
            check(getattr(self, key) > 0, key, f"must be positive, got {getattr(self, key)}")
        for key in ("gate_min_mm", "max_coast_frames", "reacquire_min_score", "min_separation_mm"):
            check(getattr(self, key) >= 0, key, f"must be >= 0, got {getattr(self, key)}")
        check(
            0 <= self.unsupported_min_score <= 1,
            "unsupported_min_score",
            f"must be in [0, 1], got {self.unsupported_min_score}",
        )
        check(0 <= self.score_memory < 1, "score_memory", f"must be in [0, 1), got {self.score_memory}")
        for key in ("max_speed_mm_s", "max_accel_mm_s2", "identity_margin"):
            check(getattr(self, key) > 0, key, f"must be positive, got {getattr(self, key)}")
        check(0 <= self.meas_scale_memory < 1, "meas_scale_memory", f"must be in [0, 1), got {self.meas_scale_memory}")
        check(self.accel_mid_std_mm_s2 >= 0, "accel_mid_std_mm_s2", f"must be >= 0, got {self.accel_mid_std_mm_s2}")
        check(self.meas_scale_max >= 1, "meas_scale_max", f"must be >= 1, got {self.meas_scale_max}")
        check(self.nis_window >= 1, "nis_window", f"must be >= 1, got {self.nis_window}")
        check(0 < self.nis_p < 0.5, "nis_p", f"must be in (0, 0.5), got {self.nis_p}")
        check(
            self.nis_model in ("mixture", "best"), "nis_model", f"must be 'mixture' or 'best', got {self.nis_model!r}"
        )
        check(self.slab_margin_mm >= 0, "slab_margin_mm", f"must be >= 0, got {self.slab_margin_mm}")
        check(
            self.slab_support_margin_mm >= 0,
            "slab_support_margin_mm",
            f"must be >= 0, got {self.slab_support_margin_mm}",
        )
        check(
            self.constellation_accel_mm_s2 >= 0,
            "constellation_accel_mm_s2",
            f"must be >= 0, got {self.constellation_accel_mm_s2}",
        )
        check(
            self.constellation_jump_mm >= 0,
            "constellation_jump_mm",
            f"must be >= 0, got {self.constellation_jump_mm}",
        )


class MotionModel:
    """How a track's state ``[x, y, z, vx, vy, vz]`` (mm, mm/s) moves and how well it is measured.

    A model is a small class registered in :data:`MOTION_MODELS` under its ``model`` setting name; it
    gives the noise of its Kalman filter(s), their switching matrix (one filter: ``[[1]]``) and builds the
    track's estimator. ``pixel_mm`` converts the settings given in pixels.
    """

    name: ClassVar[str] = ""

    def __init__(self, settings: TrackerSettings, pixel_mm: float):
        if not pixel_mm > 0:
            raise ValueError(f"pixel_mm must be positive, got {pixel_mm}")
        self.settings = settings
        self.pixel_mm = float(pixel_mm)
        # Built once: every frame uses them, and frames repeat a handful of time steps.
        self.r = np.asarray(self.measurement_noise(), dtype=np.float64)
        self.r.setflags(write=False)
        self.trans = self.switching()
        self.trans.setflags(write=False)
        self._steps: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._operators: dict[float, np.ndarray] = {}

    def transition(self, dt_s: float) -> np.ndarray:
        """(6, 6) constant-velocity state transition over ``dt_s`` seconds."""
        f = np.eye(6)
        f[:3, 3:] = dt_s * np.eye(3)
        return f

    def process_noise(self, dt_s: float) -> tuple[np.ndarray, ...]:
        """(6, 6) process noise covariance of each of the estimator's filters for a step of ``dt_s``."""
        raise NotImplementedError

    def measurement_noise(self) -> np.ndarray:
        """(2, 2) covariance of one in-plane measurement (mm^2)."""
        return np.eye(2) * self.settings.meas_std_mm**2

    def switching(self) -> np.ndarray:
        """(M, M) Markov matrix between the estimator's M filters (``[i, j]``: P(filter j next | i now))."""
        return np.ones((1, 1))

    def step(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``F`` (6, 6) and the filters' stacked ``Q`` (M, 6, 6) of a step of ``dt_s``, cached (read-only)."""
        key = round(float(dt_s), 9)
        out = self._steps.get(key)
        if out is None:
            f, q = self.transition(key), np.stack(self.process_noise(key))
            f.setflags(write=False)
            q.setflags(write=False)
            if len(self._steps) >= 64:  # a stream of ever-new gaps must not grow the cache without bound
                self._steps.clear()
            out = self._steps[key] = (f, q)
        return out

    def step_operator(self, dt_s: float) -> np.ndarray:
        """:func:`~smarttrack.pipelines.kalman.transition_operator` of :meth:`step`'s ``F`` (36, 36), cached
        with it (read-only)."""
        key = round(float(dt_s), 9)
        out = self._operators.get(key)
        if out is None:
            out = kalman.transition_operator(self.step(key)[0])
            out.setflags(write=False)
            if len(self._operators) >= 64:
                self._operators.clear()
            self._operators[key] = out
        return out

    def estimator(self, x: np.ndarray, p: np.ndarray, bank: FilterBank | None = None, row: int = 0) -> KalmanEstimator:
        """A fresh estimator: every filter at state ``x`` (6,) with covariance ``p`` (6, 6); row ``row`` of
        ``bank`` (None: a bank of its own)."""
        m = self.trans.shape[0]
        cls = KalmanEstimator if m == 1 else ImmEstimator
        xs, ps = self.filters(x, p)
        return cls(xs, ps, self.trans, self.r, bank=bank, row=row)

    def filters(self, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every filter at state ``x`` (6,) with covariance ``p`` (6, 6): ``(M, 6)``, ``(M, 6, 6)``."""
        m = self.trans.shape[0]
        xs = np.repeat(np.asarray(x, dtype=np.float64)[None], m, axis=0)
        return xs, np.repeat(np.asarray(p, dtype=np.float64)[None], m, axis=0)


MOTION_MODELS: dict[str, type[MotionModel]] = {}


def register_motion_model(cls: type[MotionModel]) -> type[MotionModel]:
    """Class decorator: make ``cls`` selectable as ``model = cls.name``."""
    MOTION_MODELS[cls.name] = cls
    return cls


def motion_model(settings: TrackerSettings, pixel_mm: float) -> MotionModel:
    """The :class:`MotionModel` that ``settings.model`` names."""
    return MOTION_MODELS[settings.model](settings, pixel_mm)


@register_motion_model
class WhiteNoiseAcceleration(MotionModel):
    """Discrete white-noise acceleration of std ``accel_std_mm_s2`` (filterpy ``Q_discrete_white_noise``)."""

    name = "white_noise_acceleration"

    def process_noise(self, dt_s: float) -> tuple[np.ndarray, ...]:
        return (_white_noise_q(round(dt_s, 9), float(self.settings.accel_std_mm_s2)),)


@register_motion_model
class PaperModel(MotionModel):
    """Zijlstra et al. 2019, Appendix A: position std ``paper_pos_std_px_s * dt`` px, velocity std
    ``paper_vel_std_px_s2 * dt`` px/s, measurement std 0.5 px."""

    name = "paper"

    def process_noise(self, dt_s: float) -> tuple[np.ndarray, ...]:
        s = self.settings
        pos = (s.paper_pos_std_px_s * dt_s * self.pixel_mm) ** 2
        vel = (s.paper_vel_std_px_s2 * dt_s * self.pixel_mm) ** 2
        return (np.diag([pos] * 3 + [vel] * 3),)

    def measurement_noise(self) -> np.ndarray:
        return np.eye(2) * (0.5 * self.pixel_mm) ** 2


@register_motion_model
class ImmModel(MotionModel):
    """An interacting-multiple-model estimator of white-noise-acceleration models: ``accel_low_std_mm_s2``
    for a device at rest or gliding, ``accel_std_mm_s2`` for manoeuvres (and with ``accel_mid_std_mm_s2`` > 0
    a third between them, for a device turning or changing its speed smoothly), leaving each model with
    probability ``imm_switch_prob`` per frame, to the others alike. It averages a resting device's noise away
    and still follows a jerk."""

    name = "imm"

    def accelerations(self) -> tuple[float, ...]:
        """The models' acceleration stds (mm/s^2), slowest first."""
        s = self.settings
        mid = (float(s.accel_mid_std_mm_s2),) if s.accel_mid_std_mm_s2 > 0 else ()
        return (float(s.accel_low_std_mm_s2), *mid, float(s.accel_std_mm_s2))

    def process_noise(self, dt_s: float) -> tuple[np.ndarray, ...]:
        return tuple(_white_noise_q(round(dt_s, 9), std) for std in self.accelerations())

    def switching(self) -> np.ndarray:
        p, m = self.settings.imm_switch_prob, len(self.accelerations())
        return np.full((m, m), p / (m - 1)) + np.eye(m) * (1 - p - p / (m - 1))


def motion_coupling(angles_rad: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
    """Where a moving device's PC peak lands relative to its mid-frame position, per unit velocity.

    Profile ``j`` (angle ``theta_j``, acquired ``tau_j`` seconds from the frame's mid-time) only encodes
    the position component along its direction ``n_j = (cos, sin)``; the PC peak is the least-squares
    intersection of the profiles' constraints, ``(sum n n^T)^-1 sum n n^T (d + v tau_j) = d + B v``.
    Profiles ordered by angle within a frame make ``B`` non-zero: at 40 mm/s over the paper's 0.1 s frame
    the peak sits ~0.5 mm off the mid-time position, across the motion.

    Parameters
    ----------
    angles_rad : (P,) float
        Profile angles of one frame (k_read = cos, k_phase = sin).
    tau_s : (P,) float
        Their acquisition times relative to the frame's mid-time.

    Returns
    -------
    (2, 2) float64 ``B`` in seconds, acting on the in-plane (u, v) velocity.
    """
    angles_rad = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    tau_s = np.asarray(tau_s, dtype=np.float64).reshape(-1)
    if angles_rad.shape != tau_s.shape or angles_rad.size < 2:
        raise ValueError(f"need angles and times of the same >= 2 profiles, got {angles_rad.shape}, {tau_s.shape}")
    n = np.stack([np.cos(angles_rad), np.sin(angles_rad)], axis=-1)
    a = n.T @ n
    if np.linalg.cond(a) > 1e6:
        raise ValueError("profiles of one frame must span more than one direction")
    return np.linalg.solve(a, (n * tau_s[:, None]).T @ n)


@functools.lru_cache(maxsize=64)
def _white_noise_q(dt_s: float, std: float) -> np.ndarray:
    # Frames repeat a handful of time steps: build each Q once. block_size=3 with order_by_dim=False
    # matches [x, y, z, vx, vy, vz].
    q = Q_discrete_white_noise(2, dt=dt_s, var=std**2, block_size=3, order_by_dim=False)
    q.setflags(write=False)
    return q


def gaussian_log_likelihood(y: np.ndarray, s: np.ndarray) -> float:
    """``log N(y; 0, S)`` of an innovation ``y`` (n,) with covariance ``S`` (n, n); ``-inf`` if S is not PD.

    filterpy computes it through ``scipy.stats.multivariate_normal`` (``filterpy.stats.logpdf``, ~0.1 ms a
    call, and the IMM needs one per model per update); for the 2-element innovation of a plane,
    ``-(y^T S^-1 y + log det(2 pi S)) / 2`` in closed form is the same number in microseconds.
    """
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    s = np.asarray(s, dtype=np.float64)
    if s.shape == (2, 2):
        det = float(s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0])
        if det <= 0:
            return -np.inf
        quad = float(s[1, 1] * y[0] ** 2 - (s[0, 1] + s[1, 0]) * y[0] * y[1] + s[0, 0] * y[1] ** 2) / det
        return -0.5 * (quad + np.log((2 * np.pi) ** 2 * det))
    sign, logdet = np.linalg.slogdet(2 * np.pi * s)
    return -0.5 * (float(y @ np.linalg.solve(s, y)) + logdet) if sign > 0 else -np.inf


def measurement_covariances(cov_mm2: np.ndarray, default: np.ndarray, n: int) -> np.ndarray:
    """Per-candidate measurement covariances ``(n, 2, 2)`` mm^2 from ``cov_mm2`` (``n`` rows of (2, 2)).

    A row that is not finite (a candidate the stage did not refine: NaN) or not positive definite takes
    ``default`` (2, 2), the model's constant: every candidate gets a covariance the filter can invert.
    """
    cov = np.array(cov_mm2, dtype=np.float64)
    if cov.shape != (n, 2, 2):
        raise ValueError(f"measurement covariances of shape {cov.shape} for {n} candidates (expected ({n}, 2, 2))")
    cov[~usable_covariances(cov)] = default
    return cov


def usable_covariances(cov_mm2: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: which of ``n`` (2, 2) covariances are finite and positive definite.

    A NaN row is unusable by design (a candidate the refinement left alone); a finite row that is not
    positive definite is a refinement's fault, which the tracker stage reports.
    """
    cov = np.asarray(cov_mm2, dtype=np.float64)
    # A NaN row compares False (numpy warns for none of these): it is unusable as a non-finite one.
    ok = np.isfinite(cov).all(axis=(1, 2))
    ok &= (cov[:, 0, 0] > 0) & (cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0] > 0)
    return ok


class FilterBank:
    """The filters of every track of a :class:`Tracker` in one stack: the only copy of them.

    ``xs (N, M, 6)``, ``ps (N, M, 6, 6)``, ``mu (N, M)``, ``likelihood (N, M)`` are the N tracks' M filters,
    ``x (N, 6)`` their mixtures' states and ``p (N, 6, 6)`` their covariances (None until asked for, after a
    step that left them out: :meth:`mixture_p`); ``good_xs``, ``good_ps``, ``good_mu``, ``good_x`` the last
    state every divergence check passed (:meth:`commit`). A track's :class:`KalmanEstimator` is a view of one
    row; the tracker's vectorised steps read and write the arrays directly, so a frame copies nothing in or out
    per track. The steps write rows in place or replace whole arrays, never an array a snapshot handed out.
    """

    def __init__(self, n: int, m: int):
        self.n, self.m = int(n), int(m)
        self.xs = np.zeros((n, m, 6))
        self.ps = np.zeros((n, m, 6, 6))
        self.mu = np.full((n, m), 1.0 / m)
        self.likelihood = np.ones((n, m))
        self.x = np.zeros((n, 6))
        self.p: np.ndarray | None = np.zeros((n, 6, 6))
        self.good_xs, self.good_ps = self.xs.copy(), self.ps.copy()
        self.good_mu, self.good_x = self.mu.copy(), self.x.copy()

    def mixture(
        self, xs: np.ndarray, ps: np.ndarray, mu: np.ndarray, cov: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The mixtures' states ``(n, 6)`` and (``cov``) covariances of filters ``xs``, ``ps``, ``mu``."""
        if self.m == 1:
            return xs[:, 0], ps[:, 0]
        if cov:
            return kalman.combine(xs, ps, mu)
        return (mu[:, None, :] @ xs)[:, 0], None  # combine's mean alone

    def set(
        self,
        rows: list[int] | slice,
        xs: np.ndarray,
        ps: np.ndarray,
        mu: np.ndarray | None = None,
        cov: bool = False,
    ) -> None:
        """New filter states of the tracks ``rows`` (a list of indices, or ``slice(None)``: all), their mixtures
        with them (``cov = False`` leaves the covariances to :meth:`mixture_p`: after a prediction that an
        update follows, or an update, they are only needed for what a caller asks)."""
        xc, pc = self.mixture(xs, ps, self.mu[rows] if mu is None else mu, cov)
        if isinstance(rows, slice):
            self.xs, self.ps, self.x, self.p = xs, ps, xc, pc
            if mu is not None:
                self.mu = mu
            return
        self.xs[rows], self.ps[rows], self.x[rows] = xs, ps, xc
        if mu is not None:
            self.mu[rows] = mu
        if self.p is not None and pc is not None:
            self.p[rows] = pc
        else:
            self.p = None

    def mixture_p(self) -> np.ndarray:
        """:attr:`p`, the mixtures' covariances ``(N, 6, 6)``, computed now if a step left them out."""
        if self.p is None:
            self.p = self.mixture(self.xs, self.ps, self.mu, cov=True)[1]
        assert self.p is not None
        return self.p

    def position_var(self) -> np.ndarray:
        """``(N, 3)`` the mixtures' position variances (the diagonal of :meth:`mixture_p`'s first block), without
        the full covariances when a step left them out."""
        if self.p is not None:
            return self.p[:, _DIAG3, _DIAG3]
        d = self.xs[:, :, :3] - self.x[:, None, :3]
        return (self.mu[:, :, None] * (self.ps[:, :, _DIAG3, _DIAG3] + d * d)).sum(axis=1)

    def commit(self, rows: list[int] | slice) -> None:
        """Remember the current state of ``rows`` as the last one every check passed (copies)."""
        self.good_xs[rows], self.good_ps[rows] = self.xs[rows], self.ps[rows]
        self.good_mu[rows], self.good_x[rows] = self.mu[rows], self.x[rows]


_DIAG3 = np.arange(3)


class KalmanEstimator:
    """A track's Kalman filter(s): ``predict(F, Q)`` then ``update(z, H)``, or ``coast()``; one row of a
    :class:`FilterBank` (the tracker's, or its own).

    ``xs (M, 6)``, ``ps (M, 6, 6)`` are the M filters' states and covariances, ``mu (M,)`` their mode
    probabilities, ``trans (M, M)`` the switching matrix, ``r (2, 2)`` the measurement noise; ``x`` / ``P``
    the track's state (the mixture; for one filter, the filter's). The steps are
    :mod:`~smarttrack.pipelines.kalman`'s, which the :class:`Tracker` also runs on all its tracks at once;
    one filter (``M = 1``) is the plain Kalman filter.
    ``likelihood (M,)`` holds each filter's likelihood of the last measurement.
    """

    def __init__(
        self,
        xs: np.ndarray,
        ps: np.ndarray,
        trans: np.ndarray,
        r: np.ndarray,
        mu: np.ndarray | None = None,
        bank: FilterBank | None = None,
        row: int = 0,
    ):
        self.trans, self.r = trans, r
        m = trans.shape[0]
        self.bank = FilterBank(1, m) if bank is None else bank
        self.row = int(row)
        self.mu = np.full(m, 1.0 / m) if mu is None else np.asarray(mu, dtype=np.float64)
        self.likelihood = np.ones(m)
        self.set_filters(np.asarray(xs, dtype=np.float64), np.asarray(ps, dtype=np.float64))

    @property
    def xs(self) -> np.ndarray:
        return self.bank.xs[self.row]

    @property
    def ps(self) -> np.ndarray:
        return self.bank.ps[self.row]

    @property
    def mu(self) -> np.ndarray:
        return self.bank.mu[self.row]

    @mu.setter
    def mu(self, mu: np.ndarray) -> None:
        self.bank.mu[self.row] = mu

    @property
    def likelihood(self) -> np.ndarray:
        return self.bank.likelihood[self.row]

    @likelihood.setter
    def likelihood(self, like: np.ndarray) -> None:
        self.bank.likelihood[self.row] = like

    @property
    def x(self) -> np.ndarray:
        return self.bank.x[self.row]

    def set_filters(self, xs: np.ndarray, ps: np.ndarray) -> None:
        """Take new filter states (and compute their mixture)."""
        self.bank.set([self.row], xs[None], ps[None], cov=self.bank.p is not None)

    @property
    def P(self) -> np.ndarray:
        """(6, 6) the track's covariance (the mixture's): computed when first asked for after a step that
        left it out (a prediction that an update follows)."""
        return self.bank.mixture_p()[self.row]

    def predict(self, f_mat: np.ndarray, qs: tuple[np.ndarray, ...] | np.ndarray) -> None:
        q = np.asarray(qs if isinstance(qs, np.ndarray) else np.stack(qs))
        xs, ps = kalman.imm_predict(self.xs[None], self.ps[None], self.mu[None], self.trans, f_mat, q)
        self.set_filters(xs[0], ps[0])

    def update(self, z: np.ndarray, h: np.ndarray, r: np.ndarray | None = None) -> None:
        """Correct every filter with a measurement ``z (2,)`` through ``h (2, 6)``, of covariance ``r (2, 2)``
        (None: the model's constant)."""
        r = self.r if r is None else np.asarray(r, dtype=np.float64)
        xs, ps, mu, like = kalman.imm_update(
            self.xs[None], self.ps[None], self.mu[None], self.trans, np.asarray(z, dtype=np.float64)[None], h, r
        )
        self.mu, self.likelihood = mu[0], like[0]
        self.set_filters(xs[0], ps[0])

    def coast(self) -> None:
        """No measurement: the filters stay at their prediction, the mode probabilities unchanged."""

    def reset(self, xs: np.ndarray, ps: np.ndarray) -> None:
        """Restart every filter at ``xs (M, 6)``, ``ps (M, 6, 6)`` with equal mode probabilities."""
        m = self.trans.shape[0]
        self.mu = np.full(m, 1.0 / m)
        self.likelihood = np.ones(m)
        self.set_filters(xs, ps)

    def snapshot(self) -> dict:
        """The estimator's state (:meth:`restore` puts it back; :meth:`Tracker.to_dict` for a file), copied."""
        return {"x": self.xs.copy(), "P": self.ps.copy()}

    def restore(self, snap: dict) -> None:
        """Put back a :meth:`snapshot`; one of another motion model (another number of filters) is refused.

        Raises
        ------
        ValueError
            The snapshot's filter states or mode probabilities do not have this estimator's shapes (a state
            saved under another chain's tracker settings).
        """
        xs, ps = np.array(snap["x"], dtype=np.float64), np.array(snap["P"], dtype=np.float64)
        mu = np.array(snap["mu"], dtype=np.float64) if "mu" in snap else self.mu
        if xs.shape != self.xs.shape or ps.shape != self.ps.shape or mu.shape != self.mu.shape:
            raise ValueError(
                f"filter state of shapes {xs.shape}, {ps.shape}, {mu.shape} for an estimator of "
                f"{self.xs.shape}, {self.ps.shape}, {self.mu.shape}: saved under another motion model"
            )
        self.mu = mu
        self.set_filters(xs, ps)


class ImmEstimator(KalmanEstimator):
    """Interacting multiple models (Bar-Shalom; the steps of filterpy's ``IMMEstimator``), each model's
    likelihood in closed form (:func:`gaussian_log_likelihood`; filterpy's goes through scipy at ~0.1 ms a
    call). The tests compare it with filterpy's ``IMMEstimator`` on the same measurements."""

    def snapshot(self) -> dict:
        snap = super().snapshot()
        snap["mu"] = self.mu.copy()
        return snap


class Innovations:
    """Every track's filters measured against every candidate of a frame: what gating, the identity check and
    the update share, computed once.

    Parameters
    ----------
    xs, ps : (N, M, 6), (N, M, 6, 6)
        The tracks' predicted filter states and covariances (a mixture may ride as one more filter).
    h, offset : (2, 6), (2,)
        :func:`measurement_matrix` of the frame.
    r : (2, 2) or (K, 2, 2)
        Measurement noise (mm^2): the model's constant, or each measurement's own
        (:func:`measurement_covariances`).
    plane_mm : (K, 2)
        Measurements (u, v) mm.

    Attributes: ``pht (N, M, 6, 2)`` ``P H^T``, ``si``, ``det`` the inverse and determinant of each filter's
    innovation covariance ``S = H P H^T + R`` (``(N, M, 2, 2)``, ``(N, M)``) for a constant R; for one per
    measurement ``s (N, M, K, 2, 2)`` and ``det (N, M, K)`` (the inverse of the assigned pairs' only:
    :meth:`pairs`); ``y (N, M, K, 2)`` the innovations, ``quad (N, M, K)`` their squared Mahalanobis
    distances ``y^T S^-1 y``.
    """

    def __init__(
        self, xs: np.ndarray, ps: np.ndarray, h: np.ndarray, offset: np.ndarray, r: np.ndarray, plane_mm: np.ndarray
    ):
        z = np.asarray(plane_mm, dtype=np.float64).reshape(-1, 2) + offset
        self.r = r
        self.per_measurement = r.ndim == 3
        self.pht = ps @ h.T
        self.y = z[None, None] - (xs @ h.T)[:, :, None]
        if self.per_measurement:
            # Each measurement its own S: one more axis (K). Only the assigned pairs need S^-1 (:meth:`pairs`);
            # the distances come from S's adjugate, elementwise (a stacked matmul of 2 x 2s costs 3x more).
            s = (h @ self.pht)[:, :, None] + r
            det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
            if not kalman.all_finite_nonzero(det):
                raise np.linalg.LinAlgError("singular innovation covariance")
            y0, y1 = self.y[..., 0], self.y[..., 1]
            self.s, self.det = s, det
            cross = (s[..., 0, 1] + s[..., 1, 0]) * y0 * y1
            self.quad = (s[..., 1, 1] * y0 * y0 - cross + s[..., 0, 0] * y1 * y1) / det
        else:
            self.si, self.det = kalman.inv2(h @ self.pht + r)
            self.quad = ((self.y @ self.si) * self.y).sum(axis=-1)

    def gate(self, n_models: int) -> tuple[np.ndarray, np.ndarray]:
        """``maha (N, K)``, the Mahalanobis distance under each track's closest of its first ``n_models``
        filters (:meth:`Track.innovation_distance`), and ``nll (N, K)``, ``-2 log N`` up to a constant under
        its least certain one, the filter of largest ``det S`` (:meth:`Track.innovation_nll`; with a
        covariance per measurement, per measurement)."""
        quad, det = self.quad[:, :n_models], self.det[:, :n_models]
        maha = np.sqrt(quad.min(axis=1))
        widest = np.argmax(det, axis=1)  # the first of equals, as a strict comparison in filter order
        rows = np.arange(len(quad))
        if self.per_measurement:  # widest (N, K): each pair's own filter
            sel = (rows[:, None], widest, np.arange(quad.shape[2]))
            return maha, quad[sel] + np.log(det[sel])
        return maha, quad[rows, widest] + np.log(det[rows, widest])[:, None]

    def pairs(self, tracks: list[int], cols: list[int], n_models: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the update of track ``tracks[k]`` with measurement ``cols[k]`` needs from its first ``n_models``
        filters: ``S^-1 (n, n_models, 2, 2)``, ``det S (n, n_models)`` and R (the constant (2, 2), or each
        pair's own (n, 1, 2, 2), broadcast against the filters)."""
        if self.per_measurement:
            sel = (tracks, slice(None, n_models), cols)
            si, det = kalman.inv2(self.s[sel])
            return si, det, self.r[cols][:, None]
        return self.si[tracks, :n_models], self.det[tracks, :n_models], self.r


def innovation_stats(
    xs: np.ndarray, ps: np.ndarray, h: np.ndarray, offset: np.ndarray, r: np.ndarray, plane_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Gating numbers of K in-plane measurements ``plane_mm (K, 2)`` for N tracks of M filters ``xs (N, M, 6)``,
    ``ps (N, M, 6, 6)``, all at once: :meth:`Innovations.gate` (``maha``, ``nll``, each (N, K)); ``r`` (2, 2)
    or each measurement's own (K, 2, 2)."""
    return Innovations(xs, ps, h, offset, r, plane_mm).gate(xs.shape[1])


def measurement_matrix(geometry: PlaneGeometry, coupling: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``H`` (2, 6) and offset (2,) so that ``plane_mm = H x - offset`` for a plane.

    The measurement is the in-plane (u, v) position; ``offset`` is the plane centre projected on
    (read_dir, phase_dir); ``coupling`` (2, 2) s (:func:`motion_coupling`) adds the velocity term.
    """
    rows = np.array([geometry.read_dir, geometry.phase_dir], dtype=np.float64)
    h = np.zeros((2, 6))
    h[:, :3] = rows
    if coupling is not None:
        h[:, 3:] = np.asarray(coupling, dtype=np.float64) @ rows
    return h, rows @ np.asarray(geometry.position_mm, dtype=np.float64)


class Track:
    """One device: its motion model's estimator (state ``[x, y, z, vx, vy, vz]`` mm, mm/s) and its state.

    Parameters
    ----------
    track_id : int
        Stable device id reported in poses.
    position_mm : (3,) float
        Initial scanner position.
    time_s : float
        Time of that position (s since measurement start).
    model : MotionModel
        Motion and noise (:func:`motion_model`).
    bank, row : FilterBank, int, optional
        Where its filters live: row ``row`` of a tracker's stack of every device's filters (None: a bank of
        its own).
    """

    def __init__(
        self,
        track_id: int,
        position_mm: np.ndarray,
        time_s: float,
        model: MotionModel,
        bank: FilterBank | None = None,
        row: int = 0,
    ):
        position_mm = np.asarray(position_mm, dtype=np.float64).reshape(-1)
        if position_mm.shape != (3,) or not np.all(np.isfinite(position_mm)):
            raise ValueError(f"track position must be 3 finite scanner mm, got {position_mm}")
        self.id = int(track_id)
        self.model = model
        self.time_s = float(time_s)
        self.state = DeviceState.TRACKING
        self.n_missed = 0
        self.score = 0.0
        # Planes whose slab its prediction left (their candidates do not support it; events once), with the
        # frames of that plane in a row it was out, and the last (|offset|, limit) mm. Kept over a reset: a
        # device re-found by one plane is still out of the other's slab.
        self.out_of_slab: dict[PlaneGeometry, int] = {}
        self.out_of_slab_mm = (0.0, 0.0)
        self.kf = model.estimator(*self._initial_state(position_mm), bank=bank, row=row)
        self.reset(position_mm, time_s)

    def _initial_state(self, position_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """At ``position_mm`` at rest, with the initial uncertainty: ``x (6,)``, ``P (6, 6)``."""
        s = self.model.settings
        x = np.concatenate([np.asarray(position_mm, dtype=np.float64), np.zeros(3)])
        return x, np.diag([s.init_pos_std_mm**2] * 3 + [s.init_vel_std_mm_s**2] * 3)

    def reset(self, position_mm: np.ndarray, time_s: float) -> None:
        """Restart the estimator at a position with zero velocity and the initial uncertainty."""
        self.kf.reset(*self.model.filters(*self._initial_state(position_mm)))
        self.time_s = float(time_s)
        self.n_missed = 0
        # Divergence bookkeeping: the innovation chi-square of the latest updates, and the last state every
        # check passed (a failed check goes back to it: the lost device is searched for from there).
        self.nis: deque[float] = deque(maxlen=self.model.settings.nis_window)
        self.n_updates = 0
        self.commit()

    def commit(self) -> None:
        """Remember the current state as the last one every divergence check passed."""
        self.kf.bank.commit([self.kf.row])
        self.good_time_s = self.time_s

    def revert(self) -> None:
        """Back to the last state every check passed (at its time: a lost device's position stays there)."""
        self.kf.restore(self.good)
        self.time_s = self.good_time_s

    @property
    def good(self) -> dict:
        """The estimator's :meth:`~KalmanEstimator.snapshot` at the last :meth:`commit` (views of the bank's
        copy: a commit overwrites them)."""
        bank, row = self.kf.bank, self.kf.row
        good = {"x": bank.good_xs[row], "P": bank.good_ps[row]}
        if bank.m > 1:
            good["mu"] = bank.good_mu[row]
        return good

    @good.setter
    def good(self, snap: dict) -> None:
        bank, row = self.kf.bank, self.kf.row
        bank.good_xs[row], bank.good_ps[row] = snap["x"], snap["P"]
        if "mu" in snap:
            bank.good_mu[row] = snap["mu"]

    @property
    def good_position_mm(self) -> np.ndarray:
        """(3,) the mixture's position at the last :meth:`commit` (mm)."""
        return self.kf.bank.good_x[self.kf.row, :3]

    @good_position_mm.setter
    def good_position_mm(self, pos: np.ndarray) -> None:
        self.kf.bank.good_x[self.kf.row, :3] = pos

    @property
    def good_velocity_mm_s(self) -> np.ndarray:
        """(3,) the mixture's velocity at the last :meth:`commit` (mm/s)."""
        return self.kf.bank.good_x[self.kf.row, 3:]

    @good_velocity_mm_s.setter
    def good_velocity_mm_s(self, vel: np.ndarray) -> None:
        self.kf.bank.good_x[self.kf.row, 3:] = vel

    @property
    def position_sd_mm(self) -> np.ndarray:
        """(3,) standard deviation of the scanner position estimate (mm), from the covariance's diagonal."""
        return np.sqrt(np.clip(np.diag(self.kf.P)[:3], 0.0, None))

    @property
    def position_mm(self) -> np.ndarray:
        return self.kf.x[:3].copy()

    @property
    def velocity_mm_s(self) -> np.ndarray:
        return self.kf.x[3:].copy()

    def step_to(self, time_s: float) -> float:
        """The prediction step to ``time_s`` (s; zero: nothing to do). A step back is an error."""
        dt = float(time_s) - self.time_s
        if dt < -1e-9:
            raise ValueError(
                f"track {self.id}: frame time {time_s:.4f} s is before the last update {self.time_s:.4f} s"
            )
        return dt

    def predict(self, time_s: float) -> None:
        """Advance the estimator to ``time_s`` (no-op for a step of zero; a step back is an error)."""
        dt = self.step_to(time_s)
        if dt > 0:
            self.kf.predict(*self.model.step(dt))
            self.time_s = float(time_s)

    def predicted_plane_mm(self, geometry: PlaneGeometry, coupling: np.ndarray | None = None) -> np.ndarray:
        """(2,) in-plane (u, v) mm where this frame should measure the device."""
        h, offset = measurement_matrix(geometry, coupling)
        return h @ self.kf.x - offset

    def _r(self, meas_cov_mm2: np.ndarray | None, n: int) -> np.ndarray:
        """The model's constant R, or :func:`measurement_covariances` of ``n`` measurements."""
        if meas_cov_mm2 is None:
            return self.model.r
        return measurement_covariances(meas_cov_mm2, self.model.r, n)

    def innovation_distance(
        self,
        plane_mm: np.ndarray,
        geometry: PlaneGeometry,
        coupling: np.ndarray | None = None,
        meas_cov_mm2: np.ndarray | None = None,
    ) -> np.ndarray:
        """Mahalanobis distances (K,) of in-plane measurements ``(K, 2)`` mm from the prediction.

        With several filters (an IMM), each filter's own prediction counts and the smallest distance is kept:
        a device at rest for a while has all its probability on the low-noise model, and a sudden manoeuvre
        must still pass the gate of the manoeuvre model. ``meas_cov_mm2`` (K, 2, 2): each measurement's
        covariance (mm^2; :func:`measurement_covariances`; None: the model's constant).
        """
        h, offset = measurement_matrix(geometry, coupling)
        plane_mm = np.asarray(plane_mm, dtype=np.float64).reshape(-1, 2)
        r = self._r(meas_cov_mm2, len(plane_mm))
        return innovation_stats(self.kf.xs[None], self.kf.ps[None], h, offset, r, plane_mm)[0][0]

    def innovation_nll(
        self,
        plane_mm: np.ndarray,
        geometry: PlaneGeometry,
        coupling: np.ndarray | None = None,
        meas_cov_mm2: np.ndarray | None = None,
    ) -> np.ndarray:
        """``-2 log N`` (K,) of in-plane measurements ``(K, 2)`` mm, up to a constant: the squared Mahalanobis
        distance plus ``log det S`` (S in mm^2), under the estimator's least certain filter (the manoeuvre
        model of an IMM).

        Unlike the distance alone it compares tracks of different uncertainty: a candidate on a well-known
        device's prediction is far likelier its own than that of a device whose gate has grown over a gap.
        The least certain filter, because identity must hold whatever manoeuvre the device made: over a gap
        a resting model's confident prediction can sit on the neighbouring device (measured at 10x input).
        ``meas_cov_mm2``: as :meth:`innovation_distance` (the least certain filter is then each measurement's).
        """
        h, offset = measurement_matrix(geometry, coupling)
        plane_mm = np.asarray(plane_mm, dtype=np.float64).reshape(-1, 2)
        r = self._r(meas_cov_mm2, len(plane_mm))
        return innovation_stats(self.kf.xs[None], self.kf.ps[None], h, offset, r, plane_mm)[1][0]

    def update(
        self,
        plane_mm: np.ndarray,
        geometry: PlaneGeometry,
        score: float,
        coupling: np.ndarray | None = None,
        meas_cov_mm2: np.ndarray | None = None,
    ) -> None:
        """Correct with one in-plane measurement (2,) mm of this plane (``coupling``: see motion_coupling;
        ``meas_cov_mm2`` (2, 2): its covariance in mm^2, None: the model's constant)."""
        h, offset = measurement_matrix(geometry, coupling)
        z = np.asarray(plane_mm, dtype=np.float64) + offset
        r = self.model.r if meas_cov_mm2 is None else self._r(np.asarray(meas_cov_mm2)[None], 1)[0]
        # The normalised innovation squared against the combined prediction, for the windowed NIS test.
        y = z - h @ self.kf.x
        si, _ = kalman.inv2(h @ self.kf.P @ h.T + r)
        self.kf.update(z, h, None if meas_cov_mm2 is None else r)
        self.updated(float(y @ si @ y), score)

    def updated(self, nis: float, score: float) -> None:
        """The bookkeeping of an update whose innovation chi-square was ``nis``."""
        self.nis.append(nis)
        self.n_missed = 0
        self.n_updates += 1
        self.score = float(score)

    def coast(self) -> None:
        """No measurement this frame: keep the prediction."""
        self.kf.coast()
        self.n_missed += 1
        self.score = 0.0


@dataclass(frozen=True)
class TrackEvent:
    """Something a :class:`Tracker` step changed.

    ``code``: ``"track_lost"`` (not seen for too long), ``"track_diverged"`` (a divergence check failed;
    ``context["check"]`` names it: ``nis``, ``speed``, ``acceleration``, ``fov``, ``slab`` or ``slab_support``),
    ``"track_reacquired"`` (a lost device found again, identity kept), ``"track_out_of_slab"`` /
    ``"track_in_slab"`` (its prediction left / re-entered the slab of a frame's plane, whose candidates do
    not support it meanwhile) or ``"identity_reset"`` (identities that
    cannot be guaranteed got new ids; ``context["old_ids"]`` / ``["new_ids"]`` list them, comma separated, in
    the same order). ``track_id`` is the device's id, None for an event about several.
    """

    code: str
    track_id: int | None
    message: str
    context: dict[str, str | int | float | bool] = field(default_factory=dict)


class _PlaneArrays(NamedTuple):
    """A plane's centre (3,), in-plane rows ``(read_dir, phase_dir)`` (2, 3) and slice direction (3,) in mm, and
    ``axes`` (3, 3) the columns ``(slice_dir, read_dir, phase_dir)``: a position's offsets along all three."""

    origin: np.ndarray
    rows: np.ndarray
    slice_dir: np.ndarray
    axes: np.ndarray


class Tracker:
    """All devices of one measurement: Hungarian assignment of candidates, coasting, loss, re-acquisition.

    Plain and stateful: ``initialize`` once with the first positions, then ``step`` per frame with that
    frame's candidates in its plane's (u, v) mm.

    Integrity: a device is ``tracking`` only in a frame where a gated candidate updated it and every
    divergence check passed (windowed NIS, speed, acceleration, field of view, slab); a failed check sends it
    back to its last good state as ``lost``. Identities are kept only when the association is unambiguous
    (:meth:`ambiguous`); otherwise the devices get new ids and an ``identity_reset`` event says so. Time
    steps are the frames' own times, so a gap (dropped frames, a restart) grows every covariance.

    Parameters
    ----------
    settings : TrackerSettings
        Motion model and assignment, gating and loss settings.
    n_devices : int
        Devices to track.
    pixel_mm : float
        Image pixel size (mm): the assignment cost is in pixels, and the ``paper`` model's noise.
    fov_mm : (float, float), optional
        In-plane field of view (read, phase); a device outside it is lost (check ``fov``).
    slice_thickness_mm : float, optional
        Slab thickness; a device farther than half of it plus ``slab_margin_mm`` from the frame's plane is
        lost (check ``slab``).
    """

    def __init__(
        self,
        settings: TrackerSettings,
        n_devices: int,
        pixel_mm: float,
        fov_mm: tuple[float, float] | None = None,
        slice_thickness_mm: float | None = None,
    ):
        if n_devices < 1:
            raise ValueError(f"n_devices must be >= 1, got {n_devices}")
        self.settings = settings
        self.n_devices = int(n_devices)
        self.model = motion_model(settings, pixel_mm)
        self.pixel_mm = self.model.pixel_mm
        self.fov_mm = None if fov_mm is None else (float(fov_mm[0]), float(fov_mm[1]))
        self.slice_thickness_mm = None if slice_thickness_mm is None else float(slice_thickness_mm)
        self.tracks: list[Track] = []
        self.reference_score = 0.0
        self.next_id = self.n_devices
        self.bank = FilterBank(0, self.model.trans.shape[0])  # every track's filters, row i of track i
        self._planes: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._plane_arrays: dict[PlaneGeometry, _PlaneArrays] = {}
        # The latest plane and measurement matrix by identity: one frame asks for them several times.
        self._last_plane: tuple[PlaneGeometry | None, _PlaneArrays | None] = (None, None)
        self._measurement_ids: dict[tuple[int, int], tuple] = {}
        self._half_fov = None if self.fov_mm is None else np.asarray(self.fov_mm) / 2
        # The slab and FOV limits along (slice_dir, read_dir, phase_dir), a hair inside: a position within
        # them passes both checks whatever the rounding of its offsets (:meth:`_outside_values`).
        slab = math.inf if self.slice_thickness_mm is None else self.slice_thickness_mm / 2 + settings.slab_margin_mm
        half = (math.inf, math.inf) if self._half_fov is None else tuple(self._half_fov.tolist())
        self._inside_limits = np.array([slab, *half]) * (1 - 1e-12)
        self._nis_limits = [float(chi2.isf(settings.nis_p, 2 * n)) for n in range(1, settings.nis_window + 1)]
        # The running scale of R (meas_scale_memory > 0): what the innovations say the measurements' noise
        # is, beyond the covariance they come with (:meth:`_adapt_meas_scale`).
        self.meas_scale = 1.0
        # Whether the mixture's innovations are needed (the NIS test against it, the scale of R): its
        # predicted covariance is then computed with the prediction, else only for the devices that coast.
        self._mixture_innovations = settings.nis_model == "mixture" or settings.meas_scale_memory > 0

    @property
    def initialized(self) -> bool:
        return bool(self.tracks)

    def initialize(
        self, positions_mm: np.ndarray, scores: np.ndarray, time_s: float, supported: np.ndarray | None = None
    ) -> None:
        """Start one track per row of ``positions_mm: (n_devices, 3)`` scanner mm (strongest first).

        ``supported`` (n_devices,) bool: which starts a detection of this frame supports (None: all); the
        others start ``lost`` (score 0, no position reported as tracked), to be re-acquired as any lost
        track is, and the reference score is the supported ones'."""
        positions_mm = np.asarray(positions_mm, dtype=np.float64).reshape(-1, 3)
        if positions_mm.shape[0] != self.n_devices:
            raise ValueError(f"{positions_mm.shape[0]} initial positions for {self.n_devices} devices")
        self.bank = FilterBank(len(positions_mm), self.model.trans.shape[0])
        self.tracks = [Track(i, p, time_s, self.model, self.bank, i) for i, p in enumerate(positions_mm)]
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        held = np.ones(len(self.tracks), bool) if supported is None else np.asarray(supported, bool).reshape(-1)
        self.reference_score = float(np.median(scores[held[: scores.size]])) if held[: scores.size].any() else 0.0
        for t, s, ok in zip(self.tracks, scores, held, strict=False):
            t.score = float(s) if ok else 0.0
            if not ok:
                t.state = DeviceState.LOST

    def step(
        self,
        time_s: float,
        geometry: PlaneGeometry,
        candidates_mm: np.ndarray,
        scores: np.ndarray,
        coupling: np.ndarray | None = None,
        meas_cov_mm2: np.ndarray | None = None,
    ) -> list[TrackEvent]:
        """Predict every track to ``time_s`` and correct it with this frame's candidates.

        Parameters
        ----------
        time_s : float
            Mid-frame acquisition time.
        geometry : PlaneGeometry
            The frame's plane.
        candidates_mm : (K, 2) float
            Candidate (u, v) mm in that plane, strongest first.
        scores : (K,) float
            Their PC values (positive).
        coupling : (2, 2) float, optional
            :func:`motion_coupling` of the frame's profiles (s).
        meas_cov_mm2 : (K, 2, 2) float, optional
            Each candidate's measurement covariance (mm^2), in the gate, the identity check, the NIS test and
            the update; a row of NaN (or not positive definite) is the model's constant
            (:func:`measurement_covariances`). None: the constant for all.
        """
        if not self.initialized:
            raise RuntimeError("Tracker.step before initialize")
        cfg = self.settings
        cand = np.asarray(candidates_mm, dtype=np.float64).reshape(-1, 2)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if scores.shape[0] != cand.shape[0]:
            raise ValueError(f"{scores.shape[0]} scores for {cand.shape[0]} candidates")
        r = self.model.r if meas_cov_mm2 is None else measurement_covariances(meas_cov_mm2, self.model.r, len(cand))
        if self.meas_scale != 1.0:
            r = r * self.meas_scale
        bank = self._bank()
        live = [t for t in self.tracks if t.state != DeviceState.LOST]
        lost = [t for t in self.tracks if t.state == DeviceState.LOST]
        # The live tracks' rows of the bank: all of them (the usual frame) take the arrays without a copy.
        index = [t.kf.row for t in live]
        rows: list[int] | slice = slice(None) if len(live) == bank.n else index
        self._predict(live, rows, time_s)
        events: list[TrackEvent] = []
        taken: set[int] = set()
        pairs: dict[int, int] = {}
        ambiguous: set[int] = set()
        failures: dict[int, tuple[str, float, float] | None] = {}
        resets: list[tuple[int, int]] = []
        h, offset = self._measurement(geometry, coupling)
        # Where this frame should measure each live device (u, v) mm, and how far each candidate is from it:
        # the constellation check's and the gate's.
        x_live = bank.x[rows]
        pred = x_live @ h.T - offset if live else None
        dist_mm = _norm(pred[:, None] - cand[None]) if pred is not None and len(cand) else None
        close = None if dist_mm is None else dist_mm <= cfg.gate_min_mm
        device_like = self._device_like(scores)
        jumped = self._constellation_reset(
            live, pred, cand, scores, geometry, time_s, events, resets, close, device_like
        )
        if jumped is not None:
            taken, live = jumped, []  # every live track was restarted or lost by the check
        if live and dist_mm is not None and close is not None:
            if len(scores) and not scores.min() > 0:
                raise ValueError("candidate scores must be positive")
            cost = (dist_mm / self.pixel_mm + 1.0) / scores  # assignment_cost, from the distances at hand
            xs, ps = bank.xs[rows], bank.ps[rows]
            if self._mixture_innovations:
                # The mixture rides as one more filter: its innovations are the NIS test's (and the scale's).
                xs = np.concatenate([xs, x_live[:, None]], axis=1)
                ps = np.concatenate([ps, bank.mixture_p()[rows][:, None]], axis=1)
            innov = Innovations(xs, ps, h, offset, r, cand)
            maha, nll = innov.gate(bank.m)
            gated = ((maha <= cfg.gate_sigma) | close) & self._reachable(live, cand, geometry, time_s, index)
            gated &= self._in_slab(live, x_live[:, :3], geometry, events)[:, None]
            # A track the last frame did not support (coasting, re-acquired, resumed after a gap) has a gate
            # wide enough to take in the PC's noise peaks (median 4 %, p99 13 % of the reference score on
            # spheres-chaos): only a candidate above most of them brings it back. A steady track takes any
            # (a device that dims).
            if cfg.unsupported_min_score > 0:
                steady = np.fromiter((t.state == DeviceState.TRACKING for t in live), bool, len(live))
                if not steady.all():
                    strong = scores >= cfg.unsupported_min_score * self.reference_score
                    gated &= steady[:, None] | strong[None, :]
            pairs = assign(cost, gated)
            ambiguous = self.ambiguous(nll, gated, pairs, device_like)
            self._update(live, index, pairs, innov, scores, h)
            self._adapt_meas_scale(innov, pairs, bank.m)
            updated = [index[i] for i in pairs]
            checks = self._check_values([live[i] for i in pairs], geometry, bank.x[updated], bank.good_x[updated, 3:])
            failures = dict(zip(pairs, checks, strict=True))
        committed: list[int] = []
        for i, t in enumerate(live):
            j = pairs.get(i)
            if j is not None:
                taken.add(j)
                failed = failures[i]
                if failed is not None:
                    events.append(self._diverged(t, *failed))
                    continue
                committed.append(t.kf.row)  # the commit of every updated track at once, below
                t.good_time_s = t.time_s
                self._remember_score(scores[j])
                if i in ambiguous:
                    # The candidate is a device, but maybe another one: the estimate goes on (restarting it
                    # would forget the velocity that makes the next association clear), under a new id.
                    resets.append((t.id, self.next_id))
                    t.id = self.next_id
                    self.next_id += 1
                    t.state = DeviceState.REACQUIRED
                else:
                    # Out of another plane's slab, the axis that plane measured goes unmeasured: not confident.
                    t.state = DeviceState.COASTING if t.out_of_slab else DeviceState.TRACKING
                continue
            t.coast()
            failed = self._outside(t, geometry)
            if failed is None and t.out_of_slab.get(geometry, 0) > cfg.max_coast_frames:
                failed = ("slab_support", *t.out_of_slab_mm)
            if failed is not None:
                events.append(self._diverged(t, *failed))
            elif t.n_missed > cfg.max_coast_frames:
                t.revert()
                t.state = DeviceState.LOST
                events.append(TrackEvent("track_lost", t.id, f"device {t.id} lost after {t.n_missed} frames"))
            else:
                t.state = DeviceState.COASTING
        if committed:
            bank.commit(slice(None) if len(committed) == bank.n else committed)
        for t in lost:
            t.n_missed += 1
            t.score = 0.0
        # A device lost out of a plane's slab is not re-found until that plane moves: this plane cannot place
        # it alone (the axis only the other measures drifts: a needle bending out of the sagittal plane), and
        # what the plane it left still detects is something else (the shaft).
        lost = [t for t in lost if not self._out_of_a_slab(t, geometry)]
        if lost and len(cand):
            # Candidates whose device is proven this frame (an unambiguous, checked update): the only ones
            # a lost device's identity may be argued by elimination against.
            proven = {j for i, j in pairs.items() if live[i].state == DeviceState.TRACKING}
            found, reset = self._reacquire(lost, geometry, cand, scores, taken, proven, time_s)
            events += found
            resets += reset
        if resets:
            old, new = ",".join(str(a) for a, _ in resets), ",".join(str(b) for _, b in resets)
            events.append(
                TrackEvent(
                    "identity_reset",
                    None,
                    f"identity not guaranteed: devices {old} are now {new}",
                    {"old_ids": old, "new_ids": new},
                )
            )
        return events

    def to_dict(self) -> dict:
        """The tracker's state as a JSON-ready dict (:meth:`restore` reads it): a checkpoint."""

        def snap(d: dict) -> dict:
            return {
                k: [np.asarray(a).tolist() for a in v] if k != "mu" else np.asarray(v).tolist() for k, v in d.items()
            }

        return {
            "n_devices": self.n_devices,
            "next_id": self.next_id,
            "reference_score": self.reference_score,
            "meas_scale": self.meas_scale,
            "tracks": [
                {
                    "id": t.id,
                    "state": t.state,
                    "n_missed": t.n_missed,
                    "score": t.score,
                    "time_s": t.time_s,
                    "estimator": snap(t.kf.snapshot()),
                    "good": snap(t.good),
                    "good_position_mm": t.good_position_mm.tolist(),
                    "good_time_s": t.good_time_s,
                    "good_velocity_mm_s": t.good_velocity_mm_s.tolist(),
                    "nis": list(t.nis),
                    "n_updates": t.n_updates,
                }
                for t in self.tracks
            ],
        }

    def restore(self, d: dict, shift_s: float = 0.0) -> None:
        """Take the state of :meth:`to_dict` (another session's, or a checkpoint on disk).

        ``shift_s`` is added to every time in it (a new session whose frame times restarted: the last
        update then lies ``gap`` before the first new frame, and the first prediction grows the covariance
        over that gap). Devices that were ``tracking`` come back ``coasting``: the next frame must support
        them, through the identity check, before they are ``tracking`` again.
        """
        if int(d["n_devices"]) != self.n_devices:
            raise ValueError(f"state of {d['n_devices']} devices for a tracker of {self.n_devices}")
        tracks = []
        bank = FilterBank(len(d["tracks"]), self.model.trans.shape[0])
        for i, td in enumerate(d["tracks"]):
            position = np.asarray(td["good_position_mm"])
            t = Track(int(td["id"]), position, float(td["time_s"]) + shift_s, self.model, bank, i)
            t.kf.restore(td["estimator"])
            t.good = {k: ([np.asarray(a) for a in v] if k != "mu" else np.asarray(v)) for k, v in td["good"].items()}
            t.good_position_mm = np.asarray(td["good_position_mm"], dtype=np.float64)
            t.good_time_s = float(td["good_time_s"]) + shift_s
            t.good_velocity_mm_s = np.asarray(td["good_velocity_mm_s"], dtype=np.float64)
            t.nis.extend(float(x) for x in td["nis"])
            t.n_updates, t.n_missed, t.score = int(td["n_updates"]), int(td["n_missed"]), float(td["score"])
            state = str(td["state"])
            t.state = DeviceState.LOST if state == DeviceState.LOST else DeviceState.COASTING
            tracks.append(t)
        self.tracks, self.bank = tracks, bank
        self.next_id = int(d["next_id"])
        self.reference_score = float(d["reference_score"])
        self.meas_scale = float(d.get("meas_scale", 1.0))

    def forget_velocities(self, time_s: float) -> None:
        """Restart every live device's motion at ``time_s`` from its last position: the velocity unknown
        (zero, ``init_vel_std_mm_s``, uncorrelated with the position), the position where it was with its
        variance grown by that velocity uncertainty over the gap; ids kept, so that the next association
        argues identity from the positions alone.

        After a long gap (a restart) the velocity before it says little of the motion after (a breathing
        marker reverses within 2 s): predicted with it, the first detections are sought in the wrong place;
        and predicted with a forgotten velocity but its correlation kept, the first update makes the mean
        velocity over the gap a confident estimate of the present one. Either loses tracks, or lets a coasting
        one take a noise peak (pipelines/README.md, "Resuming after a restart")."""
        bank = self._bank()
        var = self.settings.init_vel_std_mm_s**2
        live = [t for t in self.tracks if t.state != DeviceState.LOST]
        if not live:
            return
        rows = [t.kf.row for t in live]  # each track's row of the bank
        gap_s = np.array([max(float(time_s) - t.time_s, 0.0) for t in live])
        eye = np.eye(3)
        for xs, ps in ((bank.xs, bank.ps), (bank.good_xs, bank.good_ps)):
            x, p = xs[rows], ps[rows]  # (R, M, 6), (R, M, 6, 6) copies
            x[..., 3:] = 0.0
            p[..., 3:, :] = 0.0
            p[..., :3, 3:] = 0.0
            p[..., :3, :3] += (var * gap_s**2)[:, None, None, None] * eye
            p[..., 3:, 3:] = eye * var
            xs[rows], ps[rows] = x, p
        bank.good_x[rows, 3:] = 0.0
        bank.set(slice(None), bank.xs, bank.ps, cov=True)
        for t in live:
            t.time_s = float(time_s)
            t.n_updates = 0  # the acceleration check starts again, as for a new track
            t.nis.clear()

    @property
    def last_time_s(self) -> float:
        """The latest time any track has reached (s)."""
        return max(t.time_s for t in self.tracks)

    def position_sd_mm(self, t: Track, time_s: float) -> np.ndarray:
        """(3,) position standard deviation (mm) of a track to publish at ``time_s``: its covariance's, and
        for a lost device (held at its last good position) grown by ``max_speed_mm_s`` over the time since."""
        sd = t.position_sd_mm
        if t.state == DeviceState.LOST:
            sd = np.hypot(sd, self.settings.max_speed_mm_s * max(float(time_s) - t.good_time_s, 0.0))
        return sd

    def _plane(self, geometry: PlaneGeometry) -> _PlaneArrays:
        """The plane's vectors as arrays (kept per plane: frames repeat it)."""
        last_geometry, last = self._last_plane
        if last_geometry is geometry and last is not None:  # the same frame's plane again: no dataclass hash
            return last
        out = self._plane_arrays.get(geometry)
        if out is None:
            if len(self._plane_arrays) >= 64:
                self._plane_arrays.clear()
            rows = np.array([geometry.read_dir, geometry.phase_dir], dtype=np.float64)
            slice_dir = np.array(geometry.slice_dir, dtype=np.float64)
            out = self._plane_arrays[geometry] = _PlaneArrays(
                np.array(geometry.position_mm, dtype=np.float64), rows, slice_dir, np.vstack([slice_dir, rows]).T
            )
            for a in out:
                a.setflags(write=False)
        self._last_plane = (geometry, out)
        return out

    def _measurement(self, geometry: PlaneGeometry, coupling: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """:func:`measurement_matrix`, kept per plane and coupling (frames repeat both; read-only arrays)."""
        # The same objects again (the plane, each pattern's memo of its coupling; patterns take turns): by
        # identity, without hashing the plane. The entry holds both objects, so their ids stay theirs.
        known = self._measurement_ids.get((id(geometry), id(coupling)))
        if known is not None and known[0] is geometry and known[1] is coupling:
            return known[2]
        key = (geometry, None if coupling is None else np.asarray(coupling, dtype=np.float64).tobytes())
        out = self._planes.get(key)
        if out is None:
            if len(self._planes) >= 64:  # a stream of ever-new planes or patterns must not grow it unbounded
                self._planes.clear()
            h, offset = measurement_matrix(geometry, coupling)
            h.setflags(write=False)
            offset.setflags(write=False)
            out = self._planes[key] = (h, offset)
        if coupling is None or not coupling.flags.writeable:  # a coupling nobody can change in place
            if len(self._measurement_ids) >= 64:
                self._measurement_ids.clear()
            self._measurement_ids[(id(geometry), id(coupling))] = (geometry, coupling, out)
        return out

    def plane_rows(self, geometry: PlaneGeometry) -> np.ndarray:
        """(2, 3) the plane's ``(read_dir, phase_dir)``, kept here per plane (read-only)."""
        return self._plane(geometry).rows

    def to_plane_mm(self, pos_mm: np.ndarray, geometry: PlaneGeometry) -> np.ndarray:
        """``geometry.to_plane_mm`` of scanner positions ``(N, 3)`` mm -> ``(N, 2)`` (u, v) mm, from the
        plane's arrays kept here."""
        plane = self._plane(geometry)
        return (pos_mm - plane.origin) @ plane.rows.T

    def states(self) -> np.ndarray:
        """(n_tracks, 6) every track's state ``[x, y, z, vx, vy, vz]`` (mm, mm/s; the mixture's), row i track i
        (the tracker's own array: read, do not write)."""
        return self._bank().x

    def position_sds_mm(self, time_s: float) -> np.ndarray:
        """(n_tracks, 3) :meth:`position_sd_mm` of every track, at once."""
        tracks = self.tracks
        var = self._bank().position_var()
        sd = np.sqrt(np.maximum(var, 0.0))  # np.clip(var, 0, None) without its dispatch
        lost = [i for i, t in enumerate(tracks) if t.state == DeviceState.LOST]
        if lost:
            gone_s = np.maximum(float(time_s) - np.array([tracks[i].good_time_s for i in lost]), 0.0)
            sd[lost] = np.hypot(sd[lost], self.settings.max_speed_mm_s * gone_s[:, None])
        return sd

    def _device_like(self, scores: np.ndarray) -> np.ndarray:
        """Which candidates score like a device (the re-acquisition threshold of the reference score)."""
        return scores >= self.settings.reacquire_min_score * self.reference_score

    def _in_slab(
        self, tracks: list[Track], pos_mm: np.ndarray, geometry: PlaneGeometry, events: list[TrackEvent]
    ) -> np.ndarray:
        """(n_tracks,) whether each predicted position ``(n_tracks, 3)`` scanner mm lies in the frame's slab
        (half the slice thickness plus ``slab_support_margin_mm``), so that a candidate there can be it.

        With two planes the through-plane position of one is measured in the other: a needle tip that left
        the coronal slab fades from the coronal frames, whose candidates are then the shaft or noise 10-30 mm
        away (measured, client/follow_bench.py without plane following). A device that leaves a slab gets
        ``track_out_of_slab`` once (``track_in_slab`` when it is back). While it is out of a slab, the axis
        that plane measured is not measured at all, so the device is never ``tracking`` (another plane's
        update makes it ``coasting``), and after more than ``max_coast_frames`` frames of such a plane in a
        row it is lost (``track_diverged``, check ``slab_support``), and not re-found until that plane moves
        (:meth:`_out_of_a_slab`). One plane alone never measures the
        through-plane position, so its prediction stays in the slab and nothing changes.
        """
        if self.slice_thickness_mm is None or not tracks:
            return np.ones(len(tracks), dtype=bool)
        plane = self._plane(geometry)
        off = (pos_mm - plane.origin) @ plane.slice_dir
        limit = self.slice_thickness_mm / 2 + self.settings.slab_support_margin_mm
        inside = np.abs(off) <= limit
        if np.count_nonzero(inside) == len(inside) and not any(t.out_of_slab for t in tracks):
            return inside  # the usual frame: every device in the slab, none was out of one
        for t, ok, o in zip(tracks, inside.tolist(), off.tolist(), strict=True):
            if not ok:
                t.out_of_slab_mm = (abs(float(o)), float(limit))
                t.out_of_slab[geometry] = t.out_of_slab.get(geometry, 0) + 1
            if not ok and t.out_of_slab[geometry] == 1:
                events.append(
                    TrackEvent(
                        "track_out_of_slab",
                        t.id,
                        f"device {t.id} is {abs(o):.1f} mm from the frame's plane, outside its slab "
                        f"({limit:.1f} mm): that plane's candidates no longer support it",
                        {"offset_mm": round(float(o), 2), "limit_mm": round(float(limit), 2)},
                    )
                )
            elif ok and geometry in t.out_of_slab:
                del t.out_of_slab[geometry]
                events.append(
                    TrackEvent(
                        "track_in_slab",
                        t.id,
                        f"device {t.id} is back in the frame's slab ({abs(o):.1f} mm from its plane)",
                        {"offset_mm": round(float(o), 2)},
                    )
                )
        return inside

    @staticmethod
    def _out_of_a_slab(t: Track, geometry: PlaneGeometry) -> bool:
        """Whether ``t`` was last out of a plane's slab; a plane that has since moved (``geometry`` has its
        orientation and another position: a new prescription) no longer counts."""
        for g in list(t.out_of_slab):
            if g != geometry and np.allclose(g.slice_dir, geometry.slice_dir):
                del t.out_of_slab[g]
        return bool(t.out_of_slab)

    def _reachable(
        self,
        tracks: list[Track],
        cand: np.ndarray,
        geometry: PlaneGeometry,
        time_s: float,
        index: list[int] | None = None,
    ) -> np.ndarray:
        """(n_tracks, K) whether a device could have moved from its last good position to each candidate
        at ``max_speed_mm_s`` (plus ``gate_min_mm``): a gate that has grown over a gap stays physical.
        ``index``: the tracks' bank rows, if at hand."""
        cfg = self.settings
        plane = self._plane(geometry)
        if index is None:
            index = [t.kf.row for t in tracks]
        good = self.bank.good_x  # step validated the bank
        last = (good[index, :3] if len(index) < len(good) else good[:, :3]) - plane.origin
        last = last @ plane.rows.T
        elapsed_s = np.maximum(time_s - np.array([t.good_time_s for t in tracks]), 0.0)
        reach = cfg.max_speed_mm_s * elapsed_s + cfg.gate_min_mm
        return _norm(last[:, None] - cand[None]) <= reach[:, None]

    def ambiguous(self, nll: np.ndarray, gated: np.ndarray, pairs: dict[int, int], device_like: np.ndarray) -> set[int]:
        """Tracks whose assigned candidate does not prove their identity.

        Over the gated device-like candidates, the association of least total ``-2 log`` likelihood
        (:meth:`Track.innovation_nll`; a track that cannot be given a candidate stays unassigned) must be
        the chosen one, and giving any track another candidate, or giving its candidate to another track,
        must cost at least ``identity_margin`` more. Near devices, or a gate grown over a gap that takes in
        two of them, fail this: their identities cannot be guaranteed.

        Parameters
        ----------
        nll : (n_tracks, K) float
            :meth:`Track.innovation_nll` of every candidate for each track.
        gated : (n_tracks, K) bool
            Pairs that pass the gate.
        pairs : dict
            The chosen ``{track: candidate}``.
        device_like : (K,) bool
            Candidates strong enough to be a device.
        """
        if not pairs:
            return set()
        cfg = self.settings
        n = nll.shape[0]
        rows, picked = list(pairs), list(pairs.values())
        columns = device_like.copy()
        columns[picked] = True
        # The usual frame: each device's gate holds its own candidate and no other device's. Then every
        # alternative leaves a device unassigned (_MISS), far above any margin, and no solve can say otherwise.
        if (
            np.count_nonzero(gated & columns) == len(pairs)
            and np.count_nonzero(gated[rows, picked]) == len(pairs)
            and np.count_nonzero(nll[rows, picked] < _MISS - cfg.identity_margin) == len(pairs)
        ):
            return set()
        cols = np.flatnonzero(columns).tolist()
        allowed = gated[:, cols]
        cost = np.where(allowed, nll[:, cols], _FORBIDDEN)
        # Staying unassigned costs more than any gated pair: the alternatives compared are other candidates
        # for a track and other tracks for a candidate, never "nobody saw it".
        full = np.hstack([cost, _miss_block(n)])

        def solve(c: np.ndarray) -> tuple[float, np.ndarray]:
            # Every row is assigned (there are at least as many columns), so the rows come back in order.
            r, k = linear_sum_assignment(c)
            return float(c[r, k].sum()), k

        best, chosen = solve(full)
        out = set()
        for i, j in pairs.items():
            c = cols.index(j)
            if chosen[i] != c:
                out.add(i)
                continue
            full[i, c] = _FORBIDDEN  # the alternatives without this pair, then the pair back
            alt = solve(full)[0]
            full[i, c] = cost[i, c]
            if alt - best < cfg.identity_margin:
                out.add(i)
        return out

    def divergence(self, t: Track, geometry: PlaneGeometry) -> tuple[str, float, float] | None:
        """The first divergence check an updated track fails, as ``(check, value, limit)``, or None.

        ``nis``: the sum of the latest ``nis_window`` normalised innovations squared beyond the chi-square
        quantile ``1 - nis_p`` (2 degrees of freedom per update); ``speed``: faster than ``max_speed_mm_s``;
        ``acceleration``: the velocity changed faster than ``max_accel_mm_s2`` since the last good state
        (once three updates have settled the velocity); ``fov`` / ``slab``: :meth:`_outside`.
        """
        return self._check_values([t], geometry)[0]

    def _check_values(
        self,
        tracks: list[Track],
        geometry: PlaneGeometry,
        x: np.ndarray | None = None,
        good_v: np.ndarray | None = None,
    ) -> list[tuple[str, float, float] | None]:
        """:meth:`divergence` of several tracks (``x``: their states (N, 6), ``good_v`` their last good
        velocities (N, 3), if at hand), their vector arithmetic done once for all."""
        if not tracks:
            return []
        cfg = self.settings
        if x is None:
            x = np.array([t.kf.x for t in tracks])
        if good_v is None:
            good_v = np.array([t.good_velocity_mm_s for t in tracks])
        out = self._outside_values(x[:, :3], geometry)
        # Five devices' scalars: plain floats cost less than numpy's calls on arrays of five.
        max_speed, max_accel = cfg.max_speed_mm_s, cfg.max_accel_mm_s2
        velocities = zip(x[:, 3:].tolist(), good_v.tolist(), strict=True)
        for i, (t, ((vx, vy, vz), (gx, gy, gz))) in enumerate(zip(tracks, velocities, strict=True)):
            nis, limit = float(sum(t.nis)), self._nis_limits[len(t.nis) - 1]
            speed = math.sqrt(vx * vx + vy * vy + vz * vz)
            dx, dy, dz = vx - gx, vy - gy, vz - gz
            change = math.sqrt(dx * dx + dy * dy + dz * dz)
            dt = t.time_s - t.good_time_s
            accel = change / dt if t.n_updates >= 3 and dt > 0 else 0.0  # no division by a zero step
            # The checks' order decides which one is named.
            if nis > limit:
                out[i] = ("nis", nis, limit)
            elif speed > max_speed:
                out[i] = ("speed", speed, max_speed)
            elif accel > max_accel:
                out[i] = ("acceleration", accel, max_accel)
        return out

    def _outside(self, t: Track, geometry: PlaneGeometry) -> tuple[str, float, float] | None:
        """``("fov", |offset|, half FOV)`` for a device outside the in-plane FOV, ``("slab", ...)`` for one
        too far from the frame's plane, else None."""
        return self._outside_values(t.kf.x[None, :3], geometry)[0]

    def _outside_values(self, pos: np.ndarray, geometry: PlaneGeometry) -> list[tuple[str, float, float] | None]:
        """:meth:`_outside` of scanner positions ``(N, 3)`` mm."""
        out: list[tuple[str, float, float] | None] = [None] * len(pos)
        plane = self._plane(geometry)
        d = pos - plane.origin
        if not np.count_nonzero(np.abs(d @ plane.axes) > self._inside_limits):
            return out  # the usual frame: every device well inside the slab and the FOV
        if self.slice_thickness_mm is not None:
            off = np.abs(d @ plane.slice_dir)
            limit = self.slice_thickness_mm / 2 + self.settings.slab_margin_mm
            bad = off > limit
            if bad.any():
                for i in np.flatnonzero(bad).tolist():
                    out[i] = ("slab", float(off[i]), limit)
        if self._half_fov is not None:  # after the slab: the FOV check comes first where both fail
            uv = np.abs(d @ plane.rows.T)
            half = self._half_fov
            bad = (uv > half).any(axis=1)
            if bad.any():
                for i in np.flatnonzero(bad).tolist():
                    k = int(np.argmax(uv[i] - half))
                    out[i] = ("fov", float(uv[i, k]), float(half[k]))
        return out

    def _bank(self) -> FilterBank:
        """The bank of :attr:`tracks`, row ``i`` track ``i`` (rebuilt from the tracks' own estimators when the
        list was replaced from outside)."""
        bank, tracks = self.bank, self.tracks
        if bank.n == len(tracks) and all(t.kf.bank is bank and t.kf.row == i for i, t in enumerate(tracks)):
            return bank
        bank = FilterBank(len(tracks), self.model.trans.shape[0])
        for i, t in enumerate(tracks):
            old, row = t.kf.bank, t.kf.row
            for name in ("xs", "ps", "mu", "likelihood", "x", "good_xs", "good_ps", "good_mu", "good_x"):
                getattr(bank, name)[i] = getattr(old, name)[row]
            assert bank.p is not None
            bank.p[i] = old.mixture_p()[row]
            t.kf.bank, t.kf.row = bank, i
        self.bank = bank
        return bank

    def _predict(self, tracks: list[Track], rows: list[int] | slice, time_s: float) -> None:
        """:meth:`Track.predict` of the live ``tracks`` (their bank ``rows``), all in one stacked step."""
        if not tracks:
            return
        steps = [t.step_to(time_s) for t in tracks]
        model, bank = self.model, self.bank
        moving = [k for k, dt in enumerate(steps) if dt > 0]
        if not moving:
            return
        ff = None
        if all(steps[k] == steps[moving[0]] for k in moving):
            f, q = model.step(steps[moving[0]])  # one step for all (the usual frame): broadcast
            ff = model.step_operator(steps[moving[0]])
        else:  # tracks held back (a revert) step further than the rest
            group = [model.step(steps[k]) for k in moving]
            f, q = np.stack([g[0] for g in group])[:, None], np.stack([g[1] for g in group])
        if len(moving) < len(tracks):
            rows = [tracks[k].kf.row for k in moving]
        xs, ps = kalman.imm_predict(bank.xs[rows], bank.ps[rows], bank.mu[rows], model.trans, f, q, ff)
        bank.set(rows, xs, ps, cov=self._mixture_innovations)
        for k in moving:
            tracks[k].time_s = float(time_s)

    def _update(
        self,
        live: list[Track],
        index: list[int],
        pairs: dict[int, int],
        innov: Innovations,
        scores: np.ndarray,
        h: np.ndarray,
    ) -> None:
        """:meth:`Track.update` of track ``live[i]`` (bank row ``index[i]``) with candidate ``j`` for every
        ``i: j`` of ``pairs``, all at once, from the frame's :class:`Innovations` (its filters, then the
        mixture)."""
        if not pairs:
            return
        bank = self.bank
        # All tracks in order (the usual frame) update the whole bank without copying it.
        sub: list[int] | slice = list(pairs)
        brows: list[int] | slice = [index[i] for i in pairs]
        if brows == list(range(bank.n)) and sub == list(range(len(live))):
            sub = brows = slice(None)
        cols = list(pairs.values())
        m = bank.m
        sel = (list(pairs), slice(None), cols)
        y, quad = innov.y[sel], innov.quad[sel]  # (n, M + 1, 2), (n, M + 1)
        # The normalised innovation squared for the windowed NIS test: against the mixture, or against the
        # best-fitting filter (nis_model = "best": a device that starts to move is judged by the manoeuvre
        # model, as its gate is, not by the resting model its mixture still mostly is).
        nis = quad[:, m] if self.settings.nis_model == "mixture" else quad[:, :m].min(axis=1)
        if innov.per_measurement:
            si, det, r = innov.pairs(list(pairs), cols, m)
        else:
            si, det, r = innov.si[sub, :m], innov.det[sub, :m], innov.r
        xs, ps = kalman.kf_correct(bank.xs[brows], bank.ps[brows], y[:, :m], innov.pht[sub, :m], si, h, r)
        like = kalman.likelihood(-0.5 * (quad[:, :m] + np.log((2 * np.pi) ** 2 * det)))
        mu = kalman.mode_posterior(bank.mu[brows], self.model.trans, like)
        bank.set(brows, xs, ps, mu)
        bank.likelihood[brows] = like
        for i, j, nis_k in zip(pairs, cols, nis.tolist(), strict=True):
            live[i].updated(nis_k, scores[j])

    def _adapt_meas_scale(self, innov: Innovations, pairs: dict[int, int], n_models: int) -> None:
        """Update :attr:`meas_scale` from this frame's assigned innovations (``meas_scale_memory`` > 0).

        Each pair's squared Mahalanobis distance against its mixture is chi-square with 2 degrees of freedom
        when ``R`` (and the motion model) is right; the median over the pairs (robust to one wrong
        association) against that distribution's median (``2 ln 2``) says by how much the innovation
        covariance is too small or large. The scale follows it in the log, smoothed by ``meas_scale_memory``,
        within ``[1, meas_scale_max]``: never below the covariance the measurements came with (a resting
        device's noise is not averaged away for less).
        """
        cfg = self.settings
        if cfg.meas_scale_memory <= 0 or not pairs:
            return
        quad = innov.quad[list(pairs), n_models, list(pairs.values())]
        ratio = float(np.median(quad)) / (2 * math.log(2))
        target = min(max(self.meas_scale * ratio, 1.0), cfg.meas_scale_max)
        a = cfg.meas_scale_memory
        self.meas_scale = float(np.exp(a * math.log(self.meas_scale) + (1 - a) * math.log(target)))

    def _constellation_reset(
        self,
        live: list[Track],
        pred_mm: np.ndarray | None,
        cand: np.ndarray,
        scores: np.ndarray,
        geometry: PlaneGeometry,
        time_s: float,
        events: list[TrackEvent],
        resets: list[tuple[int, int]],
        close: np.ndarray | None = None,
        device_like: np.ndarray | None = None,
    ) -> set[int] | None:
        """Apply :func:`constellation_jump` to the live tracks and this frame's device-like candidates.

        The check takes the tracks with a settled velocity (three updates since their start). On a jump no
        identity holds: each track the displacement puts on a candidate restarts there under a
        new id (appended to ``resets``), every other live track is ``lost`` at its last good state (and
        re-acquired later under a new id), and a ``constellation_jump`` event says so (appended to
        ``events``). ``pred_mm (n_live, 2)``: where this frame should measure each live track (None: none);
        ``close (n_live, K)`` which candidates lie within ``gate_min_mm`` of it, and ``device_like (K,)``
        (:meth:`_device_like`), if at hand. Returns the candidates taken, or None when there was no jump.
        """
        like = self._device_like(scores) if device_like is None else device_like
        # Only tracks whose velocity has settled (three updates since a start) predict well enough to tell
        # a jump: a just (re)started one predicts no motion at all, and would see one in any moving frame.
        settled = [i for i, t in enumerate(live) if t.n_updates >= 3]
        if len(settled) < 2 or np.count_nonzero(like) < 2:
            return None
        cfg = self.settings
        if cfg.constellation_jump_mm <= 0:
            return None
        if pred_mm is None:
            return None
        if close is not None:
            # The usual frame: every settled track has a device-like candidate within gate_min_mm, so no
            # displacement can be supported by more tracks than staying put (constellation_jump's own exit).
            near = (close & like).any(axis=1)
            near = near if len(settled) == len(live) else near[settled]
            if np.count_nonzero(near) == len(near):
                return None
        strong = np.flatnonzero(like)
        pred = pred_mm[settled]  # predicted_plane_mm of them all at once
        # Over a gap (dropped frames) smooth motion drifts from the prediction as fast as the constellation
        # may accelerate: the jump must be longer than that drift too.
        gap_s = max(0.0, float(time_s) - max(live[i].good_time_s for i in settled))
        min_jump_mm = cfg.constellation_jump_mm + 0.5 * cfg.constellation_accel_mm_s2 * gap_s**2
        found = constellation_jump(pred, cand[strong], min_jump_mm, cfg.gate_min_mm)
        if found is None:
            return None
        shift, placed = found
        pairs = {settled[i]: k for i, k in placed.items()}
        lost_ids = []
        for i, t in enumerate(live):
            k = pairs.get(i)
            if k is not None:
                j = int(strong[k])
                resets.append((t.id, self._restart(t, geometry, cand[j], scores[j], time_s)))
            else:
                lost_ids.append(t.id)
                t.revert()
                t.state = DeviceState.LOST
                t.score = 0.0
        jump_mm = float(np.linalg.norm(shift))
        events.append(
            TrackEvent(
                "constellation_jump",
                None,
                f"{len(pairs)} of {len(live)} devices jumped together by {jump_mm:.1f} mm in one frame: "
                f"identities reset",
                {
                    "jump_mm": round(jump_mm, 3),
                    "limit_mm": round(min_jump_mm, 3),
                    "gap_s": round(gap_s, 3),
                    "devices": len(pairs),
                    "lost_ids": ",".join(str(i) for i in lost_ids),
                },
            )
        )
        return {int(strong[k]) for k in pairs.values()}

    def _diverged(self, t: Track, check_name: str, value: float, limit: float) -> TrackEvent:
        t.revert()
        t.state = DeviceState.LOST
        t.score = 0.0
        return TrackEvent(
            "track_diverged",
            t.id,
            f"device {t.id} lost: {check_name} {value:.4g} beyond {limit:.4g}",
            {"check": check_name, "value": float(value), "limit": float(limit)},
        )

    def _remember_score(self, score: float) -> None:
        m = self.settings.score_memory
        self.reference_score = m * self.reference_score + (1 - m) * float(score)

    def _restart(self, t: Track, geometry: PlaneGeometry, plane_mm: np.ndarray, score: float, time_s: float) -> int:
        """Restart ``t`` at a candidate as a new device (identity not guaranteed); returns the new id."""
        # Replace the in-plane components, keep the out-of-plane estimate.
        h, offset = measurement_matrix(geometry)
        rows = h[:, :3]
        base = t.position_mm
        t.reset(base + rows.T @ (plane_mm + offset - rows @ base), time_s)
        t.id = self.next_id
        self.next_id += 1
        t.score = float(score)
        t.state = DeviceState.REACQUIRED
        return t.id

    def _reacquire(
        self,
        lost: list[Track],
        geometry: PlaneGeometry,
        cand: np.ndarray,
        scores: np.ndarray,
        taken: set[int],
        proven: set[int],
        time_s: float,
    ) -> tuple[list[TrackEvent], list[tuple[int, int]]]:
        """Give strong free candidates to lost tracks. Only a lone device (``n_devices == 1``) keeps its id,
        when its candidate is the one device-like candidate within its reach; one of several always gets a
        new id (``identity_reset``): which device came back cannot be proven from one frame."""
        cfg = self.settings
        others = [t.predicted_plane_mm(geometry) for t in self.tracks if t.state != DeviceState.LOST]
        strong = self._device_like(scores)
        free = []
        for j in range(len(cand)):
            if j in taken or not strong[j]:
                continue
            if others and np.min(np.linalg.norm(np.asarray(others) - cand[j], axis=-1)) < cfg.min_separation_mm:
                continue
            free.append(j)
        if not free:
            return [], []
        last = np.stack([geometry.to_plane_mm(t.position_mm) for t in lost])
        cost = assignment_cost(last / self.pixel_mm, cand[free] / self.pixel_mm, scores[free])
        pool = [j for j in range(len(cand)) if strong[j] and j not in proven]
        reach = self._reachable(lost, cand[pool], geometry, time_s)
        # Every device without a proven update this frame (coasting, lost in this step, restarted) may own a
        # pool candidate: the elimination holds only if none of them could have reached it.
        unproven = [t for t in self.tracks if t.state != DeviceState.TRACKING and t not in lost]
        # asarray: numpy's stubs type any(axis=0) as a scalar or an array; it is the (n_pool,) array
        claimed = (
            np.asarray(self._reachable(unproven, cand[pool], geometry, time_s).any(axis=0))
            if unproven
            else np.zeros(len(pool), dtype=bool)
        )
        events, resets = [], []
        for i, k in assign(cost).items():
            t, j = lost[i], free[k]
            p = pool.index(j)
            # Elimination among several devices was measured to fail (10x live soak: a lost device's own peak
            # missing, a neighbour's taken by elimination), so only a lone device keeps its id.
            if (
                self.n_devices == 1
                and reach[i, p]
                and reach[i].sum() == 1
                and reach[:, p].sum() == 1
                and not claimed[p]
            ):
                h, offset = measurement_matrix(geometry)
                rows = h[:, :3]
                base = t.position_mm
                t.reset(base + rows.T @ (cand[j] + offset - rows @ base), time_s)
                t.score = float(scores[j])
                t.state = DeviceState.REACQUIRED
                events.append(TrackEvent("track_reacquired", t.id, f"device {t.id} re-acquired"))
            else:
                old = t.id
                resets.append((old, self._restart(t, geometry, cand[j], scores[j], time_s)))
        return events, resets
