"""ML refinement on the raw k-space: against the crlb reference, several devices jointly, the bound, the stages."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pipelines_helpers import BlobTemplate, blob_frame_spokes, spoke_k, synthetic_frames

from smarttrack.pipelines import crlb
from smarttrack.pipelines.chain import ChainConfigError, ConfigureError, Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.ml_refinement import (
    false_alarm_log_lr,
    likelihood_model,
    refine_ml,
    subtract_reference_background,
)
from smarttrack.pipelines.tracking import measurement_covariances
from smarttrack.simulation.sequence import small_header

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
POSITIONS = np.array([[-10.3, 5.6], [12.2, -8.7]])  # px, stationary
AMPLITUDE = np.array([[1.0, 0.6j], [0.8, 0.5], [0.7j, 0.4]])  # (echoes, coils)


@pytest.fixture(scope="module")
def spokes():
    """A small-protocol frame's raw spokes of three echoes and an analytic template at them."""
    header = small_header()
    _, k, t = blob_frame_spokes(header, BlobTemplate(header))
    return header, t, k


def _signal(t, k, positions, amplitudes):
    """(E, C, P, S) of devices at ``positions`` (D, 2) px with amplitudes (D, E, C)."""
    out = 0
    for r, a in zip(positions, amplitudes, strict=True):
        out = out + a[:, :, None, None] * (t * np.exp(-2j * np.pi * (k @ r)))[:, None]
    return out


def test_one_device_gives_crlbs_ml_position(spokes):
    _, t, k = spokes
    rng = np.random.default_rng(1)
    data = _signal(t, k, [np.array([3.3, -2.1])], [AMPLITUDE])
    data = data + 0.05 * (rng.standard_normal(data.shape) + 1j * rng.standard_normal(data.shape))
    sigma = np.array([1.0, 1.5])
    ref = crlb.ml_position(data, t, k, np.array([3.0, -2.3]), sigma, n_iter=20)
    fit = refine_ml(data.reshape(3, 2, -1), likelihood_model(t, k), [[3.0, -2.3]], sigma, n_iter=6)
    np.testing.assert_allclose(fit.positions_px[0], ref, atol=1e-4)
    # The Fisher at the estimate is the bound's closed form with the fitted amplitudes.
    amps = crlb.fit_amplitudes(data, t, k, fit.positions_px[0])
    np.testing.assert_allclose(fit.fisher_px[0], crlb.position_fisher_px(t, k, amps, sigma), rtol=1e-3)


def test_the_models_spread_is_the_bounds(spokes):
    """The model's ``W Cov(k)``, taken from its moments, is crlb.template_spread's, samples left out too."""
    _, t, k = spokes
    keep = np.linalg.norm(k, axis=-1) >= 0.04
    model = likelihood_model(t, k, keep)
    want = crlb.template_spread(np.where(keep, t, 0), k)
    np.testing.assert_allclose(model.spread, want, rtol=1e-6)  # measured 5e-8: float32 |T|^2 there


def test_close_devices_are_refined_jointly(spokes):
    """Two devices 3 px apart, noise-free: one alone is pulled by the other, the joint fit finds both."""
    _, t, k = spokes
    truth = np.array([[2.0, 1.0], [5.0, 1.0]])
    amps = np.stack([AMPLITUDE, 0.8 * AMPLITUDE[:, ::-1]])
    data = _signal(t, k, truth, amps)
    alone = crlb.ml_position(data, t, k, truth[0], 1.0, n_iter=20)
    assert np.linalg.norm(alone - truth[0]) > 0.05
    start = truth + [[0.3, -0.2], [-0.25, 0.3]]
    fit = refine_ml(data.reshape(3, 2, -1), likelihood_model(t, k), start, n_iter=10)
    # Each device's own Newton block converges linearly when they overlap this much; float32 sums end it.
    np.testing.assert_allclose(fit.positions_px, truth, atol=2e-3)
    assert np.all(fit.log_lr > 0)


