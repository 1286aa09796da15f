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
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import IMMEstimator, KalmanFilter
from scipy.optimize import linear_sum_assignment

from smarttrack.protocol.messages import DeviceState, PlaneGeometry

__all__ = [
    "MotionModel",
    "Track",
    "TrackEvent",
    "Tracker",
    "TrackerSettings",
    "assign",
    "assignment_cost",
    "measurement_matrix",
    "motion_coupling",
]

_FORBIDDEN = 1e12  # cost of a gated-out pair: never chosen over a real one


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
    return {int(r): int(c) for r, c in zip(rows, cols, strict=True) if allowed is None or allowed[r, c]}


MOTION_MODELS = ("white_noise_acceleration", "imm", "paper")


@dataclass(frozen=True)
class MotionModel:
    """Kalman noise settings of a track, in mm and s.

    ``kind``: ``"white_noise_acceleration"`` (Q from ``accel_std_mm_s2``, the discrete white-noise model);
    ``"imm"`` (an interacting-multiple-model estimator of two such models, ``accel_low_std_mm_s2`` for a
    device at rest or gliding and ``accel_std_mm_s2`` for manoeuvres, switching with probability
    ``imm_switch_prob`` per frame: it averages a resting device's noise away and still follows a jerk);
    or ``"paper"`` (Appendix A: position std ``paper_pos_std_px_s * dt`` px, velocity std
    ``paper_vel_std_px_s2 * dt`` px/s, with ``pixel_mm`` converting). ``meas_std_mm``: std of one
    measured position per in-plane axis.
    """

    kind: str = "white_noise_acceleration"
    accel_std_mm_s2: float = 400.0
    accel_low_std_mm_s2: float = 5.0
    imm_switch_prob: float = 0.05
    meas_std_mm: float = 0.25
    init_pos_std_mm: float = 2.0
    init_vel_std_mm_s: float = 30.0
    pixel_mm: float = 1.2
    paper_pos_std_px_s: float = 1.0
    paper_vel_std_px_s2: float = 10.0

    def __post_init__(self) -> None:
        if self.kind not in MOTION_MODELS:
            raise ValueError(f"motion model kind must be one of {MOTION_MODELS}, got {self.kind!r}")
        for name in ("accel_std_mm_s2", "accel_low_std_mm_s2", "meas_std_mm", "init_pos_std_mm",
                     "init_vel_std_mm_s", "pixel_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.imm_switch_prob < 0.5:
            raise ValueError(f"imm_switch_prob must be in (0, 0.5), got {self.imm_switch_prob}")

    def transition(self, dt_s: float) -> np.ndarray:
        """(6, 6) state transition for state ``[x, y, z, vx, vy, vz]``."""
        f = np.eye(6)
        f[:3, 3:] = dt_s * np.eye(3)
        return f

    def process_noise(self, dt_s: float, accel_std_mm_s2: float | None = None) -> np.ndarray:
        """(6, 6) process noise covariance for a step of ``dt_s`` seconds."""
        if self.kind == "paper":
            pos = (self.paper_pos_std_px_s * dt_s * self.pixel_mm) ** 2
            vel = (self.paper_vel_std_px_s2 * dt_s * self.pixel_mm) ** 2
            return np.diag([pos] * 3 + [vel] * 3)
        std = self.accel_std_mm_s2 if accel_std_mm_s2 is None else accel_std_mm_s2
        return _white_noise_q(round(dt_s, 9), float(std))

    def measurement_noise(self) -> np.ndarray:
        std = 0.5 * self.pixel_mm if self.kind == "paper" else self.meas_std_mm
        return np.eye(2) * std**2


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


def _inv(a: np.ndarray) -> np.ndarray:
    """Matrix inverse, in closed form for 2 x 2 (the innovation covariance; np.linalg.inv costs ~10 us)."""
    if a.shape != (2, 2):
        return np.linalg.inv(a)
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    if det == 0 or not np.isfinite(det):
        return np.linalg.inv(a)  # raises LinAlgError as filterpy expects of its inv
    return np.array([[a[1, 1], -a[0, 1]], [-a[1, 0], a[0, 0]]]) / det


class _KalmanFilter(KalmanFilter):
    """filterpy's KalmanFilter with the Gaussian log-likelihood of its innovation in closed form.

    filterpy evaluates it through ``scipy.stats.multivariate_normal`` (~0.1 ms a call, the IMM needs one
    per model per update); for the 2-element innovation ``-(y^T S^-1 y + log det(2 pi S)) / 2`` is the
    same number (checked against filterpy in the tests) in microseconds. The inverse of ``S`` in
    ``update`` goes through filterpy's ``inv`` hook, set to the 2 x 2 closed form.
    """

    def __init__(self, dim_x: int, dim_z: int):
        super().__init__(dim_x=dim_x, dim_z=dim_z)
        self.inv = _inv

    @property
    def log_likelihood(self) -> float:
        if self._log_likelihood is None:
            y = np.asarray(self.y, dtype=np.float64).reshape(-1)
            s = np.asarray(self.S, dtype=np.float64)
            if s.shape == (2, 2):
                det = float(s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0])
                if det > 0:
                    quad = float(s[1, 1] * y[0] ** 2 - (s[0, 1] + s[1, 0]) * y[0] * y[1] + s[0, 0] * y[1] ** 2) / det
                    self._log_likelihood = -0.5 * (quad + np.log((2 * np.pi) ** 2 * det))
                else:
                    self._log_likelihood = -np.inf
            else:
                sign, logdet = np.linalg.slogdet(2 * np.pi * s)
                self._log_likelihood = -0.5 * (float(y @ np.linalg.solve(s, y)) + logdet) if sign > 0 else -np.inf
        return self._log_likelihood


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
    """One device: a filterpy ``KalmanFilter`` (state ``[x, y, z, vx, vy, vz]`` mm, mm/s) and its state.

    Parameters
    ----------
    track_id : int
        Stable device id reported in poses.
    position_mm : (3,) float
        Initial scanner position.
    time_s : float
        Time of that position (s since measurement start).
    model : MotionModel
        Noise settings.
    """

    def __init__(self, track_id: int, position_mm: np.ndarray, time_s: float, model: MotionModel):
        position_mm = np.asarray(position_mm, dtype=np.float64).reshape(-1)
        if position_mm.shape != (3,) or not np.all(np.isfinite(position_mm)):
            raise ValueError(f"track position must be 3 finite scanner mm, got {position_mm}")
        self.id = int(track_id)
        self.model = model
        n_filters = 2 if model.kind == "imm" else 1
        self.filters = [_KalmanFilter(dim_x=6, dim_z=2) for _ in range(n_filters)]
        self.imm: IMMEstimator | None = None
        self.time_s = float(time_s)
        self.state = DeviceState.TRACKING
        self.n_missed = 0
        self.score = 0.0
        self.reset(position_mm, time_s)

    def reset(self, position_mm: np.ndarray, time_s: float) -> None:
        """Restart the filter at a position with zero velocity and the initial uncertainty."""
        m = self.model
        for f in self.filters:
            f.x = np.concatenate([np.asarray(position_mm, dtype=np.float64), np.zeros(3)])
            f.P = np.diag([m.init_pos_std_mm**2] * 3 + [m.init_vel_std_mm_s**2] * 3)
            f.R = m.measurement_noise()
        if m.kind == "imm":
            p = m.imm_switch_prob
            self.imm = IMMEstimator(self.filters, mu=[0.5, 0.5], M=np.array([[1 - p, p], [p, 1 - p]]))
            self.imm.x, self.imm.P = self.filters[0].x.copy(), self.filters[0].P.copy()
        self.time_s = float(time_s)
        self.n_missed = 0

    @property
    def kf(self) -> KalmanFilter | IMMEstimator:
        """The estimator whose ``x`` / ``P`` are the track's state (the IMM mixture for ``"imm"``)."""
        return self.imm if self.imm is not None else self.filters[0]

    @property
    def position_mm(self) -> np.ndarray:
        return self.kf.x[:3].copy()

    @property
    def velocity_mm_s(self) -> np.ndarray:
        return self.kf.x[3:].copy()

    def predict(self, time_s: float) -> None:
        """Advance the filter to ``time_s`` (no-op for a step of zero; a step back is an error)."""
        dt = float(time_s) - self.time_s
        if dt < -1e-9:
            raise ValueError(
                f"track {self.id}: frame time {time_s:.4f} s is before the last update {self.time_s:.4f} s"
            )
        if dt > 0:
            f_mat = self.model.transition(dt)
            if self.imm is None:
                self.filters[0].predict(F=f_mat, Q=self.model.process_noise(dt))
            else:
                stds = (self.model.accel_low_std_mm_s2, self.model.accel_std_mm_s2)
                for f, std in zip(self.filters, stds, strict=True):
                    f.F, f.Q = f_mat, self.model.process_noise(dt, std)
                self.imm.predict()
            self.time_s = float(time_s)

    def predicted_plane_mm(self, geometry: PlaneGeometry, coupling: np.ndarray | None = None) -> np.ndarray:
        """(2,) in-plane (u, v) mm where this frame should measure the device."""
        h, offset = measurement_matrix(geometry, coupling)
        return h @ self.kf.x - offset

    def innovation_distance(
        self, plane_mm: np.ndarray, geometry: PlaneGeometry, coupling: np.ndarray | None = None
    ) -> np.ndarray:
        """Mahalanobis distances (K,) of in-plane measurements ``(K, 2)`` mm from the prediction.

        With an IMM, each model's own prediction counts and the smallest distance is kept: a device at rest
        for a while has all its probability on the low-noise model, and a sudden manoeuvre must still pass
        the gate of the manoeuvre model.
        """
        h, offset = measurement_matrix(geometry, coupling)
        z = np.asarray(plane_mm, dtype=np.float64).reshape(-1, 2) + offset
        r = self.model.measurement_noise()
        out = None
        for est in self.filters if self.imm is not None else [self.filters[0]]:
            s = h @ est.P @ h.T + r
            innov = z - h @ est.x
            d = np.sqrt(np.einsum("ki,ij,kj->k", innov, _inv(s), innov))
            out = d if out is None else np.minimum(out, d)
        return out

    def update(
        self, plane_mm: np.ndarray, geometry: PlaneGeometry, score: float, coupling: np.ndarray | None = None
    ) -> None:
        """Correct with one in-plane measurement (2,) mm of this plane (``coupling``: see motion_coupling)."""
        h, offset = measurement_matrix(geometry, coupling)
        z = np.asarray(plane_mm, dtype=np.float64) + offset
        if self.imm is None:
            self.filters[0].update(z, H=h)
        else:
            for f in self.filters:
                f.H = h
            self.imm.update(z)
        self.n_missed = 0
        self.score = float(score)

    def coast(self) -> None:
        """No measurement this frame: keep the prediction (filterpy ``update(None)``)."""
        if self.imm is None:
            self.filters[0].update(None)
        self.n_missed += 1
        self.score = 0.0


