import numpy as np
import pytest
from pipelines_helpers import blob_kspace, gaussian_blobs

from smarttrack.pipelines.density import pipe_menon_dcf, radial_dcf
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


def test_radial_dcf_is_the_annular_area_of_each_sample():
    # Oracle: evenly spread full spokes tile the disk of radius 0.5; each sample stands for its annular
    # sector, so the weights sum to pi / 4 and follow |k| (pi / n_spokes) / n_samples away from k = 0.
    n_spokes = 32
    angles = np.pi * np.arange(n_spokes) / n_spokes + np.pi * (np.arange(n_spokes) % 2)  # alternating directions
    w = radial_dcf(angles, np.full(n_spokes, N / 2), N)
    assert w.shape == (n_spokes, N) and w.dtype == np.float32
    # The cells run from -0.5 - dk / 2 to 0.5 - dk / 2: pi (0.25 + dk^2 / 4).
    assert w.sum() == pytest.approx(np.pi * (0.25 + 0.25 / N**2), rel=1e-5)
    kr = np.abs(np.arange(N) - N / 2) / N
    far = kr > 2 / N
    np.testing.assert_allclose(w[:, far], np.broadcast_to(kr[far] * np.pi / n_spokes / N, w[:, far].shape), rtol=1e-5)
    assert np.all(w > 0)


def test_radial_dcf_shares_the_angles_by_half_gaps():
    # Lines through k = 0 at 0, 0.3 and 1.0 rad (mod pi); the last spoke runs the second one's line
    # backwards, so the two split that line's share.
    angles = np.array([0.0, 0.3, 1.0, 0.3 + np.pi])
    w = radial_dcf(angles, np.full(4, N / 2), N)
    per_spoke = w.sum(axis=1) / w.sum() * np.pi  # each spoke's share of pi
    line_03 = (0.3 + 0.7) / 2
    np.testing.assert_allclose(
        per_spoke, [(np.pi - 1.0 + 0.3) / 2, line_03 / 2, (0.7 + np.pi - 1.0) / 2, line_03 / 2], rtol=1e-5
    )


def test_radial_dcf_reconstructs_like_pipe_menon_when_fully_sampled():
    traj = radial_trajectory(radial_angles(N, 4), N)
    centres = np.array([[5.3, -7.6], [-9.0, 4.2]])
    obj = gaussian_blobs((N, N), centres, 2.5)
    data = blob_kspace(traj, centres, 2.5)
    errors = {}
    for name, w in (
        ("radial", radial_dcf(radial_angles(N, 4), np.full(N, N / 2), N)),
        ("pipe_menon", pipe_menon_dcf(traj, (N, N))),
    ):
        rec = nufft_adjoint(traj, data * w, (N, N), eps=1e-9)
        errors[name] = np.linalg.norm(rec - obj) / np.linalg.norm(obj)
    assert errors["radial"] < 0.05 and errors["pipe_menon"] < 0.05


def test_radial_dcf_follows_an_off_centre_spoke():
    # k = 0 half a sample off the grid: no sample sits at k = 0, and the two nearest share the centre.
    w = radial_dcf(np.array([0.0]), np.array([N / 2 + 0.5]), N)[0]
    c = N // 2
    assert w[c] == pytest.approx(w[c + 1]) and w[c] > 0
    with pytest.raises(ValueError, match="one centre per spoke"):
        radial_dcf(np.zeros(3), np.zeros(2), N)


def test_isolated_spoke_weight_is_the_kernel_area_over_its_own_neighbours():
    # Oracle: on a lone spoke with a step of one cell, an interior sample sees itself and its two
    # neighbours: w = kernel area / (1 + 2 K(1)) cells, in cycles/pixel squared over the grid.
    from smarttrack.pipelines.density import _kernel_area_px2, isolated_spoke_dcf, kaiser_bessel_kernel

    w = isolated_spoke_dcf(N, (N, N))
    interior = _kernel_area_px2(4.0, 8.0) / (1 + 2 * kaiser_bessel_kernel(1.0, 4.0, 8.0)) / N**2
    np.testing.assert_allclose(w[16:-16], interior, rtol=1e-3)  # the end effect rings over a few samples
    assert w[0] > 1.2 * interior  # the ends have one neighbour


def test_capped_radial_dcf_is_close_to_pipe_menon_on_undersampled_frames():
    # The paper protocol's frames (12 of 192 spokes, 192 samples) and golden-angle frames: the closed form
    # with the isolated-spoke cap is within 8 % (L2) of Pipe-Menon; without the cap it is 8 times larger.
    from smarttrack.pipelines.density import isolated_spoke_dcf
    from smarttrack.pipelines.patterns import spoke_points

    n = 192
    golden = np.pi * (3 - np.sqrt(5))
    frames = [radial_angles(192, 16)[s * 12 : (s + 1) * 12] for s in (0, 5, 11)]
    frames += [np.mod(np.arange(12 * f, 12 * f + 12) * golden, 2 * np.pi) for f in (3, 40)]
    cap = isolated_spoke_dcf(n, (n, n))
    for angles in frames:
        centers = np.full(12, n / 2)
        pm = pipe_menon_dcf(spoke_points(angles, centers, n), (n, n))
        capped = radial_dcf(angles, centers, n, cap)
        assert np.linalg.norm(capped - pm) < 0.08 * np.linalg.norm(pm)
        assert np.linalg.norm(radial_dcf(angles, centers, n) - pm) > 5 * np.linalg.norm(pm)