def test_left_out_samples_do_not_count(spokes):
    """A background at low k moves the fit; with those samples left out it does not."""
    _, t, k = spokes
    truth = np.array([[1.5, -0.5]])
    data = _signal(t, k, truth, [AMPLITUDE])
    kk = np.linalg.norm(k, axis=-1)
    background = 40 * np.exp(-((kk / 0.02) ** 2))[:, None] * np.exp(1j * np.array([0.3, 1.2]))[None, :, None, None]
    keep = kk >= 0.08
    start = truth + 0.2
    biased = refine_ml((data + background).reshape(3, 2, -1), likelihood_model(t, k), start, n_iter=8)
    clean = refine_ml((data + background).reshape(3, 2, -1), likelihood_model(t, k, keep), start, n_iter=8)
    assert np.linalg.norm(biased.positions_px - truth) > 10 * np.linalg.norm(clean.positions_px - truth)
    np.testing.assert_allclose(clean.positions_px, truth, atol=1e-3)


def _disc(k: np.ndarray, centre_px, radius_px: float) -> np.ndarray:
    """Spectrum of a uniform disc at raw k (..., 2) cycles/pixel: its sharp edge reaches past any low-k cut."""
    from scipy.special import j1

    x = 2 * np.pi * radius_px * np.maximum(np.linalg.norm(k, axis=-1), 1e-12)
    return 2 * np.pi * radius_px**2 * j1(x) / x * np.exp(-2j * np.pi * (k @ np.asarray(centre_px, dtype=float)))


def test_a_background_proportional_to_the_reference_echo_is_removed(spokes):
    """An anatomy that is in each echo a complex multiple per coil of the reference echo's moves the fit; the
    reference's least-squares scales recover the multiples and the cleaned data give the truth, with the
    device's own reference-echo signal coming along."""
    _, t, k = spokes
    truth = np.array([[1.5, -0.5]])
    data = _signal(t, k, truth, [AMPLITUDE])
    coil = np.array([1.0, 0.7 - 0.3j])
    anatomy = 30 * coil[:, None, None] * _disc(k[0], [6.0, -4.0], 20.0)[None]  # (C, P, S) on the echoes' samples
    beta = np.array([[0.05, 0.04j], [0.03 - 0.02j, 0.035], [0.02j, 0.025]])  # (echoes, coils)
    reference = anatomy + data[0]  # with a device signal of its own
    noisy = data + beta[:, :, None, None] * anatomy[None]
    model = likelihood_model(t, k, np.linalg.norm(k, axis=-1) >= 0.04)
    start = truth + 0.2
    biased = refine_ml(noisy.reshape(3, 2, -1), model, start, n_iter=8)
    cleaned, fitted = subtract_reference_background(noisy.reshape(3, 2, -1), reference.reshape(2, -1))
    clean = refine_ml(cleaned, model, start, n_iter=8)
    np.testing.assert_allclose(fitted, beta, atol=1e-3)
    assert np.linalg.norm(biased.positions_px - truth) > 10 * np.linalg.norm(clean.positions_px - truth)
    np.testing.assert_allclose(clean.positions_px, truth, atol=1e-2)
    # Jointly with the device's amplitudes on the likelihood's samples, from a start 0.2 px off: the same.
    joint = refine_ml(noisy.reshape(3, 2, -1), model, start, reference=reference.reshape(2, -1), n_iter=8)
    np.testing.assert_allclose(joint.background_scale, beta, atol=1e-3)
    np.testing.assert_allclose(joint.positions_px, truth, atol=1e-2)
    with pytest.raises(ValueError, match="same coils and samples"):
        subtract_reference_background(noisy.reshape(3, 2, -1), reference.reshape(2, -1)[:1])
    with pytest.raises(ValueError, match="same coils and samples"):
        refine_ml(noisy.reshape(3, 2, -1), model, start, reference=reference.reshape(2, -1)[:1])


