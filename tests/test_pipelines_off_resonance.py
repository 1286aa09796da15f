"""The background field at the devices (pipelines/off_resonance.py): a device's frequency from its echoes, the
in-plane gradient across devices, the template's derivative in k, and the ML fit with the frequency modelled."""

from __future__ import annotations

import numpy as np
import pytest
from pipelines_helpers import BlobTemplate, blob_frame_spokes, spoke_k

from smarttrack.forward.timing import sample_times_s
from smarttrack.pipelines import crlb
from smarttrack.pipelines.ml_refinement import likelihood_model, refine_ml
from smarttrack.pipelines.off_resonance import (
    FieldGradient,
    off_resonance_hz,
    spoke_derivatives_by_differences,
    template_k_gradient,
)
from smarttrack.simulation.sequence import frame_profiles, small_header

TE_S = np.array([2.3e-3, 4.6e-3, 6.9e-3])  # three equally spaced echoes


def test_a_devices_frequency_comes_from_its_amplitudes_phase_across_the_echoes():
    freq = np.array([12.0, -35.0, 80.0])
    rng = np.random.default_rng(0)
    coil = rng.standard_normal((2, 3)) + 1j * rng.standard_normal((2, 3))  # (C, D): any coil phase and gain
    decay = np.array([1.0, 0.7, 0.5])[:, None, None]
    amps = decay * coil[None] * np.exp(-2j * np.pi * TE_S[:, None, None] * freq[None, None, :])
    np.testing.assert_allclose(off_resonance_hz(amps, TE_S), freq, atol=1e-9)
    # A bipolar readout's phase error, alternating with the echo, cancels in the slope of three echoes.
    bipolar = np.exp(0.2j * np.array([1, -1, 1]))[:, None, None]
    np.testing.assert_allclose(off_resonance_hz(amps * bipolar, TE_S), freq, atol=1e-9)
    assert np.all(off_resonance_hz(amps[:1], TE_S[:1]) == 0)  # one echo: no frequency
    assert np.all(off_resonance_hz(np.zeros((3, 2, 2)), TE_S) == 0)


def test_the_field_gradient_is_fitted_across_devices_and_frames():
    g = np.array([0.06, -0.14])  # Hz/pixel
    field = FieldGradient(memory=0.9, min_spread_px=4.0)
    assert field.gradient_hz_per_px() is None  # nothing seen
    line = np.array([[-10.0, 0.0], [0.0, 0.0], [10.0, 0.0]])
    field.add(line, 12.0 + line @ g)
    assert field.gradient_hz_per_px() is None  # devices on a line say nothing across it
    cross = np.array([[0.0, -12.0], [0.0, 12.0], [5.0, 3.0]])
    field.add(cross, 12.0 + cross @ g)
    np.testing.assert_allclose(field.gradient_hz_per_px(), g, atol=1e-12)
    field.add(np.array([[np.nan, 0.0]]), np.array([3.0]))  # a device without a position is left out
    np.testing.assert_allclose(field.gradient_hz_per_px(), g, atol=1e-12)
    with pytest.raises(ValueError, match="memory"):
        FieldGradient(memory=1.0)


def test_a_gradient_the_frequencies_do_not_support_is_shrunk_away():
    """Five devices over 20 frames, no gradient, frequencies with 20 Hz of noise: the least-squares gradient
    is noise, and what the template gets is shrunk by its own uncertainty; with the noise at 0.2 Hz over a
    real gradient, nearly all of it is kept."""
    rng = np.random.default_rng(3)
    pos = np.array([[0.0, -18.0], [0.0, 0.0], [17.0, -2.0], [-15.0, -1.0], [1.0, 14.0]])
    for g_true, noise_hz in ((np.zeros(2), 20.0), (np.array([0.06, 0.14]), 0.2)):
        field = FieldGradient(memory=0.98)
        for _ in range(20):
            field.add(pos, 12.0 + pos @ g_true + noise_hz * rng.standard_normal(5), np.full(5, 3.0))
        got = field.fit()
        assert got is not None
        g_ls, cov = got
        shrunk = field.gradient_hz_per_px()
        assert shrunk is not None
        if noise_hz > 1:
            assert np.linalg.norm(shrunk) < 0.5 * np.linalg.norm(g_ls)
        else:
            np.testing.assert_allclose(shrunk, g_true, rtol=0.05)
        # The scatter gives the covariance: the noise's own scale, 20 frames of five devices.
        assert np.sqrt(np.trace(cov)) == pytest.approx(
            noise_hz * np.sqrt(np.trace(np.linalg.inv(np.cov(pos.T, bias=True) * 5 * 20))), rel=0.5
        )


def test_the_templates_k_derivative_matches_a_direct_difference():
    header = small_header()
    template = BlobTemplate(header)
    angles, centers = crlb.frame_spokes(header, frame_profiles(header, 3))
    d_spoke = spoke_derivatives_by_differences(lambda a, c: template.spokes(0, a, c), angles, centers)
    d = template_k_gradient(d_spoke, angles, centers, header.n_samples)
    k = spoke_k(header, angles, centers)  # (E, P, S, 2)
    h = 1e-4
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = h
        want = np.stack(
            [(template.echo_kspace(e, k[e] + step) - template.echo_kspace(e, k[e] - step)) / (2 * h) for e in range(3)]
        )
        got = d[axis, :3]
        scale = np.abs(want).max()
        # r = 0 carries no angular derivative (taken as 0): compare away from the k-space centre.
        r = np.linalg.norm(k[:3], axis=-1)
        away = r > 2 / header.n_samples
        assert np.abs(got - want)[away].max() < 2e-3 * scale


