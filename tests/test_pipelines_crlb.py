import numpy as np
import pytest

from smarttrack.forward.devices import make_device
from smarttrack.forward.provider import TableSettings, TemplateProvider
from smarttrack.forward.spins import SimulationGrid
from smarttrack.pipelines import crlb
from smarttrack.simulation.sequence import frame_profiles, offcentre_reversed_echoes, small_header

# Two coils, four echoes, each its own complex amplitude (phases unknown to the estimator).
AMPLITUDE = np.array([[1.0, 0.6j], [0.8, 0.5], [0.7j, 0.4], [0.6, -0.3]])
SIGMA = np.array([3.0, 2.4])


@pytest.fixture(scope="module")
def frame():
    """The small protocol's frame 3, an off-centre reversed echo, and the sphere's template (coarse grid)."""
    header = offcentre_reversed_echoes(small_header(), 1.0)
    provider = TemplateProvider.build(
        make_device("sphere"), header, TableSettings(grid=SimulationGrid(spacing_mm=0.3, box_mm=(12.0, 12.0)))
    )
    profiles = frame_profiles(header, 3)
    angles, centers = crlb.frame_spokes(header, profiles)
    template = provider.spokes(0, angles, centers).astype(np.complex128)
    k = crlb.spoke_k_cycles(header.n_samples, angles, centers)
    return header, provider, profiles, template, k


def _signal(template, k, r_px):
    m = template * np.exp(-2j * np.pi * (k @ np.asarray(r_px)))
    return AMPLITUDE[:, :, None, None] * m[:, None]


def test_closed_form_is_the_schur_complement_of_the_full_fisher_matrix(frame):
    """Against the generic Fisher matrix of every real parameter (r, Re a, Im a), derivatives by finite
    differences of the mean, with the amplitudes eliminated numerically."""
    header, _, _, template, k = frame
    r0, h = np.array([2.2, -1.4]), 1e-5
    n_e, n_c = AMPLITUDE.shape
    mean = _signal(template, k, r0)

    def columns():
        for axis in range(2):
            dr = np.zeros(2)
            dr[axis] = h
            yield (_signal(template, k, r0 + dr) - _signal(template, k, r0 - dr)) / (2 * h)
        for e in range(n_e):
            for c in range(n_c):
                for unit in (1.0, 1j):
                    d = np.zeros_like(mean)
                    d[e, c] = unit * template[e] * np.exp(-2j * np.pi * (k[e] @ r0))
                    yield d

    jac = np.stack([(col / SIGMA[None, :, None, None]).ravel() for col in columns()], axis=1)
    full = 2 * (jac.conj().T @ jac).real
    schur = full[:2, :2] - full[:2, 2:] @ np.linalg.solve(full[2:, 2:], full[2:, :2])
    closed = crlb.position_fisher_px(template, k, AMPLITUDE, SIGMA)
    np.testing.assert_allclose(closed, schur, rtol=1e-5)
    # The unknown phases cost information (little on these nearly centred spokes): known amplitudes give more.
    assert np.linalg.eigvalsh(full[:2, :2] - closed).min() > -1e-6 * np.trace(closed)
    assert np.trace(full[:2, :2]) > np.trace(closed)


def test_bound_units_and_scaling(frame):
    header, provider, profiles, template, k = frame
    b = crlb.position_crlb(header, provider, 0, profiles, AMPLITUDE, SIGMA)
    px = np.array(header.pixel_mm)
    cov_px = np.linalg.inv(b.fisher_px)
    np.testing.assert_allclose(b.cov_mm2, cov_px * np.outer(px, px), rtol=1e-10)
    np.testing.assert_allclose(b.sd_mm, np.sqrt(np.diag(b.cov_mm2)))
    double = crlb.position_crlb(header, provider, 0, profiles, AMPLITUDE, 2 * SIGMA)
    np.testing.assert_allclose(double.sd_mm, 2 * b.sd_mm, rtol=1e-10)  # sd proportional to sigma / |a|
    # Echoes 2-4 only (the product's default would be all): less information, a larger bound.
    fewer = crlb.position_crlb(header, provider, 0, profiles, AMPLITUDE, SIGMA, echoes=(1, 2, 3))
    assert np.all(fewer.sd_mm > b.sd_mm)


@pytest.mark.parametrize("sigma_scale", [1.0, 3.0])
def test_maximum_likelihood_attains_the_bound_on_synthetic_frames(frame, sigma_scale):
    """400 noise draws of one frame; the ML covariance within the Monte-Carlo tolerance of the bound.

    With 400 draws a variance has a relative standard error of sqrt(2 / 400) = 7 %: each axis within
    [0.75, 1.30] of the bound (about 3.5 standard errors) and the trace within 15 %.
    """
    header, provider, profiles, template, k = frame
    sigma = SIGMA * sigma_scale
    bound = crlb.position_crlb(header, provider, 0, profiles, AMPLITUDE, sigma)
    r0 = np.array([3.3, -2.7])
    clean = _signal(template, k, r0)
    rng = np.random.default_rng(12)
    est = []
    for _ in range(400):
        noise = (rng.standard_normal(clean.shape) + 1j * rng.standard_normal(clean.shape)) / np.sqrt(2)
        data = clean + noise * sigma[None, :, None, None]
        est.append(crlb.ml_position(data, template, k, r0 + rng.uniform(-0.3, 0.3, 2), sigma))
    est_mm = np.array(est) * np.array(header.pixel_mm)
    cov = np.cov(est_mm.T)
    ratio = np.diag(cov) / np.diag(bound.cov_mm2)
    assert np.all((ratio > 0.75) & (ratio < 1.30)), ratio
    assert 0.85 < np.trace(cov) / np.trace(bound.cov_mm2) < 1.15
    bias = np.abs(est_mm.mean(axis=0) - r0 * np.array(header.pixel_mm))
    assert np.all(bias < 4 * bound.sd_mm / np.sqrt(400))


def test_amplitudes_in_closed_form_and_ml_from_an_offset_start(frame):
    _, _, _, template, k = frame
    r0 = np.array([-4.1, 1.7])
    clean = _signal(template, k, r0)
    np.testing.assert_allclose(crlb.fit_amplitudes(clean, template, k, r0), AMPLITUDE, atol=1e-10)
    # Noise free: from 0.4 px off the exact position comes back.
    r = crlb.ml_position(clean, template, k, r0 + np.array([0.4, -0.3]), SIGMA, n_iter=20)
    np.testing.assert_allclose(r, r0, atol=1e-6)


def test_bad_inputs_are_refused(frame):
    _, _, _, template, k = frame
    with pytest.raises(ValueError, match="sigma"):
        crlb.position_fisher_px(template, k, AMPLITUDE, np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="amplitude"):
        crlb.position_fisher_px(template, k, AMPLITUDE[:2], SIGMA)
    with pytest.raises(ValueError, match="k must be"):
        crlb.position_fisher_px(template, k[..., :1], AMPLITUDE, SIGMA)