def test_the_joint_background_scale_is_the_least_squares_of_devices_and_reference(spokes):
    """refine_ml's reference multiples are those of an explicit least-squares fit of each echo and coil on the
    devices' models at the start and the reference on the likelihood's samples (numpy's lstsq), and its
    positions those of the fit on the data so cleaned: the multiples taken from the first evaluation's
    products, the cleaned data never formed."""
    _, t, k = spokes
    truth = np.array([[1.5, -0.5], [8.0, 3.0]])
    data = _signal(t, k, truth, [AMPLITUDE, 0.7 * AMPLITUDE])
    coil = np.array([1.0, 0.7 - 0.3j])
    anatomy = 30 * coil[:, None, None] * _disc(k[0], [6.0, -4.0], 20.0)[None]  # (C, P, S)
    beta = np.array([[0.05, 0.04j], [0.03 - 0.02j, 0.035], [0.02j, 0.025]])
    noisy = (data + beta[:, :, None, None] * anatomy[None]).reshape(3, 2, -1)
    reference = (anatomy + data[0]).reshape(2, -1)
    model = likelihood_model(t, k, np.linalg.norm(k, axis=-1) >= 0.04)
    start = truth + 0.2
    fit = refine_ml(noisy, model, start, reference=reference, n_iter=8)
    used = np.linalg.norm(k, axis=-1).reshape(3, -1) >= 0.04
    models = t.reshape(3, 1, -1) * np.exp(-2j * np.pi * (k.reshape(3, -1, 2) @ start.T)).transpose(0, 2, 1)
    expected = np.empty((3, 2), complex)
    for e in range(3):
        for c in range(2):
            basis = np.concatenate([models[e].T, np.where(used[e], reference[c], 0)[:, None]], axis=1)
            expected[e, c] = np.linalg.lstsq(basis[used[e]], noisy[e, c][used[e]], rcond=None)[0][-1]
    np.testing.assert_allclose(fit.background_scale, expected, rtol=1e-4, atol=1e-6)
    cleaned = (noisy - expected[:, :, None] * reference[None]).astype(np.complex64)
    np.testing.assert_allclose(refine_ml(cleaned, model, start, n_iter=8).positions_px, fit.positions_px, atol=1e-5)
    # One reference per echo (the stage's, once the motion shift moved it) gives the same as one for all.
    per_echo = refine_ml(noisy, model, start, reference=np.broadcast_to(reference, noisy.shape), n_iter=8)
    np.testing.assert_allclose(per_echo.positions_px, fit.positions_px, atol=1e-9)


def test_errors_follow_the_bound(spokes):
    """200 noise draws: the error covariance is the inverse Fisher (trace within 20 %)."""
    _, t, k = spokes
    truth = np.array([[1.2, 2.4]])
    clean = _signal(t, k, truth, [AMPLITUDE])
    sigma = np.array([0.6, 0.9])
    model = likelihood_model(t, k)
    rng = np.random.default_rng(5)
    errs, fishers = [], []
    for _ in range(200):
        noise = (rng.standard_normal(clean.shape) + 1j * rng.standard_normal(clean.shape)) / np.sqrt(2)
        data = clean + noise * sigma[None, :, None, None]
        fit = refine_ml(data.reshape(3, 2, -1), model, truth, sigma)
        errs.append(fit.positions_px[0] - truth[0])
        fishers.append(fit.fisher_px[0])
    bound = np.trace(np.linalg.inv(crlb.position_fisher_px(t, k, AMPLITUDE, sigma)))
    assert 0.8 < np.trace(np.cov(np.array(errs).T)) / bound < 1.2
    assert 0.9 < np.mean([np.trace(np.linalg.inv(f)) for f in fishers]) / bound < 1.1


def test_false_alarm_threshold_from_the_noise(spokes):
    """On noise alone (sigma known) the fitted log likelihood ratio exceeds ``false_alarm_log_lr(p)`` at least
    p of the time and at most 4 p (the fit's search over position: measured 0.26 at p = 0.1); a device of the
    test's amplitudes is far above the 1e-6 threshold."""
    _, t, k = spokes
    sigma = np.array([0.6, 0.9])
    model = likelihood_model(t, k)
    rng = np.random.default_rng(8)
    start = np.array([[1.2, 2.4]])
    lr = []
    for _ in range(300):
        noise = (rng.standard_normal((3, 2, *k.shape[1:3])) + 1j * rng.standard_normal((3, 2, *k.shape[1:3]))) / 2**0.5
        lr.append(refine_ml((noise * sigma[None, :, None, None]).reshape(3, 2, -1), model, start, sigma).log_lr[0])
    rate = np.mean(np.array(lr) > false_alarm_log_lr(0.1, 3, 2))
    assert 0.1 <= rate < 0.4
    clean = _signal(t, k, start, [AMPLITUDE])
    device = refine_ml(clean.reshape(3, 2, -1), model, start, sigma).log_lr[0]
    assert device > 10 * false_alarm_log_lr(1e-6, 3, 2)
    with pytest.raises(ValueError, match="p must be"):
        false_alarm_log_lr(0.0, 3, 2)