@dataclass(frozen=True)
class TrackEvent:
    """Something a :class:`Tracker` step changed: ``code`` is ``"track_lost"`` or ``"track_reacquired"``."""

    code: str
    track_id: int
    message: str


@dataclass(frozen=True)
class TrackerSettings:
    """Assignment, gating and loss handling of a :class:`Tracker`.

    ``gate_sigma``: a candidate is only given to a track within this Mahalanobis distance of its predicted
    measurement, or within ``gate_min_mm``; ``max_coast_frames``: frames a track may go without a
    measurement before it is ``lost``; a lost track is re-acquired from a candidate not taken by a live track,
    at least ``min_separation_mm`` from every live track and scoring ``reacquire_min_score`` times the
    running reference score of accepted detections.
    """

    n_devices: int = 1
    gate_sigma: float = 4.0
    gate_min_mm: float = 2.0
    max_coast_frames: int = 2
    reacquire_min_score: float = 0.25
    min_separation_mm: float = 4.0
    score_memory: float = 0.9

    def __post_init__(self) -> None:
        if self.n_devices < 1:
            raise ValueError(f"n_devices must be >= 1, got {self.n_devices}")
        if self.gate_sigma <= 0 or self.gate_min_mm < 0 or self.min_separation_mm < 0:
            raise ValueError("gate_sigma must be positive, gate_min_mm and min_separation_mm non-negative")
        if self.max_coast_frames < 0:
            raise ValueError(f"max_coast_frames must be >= 0, got {self.max_coast_frames}")
        if not 0 <= self.score_memory < 1:
            raise ValueError(f"score_memory must be in [0, 1), got {self.score_memory}")


