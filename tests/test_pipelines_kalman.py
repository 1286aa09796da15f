"""The stacked Kalman / IMM steps (pipelines.kalman) and the Tracker built on them, against filterpy."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter

from smarttrack.pipelines import kalman
from smarttrack.pipelines.tracking import Tracker, TrackerSettings, measurement_matrix, motion_model
from smarttrack.protocol.messages import CORONAL, SAGITTAL, DeviceState

N_DEVICES = 5


def _filterpy_imm(x0: np.ndarray, p0: np.ndarray, model) -> IMMEstimator:
    filters = []
    m = model.trans.shape[0]
    for _ in range(m):
        kf = KalmanFilter(dim_x=6, dim_z=2)
        kf.x, kf.P, kf.R = x0.copy(), p0.copy(), model.measurement_noise()
        filters.append(kf)
    return IMMEstimator(filters, mu=[1.0 / m] * m, M=model.trans.copy())


def _assert_same(xs, ps, mu, like, ref: IMMEstimator, like_ref=True) -> None:
    for m, kf in enumerate(ref.filters):
        np.testing.assert_allclose(xs[m], kf.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ps[m], kf.P, rtol=1e-9, atol=1e-9)
        if like_ref:
            assert like[m] == pytest.approx(kf.likelihood, rel=1e-9)
    np.testing.assert_allclose(mu, ref.mu, rtol=1e-9, atol=1e-12)


def _random_cov(rng: np.random.Generator) -> np.ndarray:
    """A positive definite (2, 2) measurement covariance (mm^2) of 0.03-0.4 mm stds, correlated."""
    a = rng.normal(0, 1, (2, 2))
    q, _ = np.linalg.qr(a)
    return q @ np.diag(rng.uniform(0.03, 0.4, 2) ** 2) @ q.T


@pytest.mark.parametrize("per_measurement", [False, True], ids=["constant_r", "per_measurement_r"])
def test_stacked_imm_of_five_devices_matches_filterpy(per_measurement):
    """Five devices of two models each, every device its own plane, coupling and time step: one stacked
    predict and update per step against five filterpy IMMEstimators (with each measurement its own R:
    filterpy's ``update(z, R=r)``)."""
    model = motion_model(TrackerSettings(model="imm"), pixel_mm=1.2)
    rng = np.random.default_rng(21)
    x0 = np.concatenate([rng.uniform(-30, 30, (N_DEVICES, 3)), np.zeros((N_DEVICES, 3))], axis=1)
    p0 = np.diag([4.0] * 3 + [900.0] * 3)
    refs = [_filterpy_imm(x, p0, model) for x in x0]
    xs = np.repeat(x0[:, None], 2, axis=1)
    ps = np.broadcast_to(p0, (N_DEVICES, 2, 6, 6)).copy()
    mu = np.full((N_DEVICES, 2), 0.5)
    switched = np.zeros(N_DEVICES, bool)
    for i in range(30):
        dts = 0.1 * (1 + (np.arange(N_DEVICES) + i) % 3)  # devices held back step further
        f = np.stack([model.step(dt)[0] for dt in dts])[:, None]
        q = np.stack([model.step(dt)[1] for dt in dts])
        xs, ps = kalman.imm_predict(xs, ps, mu, model.trans, f, q)
        hs, zs = [], []
        for n, ref in enumerate(refs):
            for kf, qm in zip(ref.filters, q[n], strict=True):
                kf.F, kf.Q = f[n, 0], qm
            ref.predict()
            plane = CORONAL if (n + i) % 2 else SAGITTAL
            h, _ = measurement_matrix(plane, rng.normal(0, 0.05, (2, 2)))
            jerk = 0.0 if i < 15 else 2.0 * (i - 15) * (n + 1)
            zs.append(h[:, :3] @ (x0[n, :3] + jerk) + rng.normal(0, 0.25, 2))
            hs.append(h)
        xc, pc = kalman.combine(xs, ps, mu)
        for n, ref in enumerate(refs):
            np.testing.assert_allclose(xc[n], ref.x, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(pc[n], ref.P, rtol=1e-9, atol=1e-9)
        rs = np.array([_random_cov(rng) for _ in range(N_DEVICES)]) if per_measurement else None
        r = model.r if rs is None else rs
        xs, ps, mu, like = kalman.imm_update(xs, ps, mu, model.trans, np.array(zs), np.array(hs), r)
        for n, ref in enumerate(refs):
            for kf in ref.filters:
                kf.H = hs[n]
                if rs is not None:
                    kf.R = rs[n]  # IMMEstimator.update takes no R: each filter's own
            ref.update(zs[n])
            _assert_same(xs[n], ps[n], mu[n], like[n], ref)
        switched |= mu[:, 1] > 0.5
    assert switched.all()  # every device's comparison covered a switch to the manoeuvre model


def test_single_model_steps_are_filterpys_kalman_filter():
    model = motion_model(TrackerSettings(model="white_noise_acceleration"), pixel_mm=1.2)
    rng = np.random.default_rng(22)
    ref = KalmanFilter(dim_x=6, dim_z=2)
    ref.x, ref.P, ref.R = np.zeros(6), np.eye(6) * 10.0, model.measurement_noise()
    xs, ps, mu = np.zeros((1, 1, 6)), np.eye(6)[None, None] * 10.0, np.ones((1, 1))
    h, _ = measurement_matrix(CORONAL, np.eye(2) * 0.01)
    for i in range(10):
        f, q = model.step(0.1)
        xs, ps = kalman.imm_predict(xs, ps, mu, model.trans, f, q)
        ref.predict(F=f, Q=q[0])
        z = np.array([3.0 * i, -1.0 * i]) + rng.normal(0, 0.25, 2)
        xs, ps, mu, like = kalman.imm_update(xs, ps, mu, model.trans, z[None], h, model.r)
        ref.update(z, H=h)
        np.testing.assert_allclose(xs[0, 0], ref.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ps[0, 0], ref.P, rtol=1e-9, atol=1e-9)
        assert like[0, 0] == pytest.approx(ref.likelihood, rel=1e-9) and mu[0, 0] == 1.0


@pytest.mark.parametrize(
    ("per_measurement", "three_models"),
    [(False, False), (True, False), (True, True)],
    ids=["constant_r", "per_measurement_r", "three_models_nis_best"],
)
def test_tracker_of_five_devices_matches_filterpy_per_device(per_measurement, three_models):
    """The Tracker's one-stack-per-frame path on five moving devices (coupling on, one device missing in some
    frames) gives every device the states, covariances, mode probabilities and likelihoods of its own filterpy
    IMMEstimator fed the same measurements; with ``meas_cov_mm2``, each measurement of its own R (a NaN row:
    the constant), as filterpy's ``update(z, R=r, H=h)``. With a third model (``accel_mid_std_mm_s2``) and
    ``nis_model = "best"``, the NIS test's number is the best-fitting filter's."""
    extra = {"accel_mid_std_mm_s2": 30.0, "nis_model": "best"} if three_models else {}
    settings = TrackerSettings(model="imm", **extra)
    tracker = Tracker(settings, N_DEVICES, pixel_mm=1.2)
    model = tracker.model
    # 60 mm apart or more: every association is unambiguous, so every device keeps its id and its filter
    start = np.array([[-100.0, 0, -30], [-50, 0, 30], [0, 0, -30], [50, 0, 30], [100, 0, -30]])
    velocity = np.array([[20.0, 0, 0], [0, 0, -15], [-10, 0, 10], [5, 0, 0], [0, 0, 0]])
    tracker.initialize(start, np.ones(N_DEVICES), 0.0)
    p0 = np.diag([settings.init_pos_std_mm**2] * 3 + [settings.init_vel_std_mm_s**2] * 3)
    refs = [_filterpy_imm(np.concatenate([s, np.zeros(3)]), p0, model) for s in start]
    coupling = np.array([[0.004, -0.002], [0.001, 0.003]])
    h, _ = measurement_matrix(CORONAL, coupling)
    rng = np.random.default_rng(23)
    last_s = np.zeros(N_DEVICES)
    for i in range(1, 25):
        time_s = 0.1 * i
        truth = start + velocity * time_s
        seen = [n for n in range(N_DEVICES) if not (n == 2 and i % 4 == 0)]  # device 2 missed every 4th
        cand = truth[seen][:, [0, 2]] + rng.normal(0, 0.2, (len(seen), 2))
        order = rng.permutation(len(seen))
        r_seen = np.broadcast_to(model.measurement_noise(), (len(seen), 2, 2)).copy()
        cov = None
        if per_measurement:
            r_seen = np.array([_random_cov(rng) for _ in seen])
            cov = r_seen.copy()
            cov[i % len(seen)] = np.nan  # one candidate without its own covariance: the constant
            r_seen[i % len(seen)] = model.measurement_noise()
        events = tracker.step(
            time_s,
            CORONAL,
            cand[order],
            np.linspace(1.0, 0.5, len(seen)),
            coupling,
            None if cov is None else cov[order],
        )
        assert events == []
        for n, (t, ref) in enumerate(zip(tracker.tracks, refs, strict=True)):
            f, q = model.step(time_s - last_s[n])
            for kf, qm in zip(ref.filters, q, strict=True):
                kf.F, kf.Q, kf.H = f, qm, h
            ref.predict()
            last_s[n] = time_s
            if n in seen:
                z, r = cand[seen.index(n)], r_seen[seen.index(n)]
                # The NIS test's: against the mixture's prediction (or the best of the filters'), with this R
                priors = [(kf.x, kf.P) for kf in ref.filters] if three_models else [(ref.x, ref.P)]
                nis = [(z - h @ x) @ np.linalg.inv(h @ p @ h.T + r) @ (z - h @ x) for x, p in priors]
                assert t.nis[-1] == pytest.approx(min(nis), rel=1e-9)
                for kf in ref.filters:
                    kf.R = r
                ref.update(z)
                assert t.state == DeviceState.TRACKING
            else:
                assert t.state == DeviceState.COASTING
            _assert_same(t.kf.xs, t.kf.ps, t.kf.mu, t.kf.likelihood, ref, like_ref=n in seen)
            np.testing.assert_allclose(t.kf.x, ref.x, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(t.kf.P, ref.P, rtol=1e-9, atol=1e-9)
        # Gating numbers from the same filters: the closest model's Mahalanobis distance, and -2 log N under
        # the least certain model, computed here with np.linalg.inv / det.
        # With a covariance per measurement, the least certain model is each measurement's own.
        for t, ref in zip(tracker.tracks, refs, strict=True):
            quad, dets = [], []
            for kf in ref.filters:
                s_mat = h @ kf.P @ h.T + r_seen  # (K, 2, 2)
                y = cand - (h @ kf.x)
                quad.append(np.einsum("ki,kij,kj->k", y, np.linalg.inv(s_mat), y))
                dets.append(np.linalg.det(s_mat))
            np.testing.assert_allclose(
                t.innovation_distance(cand, CORONAL, coupling, cov), np.sqrt(np.min(quad, 0)), rtol=1e-9
            )
            w = np.argmax(dets, axis=0)
            k = np.arange(len(seen))
            np.testing.assert_allclose(
                t.innovation_nll(cand, CORONAL, coupling, cov),
                np.array(quad)[w, k] + np.log(np.array(dets)[w, k]),
                rtol=1e-9,
                atol=1e-9,
            )