def _chain(insert_ml: bool = True, tracker: dict | None = None, product: list | None = None, **ml):
    data = read_chain_data(CONFIGS / "spheres.toml")
    data["n_devices"] = 2
    del data["template"]
    stages = [{"name": "noise_estimation"}] if insert_ml else []
    for stage in data["stage"]:
        if stage["name"] in ("noise_estimation", "ml_refinement"):
            continue  # the shipped chain's own: this test places them (or leaves them out)
        stages.append(stage)
        if stage["name"] == "peak_refinement" and insert_ml:
            stages.append({"name": "ml_refinement", **ml})
        if stage["name"] == "tracker":
            stage.update(tracker or {})
        if stage["name"] == "echo_product" and product is not None:
            stage["echoes"] = product
    data["stage"] = stages
    return parse_chain(data, "x.toml")


@pytest.fixture(scope="module")
def stream():
    header = small_header()
    template = BlobTemplate(header)
    frames = list(synthetic_frames(header, template, lambda t: POSITIONS, 8, noise=0.05))
    return header, template, frames


def _errors(pipe, header, frames):
    errs, results = [], []
    for frame, truth in frames:
        res = pipe.process(frame.__class__(**{**frame.__dict__, "outputs": {}}))
        results.append(res)
        cand = res.outputs["candidates_mm"]
        for p in truth * np.asarray(header.pixel_mm):
            errs.append(np.min(np.linalg.norm(cand - p, axis=1)))
    return np.array(errs), results


def test_stage_in_the_chain_refines_the_peaks_and_gives_their_covariance(stream):
    header, template, frames = stream
    plain = Pipeline(_chain(False), templates=template)
    plain.configure(header)
    # The synthetic stream's echo-1 anatomy is in no other echo and its devices are strong in echo 1: not the
    # white-marker physics the echo-1 reference assumes (test_stage_removes_the_reference_echos_background).
    ml = Pipeline(_chain(True, tracker={"measurement_noise": "fisher"}, background_echo=-1), templates=template)
    ml.configure(header)
    base, _ = _errors(plain, header, frames)
    refined, results = _errors(ml, header, frames)
    assert np.sqrt(np.mean(refined**2)) < 0.7 * np.sqrt(np.mean(base**2))
    out = results[-1].outputs
    sigma_true = (
        0.05
        * np.sqrt(2)
        * np.mean(
            [
                np.abs(
                    template.echo_kspace(e, spoke_k(header, frames[0][0].angles_rad, frames[0][0].centers)[e])
                ).mean()
                for e in range(header.n_echoes)
            ]
        )
    )
    np.testing.assert_allclose(out["noise_sigma"], sigma_true, rtol=0.1)
    cov = out["candidates_cov_mm2"]
    assert cov.shape == (len(out["candidates_mm"]), 2, 2)
    assert np.all(np.isfinite(cov[:2])) and np.all(np.linalg.eigvalsh(cov[:2]) > 0)
    assert np.all(np.isnan(cov[2:]))
    # The covariance says how far off the refined candidates are (within a factor 2 over 16 errors).
    predicted = np.sqrt(np.mean([np.trace(r.outputs["candidates_cov_mm2"][:2]) for r in results]))
    assert 0.5 < np.sqrt(np.mean(refined**2)) / predicted < 2.0
    assert all(len(r.poses) == 2 for r in results[1:])
    assert not [e for r in results for e in r.events if e.code == "stage_failed"]


