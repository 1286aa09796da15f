"""Tracking accuracy against ground truth: position errors, identity swaps, losses and re-acquisition time.

Identities are fixed once, on the first evaluated frame, by the assignment of tracks to true devices that
minimises the total distance; every later error is measured against that identity, so a swap shows up as
error. A frame of a device is *lost* when its state is ``lost`` or its error exceeds ``loss_mm``; a loss
episode is a run of lost frames, and its re-acquisition time is its length. :func:`tracking_lag` measures how
far the tracked positions run behind the truth (the delay of their cross-correlation).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from smarttrack.protocol.messages import DeviceState

if TYPE_CHECKING:  # for annotations only
    from smarttrack.simulation.scenarios import GroundTruth

__all__ = [
    "AlignedTracks",
    "Evaluation",
    "Integrity",
    "Lag",
    "align_poses",
    "evaluate_integrity",
    "evaluate_lag",
    "evaluate_poses",
    "evaluate_tracks",
    "integrity_counts",
    "track_identity",
    "tracking_lag",
]


@dataclass(frozen=True)
class Evaluation:
    """Accuracy of one tracked stream (mm, frames, s)."""

    n_frames: int
    n_devices: int
    mean_mm: float
    p95_mm: float
    max_mm: float
    mean_tracked_mm: float  # over frames that are not lost
    identity_swaps: int
    frames_lost: int
    loss_episodes: int
    max_reacquire_frames: int
    max_reacquire_s: float
    unrecovered: int  # episodes still open at the end of the stream

    def as_dict(self) -> dict:
        return asdict(self)

    def text(self) -> str:
        return (
            f"frames {self.n_frames}  devices {self.n_devices}\n"
            f"error mean {self.mean_mm:.3f} mm  p95 {self.p95_mm:.3f} mm  max {self.max_mm:.3f} mm  "
            f"(tracked frames only: mean {self.mean_tracked_mm:.3f} mm)\n"
            f"identity swaps {self.identity_swaps}  frames lost {self.frames_lost}  "
            f"loss episodes {self.loss_episodes}  re-acquired within {self.max_reacquire_frames} frames "
            f"({self.max_reacquire_s:.2f} s)  unrecovered {self.unrecovered}"
        )


def track_identity(truth_mm: np.ndarray, estimate_mm: np.ndarray) -> np.ndarray:
    """The true device of each track: the one-to-one pairing that minimises the total distance.

    Parameters
    ----------
    truth_mm : (n_devices, d) float
        True positions of one frame (the first evaluated one).
    estimate_mm : (n_tracks, d) float
        Tracked positions of the same frame (n_tracks == n_devices).

    Returns
    -------
    (n_tracks,) int64 ``identity``: track ``i`` is device ``identity[i]``; ``truth[..., identity, :]`` lines
    the truth up with the tracks and ``estimate[..., np.argsort(identity), :]`` the tracks with the devices.
    """
    truth_mm = np.asarray(truth_mm, dtype=np.float64)
    estimate_mm = np.asarray(estimate_mm, dtype=np.float64)
    if truth_mm.ndim != 2 or estimate_mm.shape != truth_mm.shape:
        raise ValueError(f"truth {truth_mm.shape} and estimate {estimate_mm.shape} must both be (devices, d)")
    rows, cols = linear_sum_assignment(np.linalg.norm(estimate_mm[:, None] - truth_mm[None], axis=-1))
    identity = np.empty(truth_mm.shape[0], dtype=np.int64)
    identity[rows] = cols
    return identity


def evaluate_tracks(
    truth: np.ndarray,
    estimate: np.ndarray,
    states: np.ndarray,
    times_s: np.ndarray,
    loss_mm: float = 2.0,
) -> Evaluation:
    """Compare tracked positions with the truth, frame by frame.

    Parameters
    ----------
    truth : (n_frames, n_devices, d) float
        True positions (mm; d = 2 for in-plane, 3 for scanner coordinates) at each frame's mid-time.
    estimate : (n_frames, n_tracks, d) float
        Tracked positions of the same frames (n_tracks == n_devices).
    states : (n_frames, n_tracks) str
        DeviceState of each track.
    times_s : (n_frames,) float
        Frame mid-times.
    loss_mm : float
        Error above which a frame counts as lost.
    """
    truth = np.asarray(truth, dtype=np.float64)
    estimate = np.asarray(estimate, dtype=np.float64)
    states = np.asarray(states)
    times_s = np.asarray(times_s, dtype=np.float64)
    if truth.ndim != 3 or estimate.shape != truth.shape:
        raise ValueError(f"truth {truth.shape} and estimate {estimate.shape} must both be (frames, devices, d)")
    if states.shape != truth.shape[:2] or times_s.shape != truth.shape[:1]:
        raise ValueError(f"states {states.shape} / times {times_s.shape} do not match {truth.shape[:2]}")
    n_frames, n_dev = truth.shape[:2]
    if n_frames == 0:
        raise ValueError("no frames to evaluate")

    identity = track_identity(truth[0], estimate[0])
    err = np.linalg.norm(estimate - truth[:, identity], axis=-1)  # (frames, tracks)
    lost = (states == DeviceState.LOST) | (err > loss_mm)
    # A swap: a track sits on (within loss_mm of) another device than its own; counted when it starts.
    d_all = np.linalg.norm(estimate[:, :, None] - truth[:, None], axis=-1)  # (frames, tracks, devices)
    nearest = d_all.argmin(axis=-1)
    on_other = (nearest != identity[None]) & (d_all.min(axis=-1) < loss_mm)
    swaps = int(np.count_nonzero(on_other[0]) + np.count_nonzero(on_other[1:] & ~on_other[:-1]))
    episodes, longest, longest_s, open_runs = 0, 0, 0.0, 0
    for t in range(n_dev):
        run_start = None
        for f in range(n_frames):
            if lost[f, t] and run_start is None:
                run_start = f
            elif not lost[f, t] and run_start is not None:
                episodes += 1
                longest = max(longest, f - run_start)
                longest_s = max(longest_s, times_s[f] - times_s[run_start])
                run_start = None
        if run_start is not None:
            episodes += 1
            open_runs += 1
            longest = max(longest, n_frames - run_start)
    tracked = err[~lost]
    return Evaluation(
        n_frames=n_frames,
        n_devices=n_dev,
        mean_mm=float(err.mean()),
        p95_mm=float(np.percentile(err, 95)),
        max_mm=float(err.max()),
        mean_tracked_mm=float(tracked.mean()) if tracked.size else float("nan"),
        identity_swaps=swaps,
        frames_lost=int(lost.any(axis=1).sum()),
        loss_episodes=episodes,
        max_reacquire_frames=int(longest),
        max_reacquire_s=float(longest_s),
        unrecovered=open_runs,
    )


@dataclass(frozen=True)
class AlignedTracks:
    """Tracked poses next to the truth of the same frames (for evaluation and figures).

    ``truth``, ``estimate``: (n_frames, n_devices, d) mm; ``states``: (n_frames, n_devices) str;
    ``times_s``, ``frames``, ``planes``: (n_frames,).
    """

    truth: np.ndarray
    estimate: np.ndarray
    states: np.ndarray
    times_s: np.ndarray
    frames: np.ndarray
    planes: np.ndarray
    space: str


def align_poses(truth: GroundTruth, poses: list[dict], space: str = "auto") -> AlignedTracks:
    """Pair PoseFrame records (``smart-client replay``'s poses.jsonl) with a GroundTruth, frame by frame.

    ``space``: ``"plane"`` compares in-plane (u, v) mm, ``"scanner"`` 3D scanner mm; ``"auto"`` takes
    ``"scanner"`` when the poses come from more than one plane. Frames without poses (before the tracker
    is initialized) are left out; a frame whose device count differs from the truth is an error.
    """
    if space not in ("auto", "plane", "scanner"):
        raise ValueError(f"space must be 'auto', 'plane' or 'scanner', got {space!r}")
    by_key = {(f.plane, f.frame): f for f in truth.frames}
    if space == "auto":
        space = "scanner" if len({p["plane"] for p in poses}) > 1 else "plane"
    key = "position_mm" if space == "scanner" else "plane_mm"
    rows = []
    for i, rec in enumerate(poses):
        if not rec["devices"]:
            continue
        ft = by_key.get((rec["plane"], rec["frame"]))
        if ft is None:
            raise ValueError(f"poses line {i + 1}: no truth for plane {rec['plane']} frame {rec['frame']}")
        true = ft.position_mm if space == "scanner" else ft.plane_mm
        if len(rec["devices"]) != len(true):
            raise ValueError(f"poses line {i + 1}: {len(rec['devices'])} devices tracked, the truth has {len(true)}")
        rows.append(
            (
                true,
                [d[key] for d in rec["devices"]],
                [d["state"] for d in rec["devices"]],
                rec["acquisition_time_s"],
                rec["frame"],
                rec["plane"],
            )
        )
    if not rows:
        raise ValueError("no poses with devices to evaluate")
    t, e, s, ts, fr, pl = zip(*rows, strict=True)
    return AlignedTracks(
        np.asarray(t, float),
        np.asarray(e, float),
        np.asarray(s),
        np.asarray(ts, float),
        np.asarray(fr),
        np.asarray(pl),
        space,
    )


def evaluate_poses(truth: GroundTruth, poses: list[dict], space: str = "auto", loss_mm: float = 2.0) -> Evaluation:
    """:func:`evaluate_tracks` of PoseFrame records against a GroundTruth (see :func:`align_poses`)."""
    a = align_poses(truth, poses, space)
    return evaluate_tracks(a.truth, a.estimate, a.states, a.times_s, loss_mm)


@dataclass(frozen=True)
class Lag:
    """Delay of the tracked positions behind the truth, from their cross-correlation.

    ``lag_frames`` > 0: the estimate follows the truth late (the estimate at frame ``f`` is closest to the
    truth at ``f - lag_frames``); sub-frame by a parabola through the correlation peak. ``lag_ms`` is that
    times the frame period ``frame_s``. ``correlation``: the normalised correlation at the peak (near 1 for a
    well-defined lag). ``motion_mm``: RMS of the true positions about their means; below ``min_motion_mm``
    (a device at rest) there is nothing to correlate and ``lag_frames`` / ``lag_ms`` / ``correlation`` are NaN.
    """

    n_frames: int
    frame_s: float
    motion_mm: float
    lag_frames: float
    lag_ms: float
    correlation: float

    def as_dict(self) -> dict:
        return asdict(self)


def tracking_lag(
    truth: np.ndarray,
    estimate: np.ndarray,
    times_s: np.ndarray,
    max_lag_frames: int = 20,
    min_motion_mm: float = 0.5,
) -> Lag:
    """The cross-correlation delay of tracked positions against the truth, pooled over devices and axes.

    Parameters
    ----------
    truth, estimate : (n_frames, n_devices, d) float
        True and tracked positions (mm) of evenly spaced frames; tracks are paired with devices on the first
        frame (:func:`track_identity`).
    times_s : (n_frames,) float
        Frame times; their median step is the frame period.
    max_lag_frames : int
        Delays searched, ``-max_lag_frames .. max_lag_frames`` (a peak at either end is returned as that end:
        the lag is at least that long).
    min_motion_mm : float
        RMS motion below which no lag is defined.

    The correlation at delay ``l`` is the normalised (Pearson) correlation of ``estimate[f]`` with
    ``truth[f - l]`` over the frames where both exist, every device's and axis's mean over those frames
    removed and the products summed over devices and axes.
    """
    truth = np.asarray(truth, dtype=np.float64)
    estimate = np.asarray(estimate, dtype=np.float64)
    times_s = np.asarray(times_s, dtype=np.float64)
    if truth.ndim != 3 or estimate.shape != truth.shape or times_s.shape != truth.shape[:1]:
        raise ValueError(f"truth {truth.shape}, estimate {estimate.shape}, times {times_s.shape} do not match")
    n = truth.shape[0]
    if n < 4:
        raise ValueError(f"a lag needs at least 4 frames, got {n}")
    frame_s = float(np.median(np.diff(times_s)))
    x = truth[:, track_identity(truth[0], estimate[0])]
    motion = float(np.sqrt(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=-1))))
    nan = float("nan")
    if motion < min_motion_mm:
        return Lag(n, frame_s, motion, nan, nan, nan)
    max_lag = int(min(max_lag_frames, n - 3))
    lags = np.arange(-max_lag, max_lag + 1)
    corr = np.empty(lags.size)
    for i, lag in enumerate(lags):
        # estimate[f] against truth[f - lag] over the frames where both exist, each with its own means there
        # (the means of the whole run would bias a motion that is not periodic within the run)
        a, b = (estimate[lag:], x[: n - lag]) if lag >= 0 else (estimate[: n + lag], x[-lag:])
        a, b = a - a.mean(axis=0), b - b.mean(axis=0)
        corr[i] = np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b))
    j = int(np.argmax(corr))
    shift = 0.0
    if 0 < j < lags.size - 1:
        c0, c1, c2 = corr[j - 1], corr[j], corr[j + 1]
        denom = c0 - 2 * c1 + c2
        shift = 0.5 * (c0 - c2) / denom if denom < 0 else 0.0
    lag_frames = float(lags[j] + shift)
    return Lag(n, frame_s, motion, lag_frames, lag_frames * frame_s * 1e3, float(corr[j]))


def evaluate_lag(truth: GroundTruth, poses: list[dict], space: str = "auto", **kwargs: Any) -> Lag:
    """:func:`tracking_lag` of PoseFrame records against a GroundTruth (see :func:`align_poses`)."""
    a = align_poses(truth, poses, space)
    return tracking_lag(a.truth, a.estimate, a.times_s, **kwargs)


@dataclass(frozen=True)
class Integrity:
    """What a navigation client would have been told, against the truth (mm, counts).

    ``tracking_off``: ``tracking`` reports farther than ``off_mm`` from every true device (must be 0).
    ``silent_swaps``: times a device id moved onto another true device than the one it named before,
    with no ``identity_reset`` (ids are never reused after one, so every such move is silent; must be 0).
    ``tracking_p50_mm`` / ``tracking_p99_mm`` / ``tracking_max_mm``: error of the ``tracking`` reports.
    """

    frames_posed: int
    device_reports: int
    tracking_reports: int
    tracking_off: int
    tracking_p50_mm: float
    tracking_p99_mm: float
    tracking_max_mm: float
    silent_swaps: int
    identity_resets: int
    diverged: int

    def as_dict(self) -> dict:
        return asdict(self)

    def text(self) -> str:
        return (
            f"frames posed {self.frames_posed}  device reports {self.device_reports}  "
            f"tracking {self.tracking_reports}\n"
            f"tracking reports off > 2 mm {self.tracking_off}  error p50 {self.tracking_p50_mm:.3f} mm  "
            f"p99 {self.tracking_p99_mm:.3f} mm  max {self.tracking_max_mm:.3f} mm\n"
            f"silent swaps {self.silent_swaps}  identity resets {self.identity_resets}  "
            f"diverged {self.diverged}"
        )


def integrity_counts(
    rows: Iterable[tuple[np.ndarray, np.ndarray, list[str], Sequence[Hashable], str]], off_mm: float = 2.0
) -> dict[str, Any]:
    """The counts behind :class:`Integrity`, over frames given as ``(true (n, d), estimate (m, d), states (m,),
    ids (m,), label)``: ``tracking`` errors to the nearest true device, reports farther than ``off_mm``, and
    silent swaps (an id within ``off_mm`` of another true device than the one it named first; identity per
    frame by :func:`track_identity` when ``m == n``). ``where`` lists the first labels of both. An id is any
    hashable: ``(measurement_uid, id)`` where ids restart with every measurement.
    """
    named: dict[Hashable, int] = {}
    errors: list[float] = []
    posed = reports = off = swaps = 0
    where: list[str] = []
    for true, est, states, ids, label in rows:
        true = np.asarray(true, dtype=np.float64)
        est = np.asarray(est, dtype=np.float64)
        if not len(est):
            continue
        posed += 1
        identity = track_identity(true, est) if len(est) == len(true) else None
        for i, (state, dev_id) in enumerate(zip(states, ids, strict=True)):
            reports += 1
            dist = np.linalg.norm(true - est[i], axis=-1)
            if state == DeviceState.TRACKING:
                errors.append(float(dist.min()))
                if dist.min() > off_mm:
                    off += 1
                    where.append(f"off {label}")
            if state == DeviceState.LOST or identity is None or dist[identity[i]] > off_mm:
                continue  # a report on no device says nothing about identity (tracking_off counts it)
            key = dev_id.item() if isinstance(dev_id, np.generic) else dev_id
            if named.setdefault(key, int(identity[i])) != identity[i]:
                swaps += 1
                named[key] = int(identity[i])
                where.append(f"swap {label} id {dev_id} {state}")
    err = np.asarray(errors) if errors else np.full(1, np.nan)
    return {
        "frames_posed": posed,
        "device_reports": reports,
        "tracking_reports": len(errors),
        "tracking_off": off,
        "tracking_p50_mm": float(np.percentile(err, 50)),
        "tracking_p99_mm": float(np.percentile(err, 99)),
        "tracking_max_mm": float(err.max()),
        "silent_swaps": swaps,
        "where": where,
    }


def evaluate_integrity(
    truth: GroundTruth, poses: list[dict], event_codes: list[str] | tuple[str, ...] = (), off_mm: float = 2.0
) -> Integrity:
    """:class:`Integrity` of PoseFrame records (``pose_record`` dicts) against a GroundTruth.

    In scanner mm when the records have more than one plane, else in-plane (:func:`integrity_counts`).
    ``event_codes``: the codes of every event of the stream (counted).
    """
    by_key = {(f.plane, f.frame): f for f in truth.frames}
    key = "position_mm" if len({p["plane"] for p in poses}) > 1 else "plane_mm"

    def rows():
        for rec in poses:
            ft = by_key[(rec["plane"], rec["frame"])]
            devices = rec["devices"]
            yield (
                ft.position_mm if key == "position_mm" else ft.plane_mm,
                [d[key] for d in devices],
                [d["state"] for d in devices],
                [d["id"] for d in devices],
                f"{rec['plane']}/{rec['frame']}",
            )

    counts = integrity_counts(rows(), off_mm)
    counts.pop("where")
    codes = list(event_codes)
    return Integrity(**counts, identity_resets=codes.count("identity_reset"), diverged=codes.count("track_diverged"))
