import numpy as np
import pytest
from pipelines_helpers import nudft_forward

from smarttrack.pipelines.readout import remove_readout_oversampling, to_forward_order, working_center
from smarttrack.protocol.trajectory import radial_profile_k


def test_to_forward_order_flips_only_reversed_lines():
    rng = np.random.default_rng(0)
    k = (rng.standard_normal((2, 3, 4, 8)) + 1j * rng.standard_normal((2, 3, 4, 8))).astype(np.complex64)
    rev = np.zeros((2, 4), bool)
    rev[1, [0, 2]] = True
    out = to_forward_order(k, rev)
    np.testing.assert_array_equal(out[0], k[0])
    np.testing.assert_array_equal(out[1, :, 1], k[1, :, 1])
    np.testing.assert_array_equal(out[1, :, 0], k[1, :, 0, ::-1])
    np.testing.assert_array_equal(out[1, :, 2], k[1, :, 2, ::-1])
    with pytest.raises(ValueError, match="reversed mask"):
        to_forward_order(k, rev[:, :3])


def test_remove_readout_oversampling_matches_direct_sampling():
    # A compact 1D object inside the central FOV: the oversampled (step 1/384) readout cropped to
    # 192 samples equals sampling its spectrum directly at step 1/192.
    x = np.arange(-192, 192)
    obj = np.exp(-((x - 13.4) ** 2) / (2 * 4.0**2)) + 0.5 * np.exp(-((x + 40.0) ** 2) / (2 * 2.0**2))

    def spectrum(n):
        k = radial_profile_k(n)
        return (np.exp(-2j * np.pi * np.outer(k, x)) @ obj).astype(np.complex64)

    out = remove_readout_oversampling(spectrum(384)[None, :], 2)
    assert out.shape == (1, 192) and out.dtype == np.complex64
    ref = spectrum(192)
    assert np.abs(out[0] - ref).max() < 1e-4 * np.abs(ref).max()


@pytest.mark.parametrize("center", [193.0, 191.0, 190.4, 200.0])
@pytest.mark.parametrize("angle", [0.0, np.pi / 2, np.pi])
def test_remove_readout_oversampling_of_an_off_centre_echo_moves_k0_to_centre_over_oversampling(center, angle):
    # Oracle: a direct NUDFT of a 2D object (pixels of a 192-pixel recon grid, inside its FOV) on one
    # spoke whose raw samples are k = (s - c) / 384 with c off the centre sample, even fractional (a
    # bipolar echo, a gradient delay). After the crop the samples are the spectrum at k = (s' - c / 2) / 192.
    # Spokes along the grid axes keep every pixel at an integer readout position, where the crop is exact.
    rng = np.random.default_rng(4)
    image = np.zeros((48, 48), np.complex128)
    image[8:40, 8:40] = rng.standard_normal((32, 32)) + 1j * rng.standard_normal((32, 32))
    n, os_factor = 384, 2
    direction = np.array([np.cos(angle), np.sin(angle)])

    def line(n_samples, c):
        return nudft_forward(((np.arange(n_samples) - c) / n_samples)[:, None] * direction[None], image)

    raw = line(n, center).astype(np.complex64)
    out = remove_readout_oversampling(raw[None], os_factor)[0]
    c_work = working_center(center, os_factor)
    assert c_work == center / 2
    ref = line(n // os_factor, c_work)
    assert np.abs(out - ref).max() < 1e-5 * np.abs(ref).max()
    # The same readout taken as centred (what the stage refused to do before) is far off.
    assert np.abs(out - line(n // os_factor, n // (2 * os_factor))).max() > 0.1 * np.abs(ref).max()


def test_remove_readout_oversampling_rejects_an_odd_working_length():
    with pytest.raises(ValueError, match="even count"):
        remove_readout_oversampling(np.zeros((2, 383), np.complex64), 2)
    with pytest.raises(ValueError, match="oversampling"):
        remove_readout_oversampling(np.zeros((2, 384), np.complex64), 0)
