import numpy as np
import pytest

from smarttrack.pipelines.readout import remove_readout_oversampling, to_forward_order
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

    out = remove_readout_oversampling(spectrum(384)[None, :], 2, 192)
    assert out.shape == (1, 192) and out.dtype == np.complex64
    ref = spectrum(192)
    assert np.abs(out[0] - ref).max() < 1e-4 * np.abs(ref).max()


def test_remove_readout_oversampling_rejects_off_centre_echo():
    with pytest.raises(ValueError, match="center_sample"):
        remove_readout_oversampling(np.zeros((2, 384), np.complex64), 2, 150)
    with pytest.raises(ValueError, match="even count"):
        remove_readout_oversampling(np.zeros((2, 383), np.complex64), 2, 191)