def test_the_ml_fit_estimates_and_models_a_devices_off_resonance():
    header = small_header()
    _, k, t = blob_frame_spokes(header, BlobTemplate(header))
    te = np.asarray(header.te_ms[1:]) * 1e-3
    # each sample's time from its echo's k = 0 (the spokes sit at the header's centres), every profile alike
    tau = np.broadcast_to((sample_times_s(header)[1:] - te[:, None])[:, None, :], t.shape)
    r = np.array([3.3, -2.1])
    f = 150.0  # Hz: far off resonance, so that its shift along each spoke is visible in a noise-free fit
    amp = np.array([1.0, 0.8, 0.6])[:, None] * np.array([1.0, 0.6j])[None, :]  # (E, C): T2* decay, coil
    off = np.exp(-2j * np.pi * f * (te[:, None, None] + tau))
    data = (amp[:, :, None, None] * (t * off * np.exp(-2j * np.pi * (k @ r)))[:, None]).reshape(3, 2, -1)
    model = likelihood_model(t, k, readout_time_s=tau)
    with_f = refine_ml(data, model, [[3.0, -2.3]], n_iter=6, echo_times_s=te, readout_off_resonance=True)
    estimated = refine_ml(data, model, [[3.0, -2.3]], n_iter=6, echo_times_s=te)  # estimated, not modelled
    without = refine_ml(data, likelihood_model(t, k), [[3.0, -2.3]], n_iter=6)
    assert without.off_resonance_hz is None
    assert with_f.off_resonance_hz is not None and with_f.off_resonance_hz[0] == pytest.approx(f, abs=0.01)
    assert estimated.off_resonance_hz is not None and estimated.off_resonance_hz[0] == pytest.approx(f, rel=0.02)
    np.testing.assert_array_equal(estimated.positions_px, without.positions_px)
    err_with = np.linalg.norm(with_f.positions_px[0] - r)
    err_without = np.linalg.norm(without.positions_px[0] - r)
    assert err_with < 1e-4 < err_without
    with pytest.raises(ValueError, match="readout_time_s"):
        refine_ml(data, likelihood_model(t, k), [[3.0, -2.3]], echo_times_s=te, readout_off_resonance=True)


@pytest.mark.slow  # a template of the small protocol is simulated, then a short stream replayed twice
def test_the_stage_learns_the_fields_gradient_and_takes_its_bias_out(tmp_path):
    """Stationary spheres in a 1 ppm/cm gradient, noise-free, the ML fit's low-k cut at 0.08 (the background's
    low k moves with the gradient): 'field' finds the in-plane gradient from the devices' frequencies, and the
    template moved by it takes most of the common shift out of the positions."""
    from smarttrack.client.mismatch_bench import chain_with, evaluate_lines
    from smarttrack.forward.spins import SimulationGrid
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.replay import replay_lines
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario(
        "spheres-mismatch-gradient-1ppm",
        n_frames=8,
        seed=1,
        header=small_header("test-field"),
        grid=SimulationGrid(spacing_mm=0.3, box_mm=(15.0, 15.0)),
    )
    sc.simulator.sigma = 0.0
    lines = [line for _, line in sc.lines()]
    box = {"box_mm": [15.0, 15.0]}
    wide = {"background_k_min": [0.08]}
    plain, _, _ = evaluate_lines(
        sc, lines, chain_with("spheres", {"ml_refinement": {**wide, "off_resonance": "none"}}, template=box), tmp_path
    )
    chain = chain_with("spheres", {"ml_refinement": {**wide, "off_resonance": "field"}}, template=box)
    field, _, _ = evaluate_lines(sc, lines, chain, cache_dir=tmp_path)
    print(f"plain {plain.text()}\nfield {field.text()}")
    assert field.n_frames == plain.n_frames == 8 and field.identity_swaps == 0
    assert field.mean_mm < 0.8 * plain.mean_mm
    # The gradient it learnt, against the stream's in the plane (read, phase), Hz/pixel.
    pipe = Pipeline(chain, cache_dir=tmp_path)
    frames = [frame for frame, _ in replay_lines(pipe, sc.header, lines)]
    stage = next(s for s in pipe.stages if s.name == "ml_refinement")
    geometry, px = sc.header.planes[0], np.asarray(sc.header.pixel_mm)
    g = np.asarray(sc.simulator.background.offres.gradient_hz_per_mm)
    truth = np.array([g @ np.asarray(geometry.read_dir), g @ np.asarray(geometry.phase_dir)]) * px
    learnt = stage.field_gradient_hz_per_px(0)
    assert learnt is not None and np.linalg.norm(learnt - truth) < 0.35 * np.linalg.norm(truth)
    assert np.all(np.isfinite(frames[-1].outputs["ml_off_resonance_hz"]))
    np.testing.assert_allclose(frames[-1].outputs["ml_field_gradient_hz_per_mm"] * px, learnt, rtol=0.1)