class Tracker:
    """All devices of one measurement: Hungarian assignment of candidates, coasting, loss, re-acquisition.

    Plain and stateful: ``initialize`` once with the first positions, then ``step`` per frame with that
    frame's candidates in its plane's (u, v) mm.
    """

    def __init__(self, settings: TrackerSettings, model: MotionModel):
        self.settings = settings
        self.model = model
        self.tracks: list[Track] = []
        self.reference_score = 0.0

    @property
    def initialized(self) -> bool:
        return bool(self.tracks)

    def initialize(self, positions_mm: np.ndarray, scores: np.ndarray, time_s: float) -> None:
        """Start one track per row of ``positions_mm: (n_devices, 3)`` scanner mm (strongest first)."""
        positions_mm = np.asarray(positions_mm, dtype=np.float64).reshape(-1, 3)
        if positions_mm.shape[0] != self.settings.n_devices:
            raise ValueError(f"{positions_mm.shape[0]} initial positions for {self.settings.n_devices} devices")
        self.tracks = [Track(i, p, time_s, self.model) for i, p in enumerate(positions_mm)]
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        self.reference_score = float(np.median(scores)) if scores.size else 0.0
        for t, s in zip(self.tracks, scores, strict=False):
            t.score = float(s)

    def step(
        self, time_s: float, geometry: PlaneGeometry, candidates_mm: np.ndarray, scores: np.ndarray,
        coupling: np.ndarray | None = None,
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
        """
        if not self.initialized:
            raise RuntimeError("Tracker.step before initialize")
        cfg = self.settings
        cand = np.asarray(candidates_mm, dtype=np.float64).reshape(-1, 2)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if scores.shape[0] != cand.shape[0]:
            raise ValueError(f"{scores.shape[0]} scores for {cand.shape[0]} candidates")
        for t in self.tracks:
            t.predict(time_s)
        events: list[TrackEvent] = []
        live = [t for t in self.tracks if t.state != DeviceState.LOST]
        lost = [t for t in self.tracks if t.state == DeviceState.LOST]
        taken: set[int] = set()
        pairs: dict[int, int] = {}
        if live and len(cand):
            pred = np.stack([t.predicted_plane_mm(geometry, coupling) for t in live])
            cost = assignment_cost(pred / self.model.pixel_mm, cand / self.model.pixel_mm, scores)
            dist_mm = np.linalg.norm(pred[:, None] - cand[None], axis=-1)
            maha = np.stack([t.innovation_distance(cand, geometry, coupling) for t in live])
            pairs = assign(cost, (maha <= cfg.gate_sigma) | (dist_mm <= cfg.gate_min_mm))
        for i, t in enumerate(live):
            j = pairs.get(i)
            if j is not None:
                t.update(cand[j], geometry, scores[j], coupling)
                taken.add(j)
                t.state = DeviceState.TRACKING
                self._remember_score(scores[j])
                continue
            t.coast()
            if t.n_missed > cfg.max_coast_frames:
                t.state = DeviceState.LOST
                events.append(TrackEvent("track_lost", t.id, f"device {t.id} lost after {t.n_missed} frames"))
            else:
                t.state = DeviceState.COASTING
        for t in lost:
            t.coast()
        if lost and len(cand):
            events += self._reacquire(lost, geometry, cand, scores, taken, time_s)
        return events

    def _remember_score(self, score: float) -> None:
        m = self.settings.score_memory
        self.reference_score = m * self.reference_score + (1 - m) * float(score)

    def _reacquire(
        self, lost: list[Track], geometry: PlaneGeometry, cand: np.ndarray, scores: np.ndarray,
        taken: set[int], time_s: float,
    ) -> list[TrackEvent]:
        cfg = self.settings
        others = [t.predicted_plane_mm(geometry) for t in self.tracks if t.state != DeviceState.LOST]
        free = []
        for j in range(len(cand)):
            if j in taken or scores[j] < cfg.reacquire_min_score * self.reference_score:
                continue
            if others and np.min(np.linalg.norm(np.asarray(others) - cand[j], axis=-1)) < cfg.min_separation_mm:
                continue
            free.append(j)
        if not free:
            return []
        last = np.stack([t.predicted_plane_mm(geometry) for t in lost])
        cost = assignment_cost(last / self.model.pixel_mm, cand[free] / self.model.pixel_mm, scores[free])
        events = []
        for i, k in assign(cost).items():
            t, j = lost[i], free[k]
            # Replace the in-plane components, keep the out-of-plane estimate.
            h, offset = measurement_matrix(geometry)
            rows = h[:, :3]
            pos = t.position_mm + rows.T @ (cand[j] + offset - rows @ t.position_mm)
            t.reset(pos, time_s)
            t.score = float(scores[j])
            t.state = DeviceState.REACQUIRED
            events.append(TrackEvent("track_reacquired", t.id, f"device {t.id} re-acquired"))
        return events
