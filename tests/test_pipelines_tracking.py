import itertools

import numpy as np
import pytest

from smarttrack.pipelines.tracking import (
    MotionModel,
    Track,
    Tracker,
    TrackerSettings,
    assign,
    assignment_cost,
    motion_coupling,
)
from smarttrack.protocol.messages import CORONAL, SAGITTAL, DeviceState


def test_assign_matches_brute_force_on_a_known_case():
    rng = np.random.default_rng(6)
    cost = rng.uniform(1, 10, size=(4, 6))
    pairs = assign(cost)
    best = min(itertools.permutations(range(6), 4), key=lambda p: sum(cost[i, j] for i, j in enumerate(p)))
    assert pairs == dict(enumerate(best))


def test_assignment_cost_prefers_close_strong_candidates():
    pred = np.array([[0.0, 0.0], [10.0, 0.0]])
    cands = np.array([[10.5, 0.0], [0.5, 0.0], [0.2, 0.0]])
    scores = np.array([1.0, 1.0, 0.1])
    cost = assignment_cost(pred, cands, scores)
    np.testing.assert_allclose(cost[0], [11.5, 1.5, 12.0])
    assert assign(cost) == {0: 1, 1: 0}
    with pytest.raises(ValueError, match="positive"):
        assignment_cost(pred, cands, -scores)


def test_assign_leaves_gated_out_tracks_unassigned():
    cost = np.array([[1.0, 2.0], [1.5, 9.0]])
    allowed = np.array([[True, False], [False, False]])
    assert assign(cost, allowed) == {0: 0}


def test_track_follows_constant_velocity_motion():
    model = MotionModel(accel_std_mm_s2=10.0, meas_std_mm=0.2)
    track = Track(0, np.zeros(3), 0.0, model)
    rng = np.random.default_rng(7)
    v = np.array([30.0, 0.0, -20.0])  # mm/s in x, z: coronal plane (u = x, v = z)
    for i in range(1, 40):
        t = 0.1 * i
        track.predict(t)
        z = np.array([v[0] * t, v[2] * t]) + rng.normal(0, 0.2, 2)
        track.update(z, CORONAL, 1.0)
    np.testing.assert_allclose(track.velocity_mm_s[[0, 2]], v[[0, 2]], atol=3.0)
    np.testing.assert_allclose(track.position_mm[[0, 2]], v[[0, 2]] * 3.9, atol=0.4)
    with pytest.raises(ValueError, match="before the last update"):
        track.predict(1.0)


def test_track_in_two_planes_updates_all_three_axes():
    track = Track(0, np.zeros(3), 0.0, MotionModel())
    target = np.array([3.0, -4.0, 5.0])
    for i in range(1, 21):
        plane = CORONAL if i % 2 else SAGITTAL
        track.predict(0.1 * i)
        track.update(plane.to_plane_mm(target), plane, 1.0)
    np.testing.assert_allclose(track.position_mm, target, atol=0.1)


def test_tracker_coasts_loses_and_reacquires():
    settings = TrackerSettings(n_devices=2, max_coast_frames=1)
    tracker = Tracker(settings, MotionModel())
    pos = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    tracker.initialize(pos, np.array([1.0, 1.0]), 0.0)
    cands = CORONAL.to_plane_mm(pos)
    tracker.step(0.1, CORONAL, cands, np.ones(2))
    assert [t.state for t in tracker.tracks] == [DeviceState.TRACKING] * 2
    # Device 1 disappears for two frames: coasting, then lost.
    tracker.step(0.2, CORONAL, cands[:1], np.ones(1))
    assert tracker.tracks[1].state == DeviceState.COASTING
    events = tracker.step(0.3, CORONAL, cands[:1], np.ones(1))
    assert tracker.tracks[1].state == DeviceState.LOST
    assert [(e.code, e.track_id) for e in events] == [("track_lost", 1)]
    # It comes back elsewhere: re-acquired there, device 0 keeps its identity.
    moved = np.array([cands[0], [-25.0, 10.0]])
    events = tracker.step(0.4, CORONAL, moved, np.ones(2))
    assert [(e.code, e.track_id) for e in events] == [("track_reacquired", 1)]
    assert tracker.tracks[1].state == DeviceState.REACQUIRED
    np.testing.assert_allclose(tracker.tracks[1].position_mm, [-25.0, 0.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(tracker.tracks[0].position_mm, [0.0, 0.0, 0.0], atol=0.05)
    tracker.step(0.5, CORONAL, moved, np.ones(2))
    assert tracker.tracks[1].state == DeviceState.TRACKING


def test_paper_motion_model_lags_behind_acceleration():
    # The paper's fixed noise settings against 40 mm/s back-and-forth motion: the tuned model follows.
    t = np.arange(1, 60) * 0.1
    u = 40.0 / (2 * np.pi / 2.0) * np.sin(2 * np.pi * t / 2.0)  # 2 s period, peak speed 40 mm/s
    errors = {}
    for kind in ("paper", "white_noise_acceleration"):
        track = Track(0, np.zeros(3), 0.0, MotionModel(kind=kind))
        err = []
        for ti, ui in zip(t, u, strict=True):
            track.predict(ti)
            track.update(np.array([ui, 0.0]), CORONAL, 1.0)
            err.append(abs(track.position_mm[0] - ui))
        errors[kind] = np.mean(err[10:])
    assert errors["paper"] > 1.0
    assert errors["white_noise_acceleration"] < 0.3


def test_motion_coupling_matches_brute_force_least_squares():
    # Oracle: intersect the profiles' constraints n_j . p = n_j . (d + v tau_j) by least squares.
    rng = np.random.default_rng(8)
    angles = np.pi * np.arange(12) / 12 + 0.1
    tau = (np.arange(12) - 5.5) * 0.00846
    d, v = rng.normal(size=2), np.array([40.0, -10.0])
    n = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    p, *_ = np.linalg.lstsq(n, n @ d + (n * v).sum(axis=1) * tau, rcond=None)
    b = motion_coupling(angles, tau)
    np.testing.assert_allclose(p, d + b @ v, atol=1e-12)
    assert 0.2 < np.linalg.norm(b @ v) < 1.0  # a real effect at 40 mm/s: several tenths of a mm
    np.testing.assert_allclose(motion_coupling(angles, np.zeros(12)), 0.0)
    with pytest.raises(ValueError, match="direction"):
        motion_coupling(np.zeros(5), np.arange(5.0))


def test_closed_form_likelihood_matches_filterpy():
    from filterpy.kalman import KalmanFilter

    from smarttrack.pipelines.tracking import _KalmanFilter

    rng = np.random.default_rng(10)
    ours, ref = _KalmanFilter(dim_x=6, dim_z=2), KalmanFilter(dim_x=6, dim_z=2)
    h = np.zeros((2, 6))
    h[0, 0] = h[1, 2] = 1.0
    p0 = np.diag(rng.uniform(0.5, 2.0, 6))
    for kf in (ours, ref):
        kf.x = np.arange(6.0)
        kf.P = p0.copy()
        kf.R = np.eye(2) * 0.1
        kf.update(np.array([0.7, 1.4]), H=h)
    assert ours.log_likelihood == pytest.approx(ref.log_likelihood, rel=1e-10)
    np.testing.assert_allclose(ours.x, ref.x, rtol=1e-12)  # the closed-form inverse of S in update
    np.testing.assert_allclose(ours.P, ref.P, rtol=1e-12, atol=1e-15)
