import numpy as np
import pytest
from pipelines_helpers import blob_kspace, gaussian_blobs

from smarttrack.pipelines.density import pipe_menon_dcf
from smarttrack.pipelines.nufft import nufft_adjoint
from smarttrack.protocol.trajectory import radial_angles, radial_trajectory

N = 64


def test_pipe_menon_dcf_uniform_grid_gets_cell_area():
    # Oracle: a Cartesian grid of spacing 1/N has density N^2, so every interior weight is 1/N^2.
    k = (np.arange(N) - N // 2) / N
    traj = np.stack(np.meshgrid(k, k, indexing="xy"), axis=-1)
    w = pipe_menon_dcf(traj, (N, N))
    interior = w[6:-6, 6:-6]
    np.testing.assert_allclose(interior, 1.0 / N**2, rtol=0.02)


def test_pipe_menon_dcf_radial_weights_follow_the_ramp():
    # Fully sampled radial: density falls as 1/|k|, so w / |k| is flat where spokes overlap.
    traj = radial_trajectory(radial_angles(N, 4), N)
    w = pipe_menon_dcf(traj, (N, N))
    kr = np.linalg.norm(traj, axis=-1)
    band = (kr > 0.08) & (kr < 0.3)
    ratio = w[band] / kr[band]
    assert ratio.std() / ratio.mean() < 0.05
    assert np.all(w > 0)


def test_pipe_menon_dcf_radial_psf_is_flat_weighted():
    # The weighted adjoint of a point object is the PSF; it peaks at sum(w), the sampled disk area pi/4,
    # and a smooth object is recovered from its exact radial k-space.
    traj = radial_trajectory(radial_angles(N, 4), N)
    w = pipe_menon_dcf(traj, (N, N))
    assert abs(w.sum() - np.pi / 4) < 0.03 * np.pi / 4
    centres = np.array([[5.3, -7.6], [-9.0, 4.2]])
    obj = gaussian_blobs((N, N), centres, 2.5)
    rec = nufft_adjoint(traj, blob_kspace(traj, centres, 2.5) * w, (N, N), eps=1e-9)
    assert np.linalg.norm(rec - obj) / np.linalg.norm(obj) < 0.05


def test_pipe_menon_dcf_rejects_bad_input():
    with pytest.raises(ValueError, match="traj"):
        pipe_menon_dcf(np.zeros((10, 3)), (N, N))
    with pytest.raises(ValueError, match="non-finite"):
        pipe_menon_dcf(np.full((10, 2), np.nan), (N, N))
    with pytest.raises(ValueError, match="kernel_width_px"):
        pipe_menon_dcf(np.zeros((10, 2)), (N, N), kernel_width_px=0)
