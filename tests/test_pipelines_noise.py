import numpy as np
import pytest

from smarttrack.forward.spins import SimulationGrid
from smarttrack.pipelines.noise import estimate_noise_sigma, readout_margin_bins
from smarttrack.simulation.scenarios import make_scenario
from smarttrack.simulation.sequence import small_header
from smarttrack.simulation.stream import StreamSimulator


@pytest.fixture(scope="module")
def stationary():
    return make_scenario(
        "spheres-stationary",
        header=small_header(),
        n_frames=2,
        seed=4,
        grid=SimulationGrid(spacing_mm=0.5, box_mm=(8.0, 8.0)),
        snr=20.0,
    )


def _frame(sc, g, rng):
    h = sc.header
    _, _, _, data = sc.simulator.frame_kspace(g, rng)  # (P * E, C, S), TR-major
    return data.reshape(-1, h.n_echoes, h.n_coils, h.n_samples).transpose(1, 2, 0, 3)


def test_white_noise_sigma_per_coil():
    rng = np.random.default_rng(3)
    sigma = np.array([0.7, 2.0, 0.05])
    shape = (4, 3, 12, 384)
    noise = (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)) / np.sqrt(2)
    est = estimate_noise_sigma(noise * sigma[None, :, None, None], 2)
    np.testing.assert_allclose(est, sigma, rtol=0.05)


def test_simulated_frame_gives_the_simulators_sigma(stationary):
    sc = stationary
    h = sc.header
    data = _frame(sc, 0, np.random.default_rng(8))
    assert data.shape == (h.n_echoes, h.n_coils, h.profiles_per_frame, h.n_samples)
    est = estimate_noise_sigma(data, h.oversampling)
    np.testing.assert_allclose(est, sc.simulator.sigma, rtol=0.1)
    # The phantom, its five spheres and the background's echo 1 leave the margin (nearly) empty.
    clean = estimate_noise_sigma(_frame(sc, 0, None), h.oversampling)
    assert np.all(clean < 0.05 * sc.simulator.sigma)


def test_missing_lines_are_left_out(stationary):
    sc = stationary
    h = sc.header
    data = _frame(sc, 1, np.random.default_rng(9))
    received = np.ones((h.n_echoes, h.profiles_per_frame), dtype=bool)
    received[:, ::2] = False
    data[:, :, ::2] = 0  # what the assembler leaves for a missing line
    est = estimate_noise_sigma(data, h.oversampling, received)
    np.testing.assert_allclose(est, sc.simulator.sigma, rtol=0.12)
    assert np.all(estimate_noise_sigma(data, h.oversampling) < 0.9 * sc.simulator.sigma)  # zeros would bias it
    assert np.all(np.isnan(estimate_noise_sigma(data, h.oversampling, np.zeros_like(received))))


def test_margin_needs_oversampling():
    with pytest.raises(ValueError, match="oversampling"):
        readout_margin_bins(128, 1)
    bins = readout_margin_bins(128, 2)
    x = np.abs(bins - 64)
    assert x.min() >= 32 * 1.1 and x.max() <= 64 * 0.95


def test_device_kspace_is_what_the_frame_adds_for_each_device(stationary):
    sc = stationary
    sim = sc.simulator
    empty = StreamSimulator(sc.header, sim.background, [], sim.phantom_motion, n_frames=sim.n_frames, snr=None)
    g = 1
    _, _, _, data = sim.frame_kspace(g, None)
    _, _, _, background = empty.frame_kspace(g, None)
    devices = sum(sim.device_kspace(g, i) for i in range(len(sim.tracks)))
    np.testing.assert_allclose(data - background, devices, atol=1e-4 * np.abs(devices).max())
