import itertools

import numpy as np
import pytest

from smarttrack.pipelines.registry import ParamError
from smarttrack.pipelines.tracking import (
    ImmEstimator,
    Track,
    Tracker,
    TrackerSettings,
    assign,
    assignment_cost,
    gaussian_log_likelihood,
    motion_coupling,
    motion_model,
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
    model = motion_model(TrackerSettings(accel_std_mm_s2=10.0, meas_std_mm=0.2), pixel_mm=1.2)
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
    track = Track(0, np.zeros(3), 0.0, motion_model(TrackerSettings(), pixel_mm=1.2))
    target = np.array([3.0, -4.0, 5.0])
    for i in range(1, 21):
        plane = CORONAL if i % 2 else SAGITTAL
        track.predict(0.1 * i)
        track.update(plane.to_plane_mm(target), plane, 1.0)
    np.testing.assert_allclose(track.position_mm, target, atol=0.1)


def test_tracker_coasts_loses_and_reacquires():
    tracker = Tracker(TrackerSettings(max_coast_frames=1), n_devices=2, pixel_mm=1.2)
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
    # It comes back elsewhere: re-acquired there under a new id (one of two devices: not provably device 1),
    # device 0 keeps its identity.
    moved = np.array([cands[0], [-25.0, 10.0]])
    events = tracker.step(0.4, CORONAL, moved, np.ones(2))
    assert [(e.code, e.context) for e in events] == [("identity_reset", {"old_ids": "1", "new_ids": "2"})]
    assert tracker.tracks[1].state == DeviceState.REACQUIRED and tracker.tracks[0].id == 0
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
        track = Track(0, np.zeros(3), 0.0, motion_model(TrackerSettings(model=kind), pixel_mm=1.2))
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


def test_tracker_settings_name_the_bad_key():
    with pytest.raises(ParamError, match="model"):
        TrackerSettings(model="constant_acceleration")
    for key, value in (("meas_std_mm", 0.0), ("gate_min_mm", -1.0), ("score_memory", 1.0), ("imm_switch_prob", 0.5)):
        with pytest.raises(ParamError) as err:
            TrackerSettings(**{key: value})
        assert err.value.key == key
    with pytest.raises(ValueError, match="n_devices"):
        Tracker(TrackerSettings(), n_devices=0, pixel_mm=1.2)


def test_closed_form_likelihood_matches_filterpy():
    from filterpy.kalman import KalmanFilter
    from filterpy.stats import logpdf

    from smarttrack.pipelines import kalman

    rng = np.random.default_rng(10)
    for _ in range(20):
        a = rng.normal(size=(2, 2))
        s = a @ a.T + 0.1 * np.eye(2)
        y = rng.normal(scale=2.0, size=2)
        assert gaussian_log_likelihood(y, s) == pytest.approx(logpdf(x=y, cov=s), rel=1e-10)
        assert gaussian_log_likelihood(np.append(y, 0.3), np.eye(3) * 0.7) == pytest.approx(
            logpdf(x=np.append(y, 0.3), cov=np.eye(3) * 0.7), rel=1e-10
        )
    assert gaussian_log_likelihood(np.ones(2), np.zeros((2, 2))) == -np.inf
    # On a filter's own innovation: the same number as filterpy's log_likelihood, and the stacked update
    # (closed-form inverse of S, Joseph form) the same posterior.
    h = np.zeros((2, 6))
    h[0, 0] = h[1, 2] = 1.0
    p0 = np.diag(rng.uniform(0.5, 2.0, 6))
    ref = KalmanFilter(dim_x=6, dim_z=2)
    ref.x, ref.P, ref.R = np.arange(6.0), p0.copy(), np.eye(2) * 0.1
    ref.update(np.array([0.7, 1.4]), H=h)
    x, p, y, s = kalman.kf_update(np.arange(6.0)[None], p0[None], np.array([[0.7, 1.4]]), h, np.eye(2) * 0.1)
    assert gaussian_log_likelihood(y[0], s[0]) == pytest.approx(ref.log_likelihood, rel=1e-10)
    assert kalman.log_likelihood2(y, s)[0] == pytest.approx(ref.log_likelihood, rel=1e-10)
    np.testing.assert_allclose(x[0], ref.x, rtol=1e-12)
    np.testing.assert_allclose(p[0], ref.P, rtol=1e-12, atol=1e-15)


def test_imm_estimator_matches_filterpy_imm():
    from filterpy.kalman import IMMEstimator, KalmanFilter

    model = motion_model(TrackerSettings(model="imm"), pixel_mm=1.2)
    x0, p0 = np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]), np.diag([4.0] * 3 + [900.0] * 3)
    ours = model.estimator(x0, p0)
    assert isinstance(ours, ImmEstimator)
    filters = []
    for _ in range(2):
        kf = KalmanFilter(dim_x=6, dim_z=2)
        kf.x, kf.P, kf.R = x0.copy(), p0.copy(), model.measurement_noise()
        filters.append(kf)
    p = model.settings.imm_switch_prob
    ref = IMMEstimator(filters, mu=[0.5, 0.5], M=np.array([[1 - p, p], [p, 1 - p]]))
    rng = np.random.default_rng(11)
    high = []
    for i in range(40):
        dt = 0.1
        f_mat, qs = model.transition(dt), model.process_noise(dt)
        ours.predict(f_mat, qs)
        for kf, q in zip(filters, qs, strict=True):
            kf.F, kf.Q = f_mat, q
        ref.predict()
        plane = CORONAL if i % 2 else SAGITTAL
        h = np.zeros((2, 6))
        h[:, :3] = [plane.read_dir, plane.phase_dir]
        # A jerk half-way: the mode probabilities must move to the manoeuvre model in both.
        z = h[:, :3] @ (x0[:3] + (0.0 if i < 20 else 3.0 * (i - 20))) + rng.normal(0, 0.25, 2)
        ours.update(z, h)
        for kf in filters:
            kf.H = h
        ref.update(z)
        np.testing.assert_allclose(ours.x, ref.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ours.mu, ref.mu, rtol=1e-9, atol=1e-12)
        high.append(ref.mu[1])
    assert max(high[:20]) < 0.5 < max(high[20:])  # the comparison covered a switch to the manoeuvre model
