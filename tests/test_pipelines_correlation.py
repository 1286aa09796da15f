import numpy as np
import pytest
from pipelines_helpers import blob_kspace

from smarttrack.pipelines.correlation import coil_combine_sos, echo_product, phase_correlate
from smarttrack.pipelines.density import pipe_menon_dcf
from smarttrack.pipelines.nufft import AdjointPlan
from smarttrack.pipelines.peaks import find_candidates, refine_peak
from smarttrack.protocol.trajectory import radial_angles, radial_trajectory

N = 64


def _device_templates(rng, traj, n_echoes):
    """A compact complex 'device' per echo at the FOV centre: a few blobs of random complex amplitude."""
    out = []
    for _ in range(n_echoes):
        centres = rng.uniform(-2.5, 2.5, size=(4, 2))
        amps = rng.standard_normal(4) + 1j * rng.standard_normal(4)
        out.append(blob_kspace(traj, centres, 1.2, amps))
    return np.stack(out)


def _pc_product(kspace, template, traj, weights):
    plan = AdjointPlan(traj, (N, N), n_trans=kspace.shape[0] * kspace.shape[1], eps=1e-4)
    m = phase_correlate(kspace, template) * weights
    images = plan(m.reshape(-1, *traj.shape[:-1])).reshape(kspace.shape[:2] + (N, N))
    return echo_product(coil_combine_sos(images, axis=1))


@pytest.mark.parametrize("shift_px", [(7.0, -12.0), (-3.3, 5.6)])
def test_phase_correlation_peaks_at_the_shift_of_an_undersampled_frame(shift_px):
    rng = np.random.default_rng(3)
    traj = radial_trajectory(radial_angles(N, 4)[: N // 4], N)  # one 4-fold undersampled frame
    weights = pipe_menon_dcf(traj, (N, N))
    n_echoes, n_coils = 3, 2
    template = _device_templates(rng, traj, n_echoes)
    shift = np.exp(-2j * np.pi * (traj[..., 0] * shift_px[0] + traj[..., 1] * shift_px[1]))
    coil = np.array([0.8 + 0.3j, -0.2 + 0.6j])
    noise = (
        0.05
        * np.abs(template).mean()
        * (
            rng.standard_normal((n_echoes, n_coils) + traj.shape[:-1])
            + 1j * rng.standard_normal((n_echoes, n_coils) + traj.shape[:-1])
        )
    )
    data = (template[:, None] * shift * coil[None, :, None, None] + noise).astype(np.complex64)
    pc = _pc_product(data, template.astype(np.complex64), traj, weights)
    cands = refine_peak(pc, find_candidates(pc, n_max=5))
    # Pixel (row, col) -> offset from the FOV centre (x along read = col).
    found = np.array([cands.cols[0] - N // 2, cands.rows[0] - N // 2])
    assert np.linalg.norm(found - np.asarray(shift_px)) < 0.2
    # The correct peak stands out: nothing else above the noise threshold comes close.
    assert len(cands) == 1 or cands.values[0] > 5 * cands.values[1]


def test_phase_correlate_is_unit_magnitude_and_zero_where_missing():
    rng = np.random.default_rng(4)
    k = (rng.standard_normal((2, 2, 3, 8)) + 1j * rng.standard_normal((2, 2, 3, 8))).astype(np.complex64)
    t = (rng.standard_normal((2, 3, 8)) + 1j * rng.standard_normal((2, 3, 8))).astype(np.complex64)
    k[1, :, 2] = 0  # a missing line
    m = phase_correlate(k, t)
    assert m.dtype == np.complex64
    np.testing.assert_allclose(np.abs(m[0]), 1, rtol=1e-5)
    assert np.all(m[1, :, 2] == 0)
    np.testing.assert_allclose(np.angle(m[0, 0]), np.angle(k[0, 0] * np.conj(t[0])), atol=1e-5)
    with pytest.raises(ValueError, match="template shape"):
        phase_correlate(k, t[:, :2])


def test_echo_product_multiplies_selected_echoes_and_checks_range():
    pc = np.stack([np.full((4, 4), v, np.float32) for v in (2.0, 3.0, 5.0)])
    np.testing.assert_allclose(echo_product(pc), 30.0)
    np.testing.assert_allclose(echo_product(pc, [1, 2]), 15.0)
    with pytest.raises(ValueError, match="out of range"):
        echo_product(pc, [3])


def test_coil_combine_sos_is_root_sum_of_squares():
    x = np.array([[3 + 0j, 0 + 4j]], np.complex64).reshape(1, 2, 1, 1)
    np.testing.assert_allclose(coil_combine_sos(x, axis=1), [[[5.0]]])


def test_coil_combine_sos_matches_the_definition_on_every_axis():
    rng = np.random.default_rng(12)
    x = (rng.standard_normal((3, 4, 5, 6)) + 1j * rng.standard_normal((3, 4, 5, 6))).astype(np.complex64)
    for axis in range(4):
        ref = np.sqrt((np.abs(x.astype(np.complex128)) ** 2).sum(axis=axis))
        got = coil_combine_sos(x, axis=axis)
        assert got.dtype == np.float32 and got.shape == ref.shape
        np.testing.assert_allclose(got, ref, rtol=1e-6)