def test_on_noise_alone_no_candidate_passes_and_no_track_starts(stream):
    """A plane without devices (a needle not yet in it): with the detection from the noise every refined
    candidate is noise, so are the weaker ones beyond them, and the tracker starts no track on the PC's peaks;
    with devices, the stream tracks as without the test."""
    header, template, frames = stream
    pipes = {fa: Pipeline(_chain(True, background_echo=-1, false_alarm_p=fa), templates=template) for fa in (0.0, 1e-6)}
    rng = np.random.default_rng(5)
    scale = 0.05 * np.abs(frames[0][0].kspace).mean()
    for fa, pipe in pipes.items():
        pipe.configure(header)
        for frame, _ in frames:
            shape = frame.kspace.shape
            noise = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64) * scale
            res = pipe.process(dataclasses.replace(frame, kspace=noise, outputs={}))
            if fa:
                assert len(res.outputs["candidates"]) == 0 and res.outputs["candidates_vetted"] is True
                assert res.poses == () and [e.code for e in res.events] == ["init_incomplete"]
        if not fa:
            assert [p.state for p in res.poses].count("tracking") >= 1  # without the test: a "device" on noise
    vetted = pipes[1e-6]
    vetted.configure(header)
    refined, results = _errors(vetted, header, frames)
    assert all(len(r.poses) == 2 for r in results[1:]) and np.max(refined) < 0.5 * min(header.pixel_mm)


def test_a_device_the_tested_candidates_do_not_support_starts_lost(stream):
    """Three devices in the chain, two in the plane: the two start tracking, the third starts lost (without the
    test it started tracking on a noise peak), and no pose of it says tracking."""
    header, template, frames = stream
    for fa, want in ((0.0, ["tracking"] * 3), (1e-6, ["tracking", "tracking", "lost"])):
        chain = dataclasses.replace(_chain(True, background_echo=-1, false_alarm_p=fa), n_devices=3)
        pipe = Pipeline(chain, templates=template)
        pipe.configure(header)
        results = [pipe.process(dataclasses.replace(f, outputs={})) for f, _ in frames]
        assert [p.state for p in results[0].poses] == want
        if fa:
            assert all(p.state != "tracking" for r in results for p in r.poses if p.id == 2)
            started = [e for e in results[0].events if e.code == "tracking_initialized"]
            assert len(started) == 1 and "2 supported" in started[0].message


def test_stage_removes_the_reference_echos_background(stream):
    """Echo 1 holds a sharp-edged anatomy (and noise), echoes 2-4 the devices and the anatomy times a complex
    factor per echo, as a white-marker dephasing leaves them: ``background_echo = 0`` takes it out again."""
    header, template, frames = stream
    factor = np.array([0.04, 0.03j, 0.025 - 0.01j])
    rng = np.random.default_rng(3)
    cases: dict[str, list] = {"plain": [], "anatomy": []}
    for frame, truth in frames:
        anatomy = 10 * _disc(spoke_k(header, frame.angles_rad, frame.centers)[0], [8.0, -5.0], 20.0)  # (P, S)
        for label, scale in (("plain", 0.0), ("anatomy", 1.0)):
            k = frame.kspace.copy()
            k[0] = anatomy + 0.5 * (rng.standard_normal(k[0].shape) + 1j * rng.standard_normal(k[0].shape))
            for e, f in enumerate(factor, 1):
                part = scale * f * anatomy
                k[e] += (part[..., ::-1] if header.is_echo_reversed(e) else part)[None]  # as acquired
            cases[label].append((frame.__class__(**{**frame.__dict__, "kspace": k.astype(np.complex64)}), truth))
    rms = {}
    for label, echo in (("plain", -1), ("anatomy", -1), ("anatomy", 0)):
        pipe = Pipeline(_chain(True, product=[1, 2, 3], background_echo=echo), templates=template)
        pipe.configure(header)
        errors, results = _errors(pipe, header, cases[label])
        assert not [e for r in results for e in r.events if e.code == "stage_failed"]
        rms[(label, echo)] = np.sqrt(np.mean(errors**2))
    assert rms[("anatomy", 0)] < 0.1 * rms[("anatomy", -1)]  # measured 0.005 against 0.083 mm
    assert rms[("anatomy", 0)] < 2.0 * rms[("plain", -1)]  # 0.003 mm: echo 1's noise comes along


def test_stage_configuration_errors(stream):
    header, template, _ = stream
    with pytest.raises(ChainConfigError, match="background_echo"):
        _chain(True, background_echo=1)  # one of the echoes used
    with pytest.raises(ConfigureError, match="background_echo 7"):
        Pipeline(_chain(True, background_echo=7), templates=template).configure(header)
    with pytest.raises(ConfigureError, match="background_k_min"):
        Pipeline(_chain(True, background_k_min=[0.1, 0.2]), templates=template).configure(header)
    # The tracker's declared data flow: 'fisher' consumes candidates_cov_mm2, which only ml_refinement produces.
    with pytest.raises(ChainConfigError, match="'tracker'.*candidates_cov_mm2.*ml_refinement"):
        _chain(False, tracker={"measurement_noise": "fisher"})


def test_measurement_covariances_fall_back_to_the_constant():
    default = np.eye(2) * 0.25**2
    cov = np.array([np.eye(2) * 0.01, np.full((2, 2), np.nan), [[1.0, 2.0], [2.0, 1.0]]])
    out = measurement_covariances(cov, default, 3)
    np.testing.assert_array_equal(out[0], np.eye(2) * 0.01)
    np.testing.assert_array_equal(out[1], default)
    np.testing.assert_array_equal(out[2], default)  # not positive definite


def test_off_centre_reversed_echoes_are_fitted_at_their_own_k():
    """A bipolar readout's reversed echoes one raw sample off centre: two echo groups, each its own k."""
    header = dataclasses.replace(small_header(), echo_center_samples=(64.0, 65.0, 64.0, 65.0))
    template = BlobTemplate(header)
    frames = list(synthetic_frames(header, template, lambda t: POSITIONS, 4, noise=0.05))
    errors = {}
    for insert in (False, True):
        pipe = Pipeline(_chain(insert), templates=template)
        pipe.configure(header)
        errors[insert], results = _errors(pipe, header, frames)
        assert not [e for r in results for e in r.events if e.code == "stage_failed"]
    assert len(next(iter(pipe.ctx.patterns)).groups) == 2
    assert np.sqrt(np.mean(errors[True] ** 2)) < 0.5 * np.sqrt(np.mean(errors[False] ** 2))


def test_tracker_weighs_each_candidate_by_its_own_covariance():
    """A measurement 1 mm off the resting tracks: the one given a small covariance moves its track further,
    a NaN covariance is the constant's."""
    from smarttrack.pipelines.tracking import Tracker, TrackerSettings
    from smarttrack.protocol.messages import CORONAL

    moved = {}
    for label, cov in {"small": np.eye(2) * 0.02**2, "constant": np.full((2, 2), np.nan), "none": None}.items():
        tracker = Tracker(TrackerSettings(meas_std_mm=0.25), 1, pixel_mm=1.0)
        tracker.initialize(np.zeros((1, 3)), np.ones(1), 0.0)
        for i in range(1, 6):  # at rest at the origin: a confident prediction
            tracker.step(0.1 * i, CORONAL, np.zeros((1, 2)), np.ones(1))
        tracker.step(0.6, CORONAL, np.array([[1.0, 0.0]]), np.ones(1), meas_cov_mm2=None if cov is None else cov[None])
        moved[label] = float(tracker.tracks[0].position_mm[0])
    assert moved["constant"] == pytest.approx(moved["none"], abs=1e-12)
    assert moved["none"] + 0.2 < moved["small"] < 1.0  # 0.02 mm against 0.25 mm: nearly all the way


def test_a_covariance_that_is_not_positive_definite_is_named_and_replaced(stream):
    """A refinement's non-positive-definite covariance reaches the tracker as the constant, with an event."""
    header, template, frames = stream
    pipe = Pipeline(_chain(True, tracker={"measurement_noise": "fisher"}), templates=template)
    pipe.configure(header)
    for frame, _ in frames[:-1]:
        pipe.process(frame.__class__(**{**frame.__dict__, "outputs": {}}))
    last = frames[-1][0]
    frame = last.__class__(**{**last.__dict__, "outputs": {}})
    *before, tracker = pipe.stages
    assert tracker.name == "tracker"
    for stage in before:
        stage.process(frame, pipe.ctx)
    frame.outputs["candidates_cov_mm2"][0] = [[1.0, 2.0], [2.0, 1.0]]  # eigenvalues 3 and -1
    tracker.process(frame, pipe.ctx)
    named = [e for e in frame.outputs["events"] if e.code == "covariance_not_positive_definite"]
    assert len(named) == 1 and named[0].context["candidates"] == "0"
    assert len(frame.outputs["poses"]) == 2
