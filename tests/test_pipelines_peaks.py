import numpy as np
import pytest
from pipelines_helpers import gaussian_blobs

from smarttrack.pipelines.peaks import find_candidates, peak_offset, refine_peak


def test_find_candidates_finds_local_maxima_strongest_first():
    rng = np.random.default_rng(5)
    centres = np.array([[10.0, -5.0], [-20.0, 15.0], [3.0, 25.0]])
    img = gaussian_blobs((64, 64), centres, 1.5, np.array([1.0, 3.0, 2.0]))
    img += 0.01 * rng.random((64, 64))
    c = find_candidates(img, n_max=3)
    got = np.stack([c.cols - 32, c.rows - 32], axis=-1)
    np.testing.assert_array_equal(got, centres[[1, 2, 0]])
    assert np.all(np.diff(c.values) <= 0)


def test_find_candidates_suppresses_within_the_neighbourhood():
    img = np.zeros((32, 32))
    img[10, 10] = 5.0
    img[10, 13] = 4.0  # inside the 7 x 7 of the stronger peak
    img[10, 18] = 3.0  # outside it
    c = find_candidates(img, neighbourhood_px=7, threshold_std=0.0)
    assert list(zip(c.rows, c.cols, strict=True)) == [(10, 10), (10, 18)]
    with pytest.raises(ValueError, match="odd"):
        find_candidates(img, neighbourhood_px=6)
    with pytest.raises(ValueError, match="non-finite"):
        find_candidates(np.full((8, 8), np.nan))


def test_refine_peak_gaussian_is_exact_for_a_gaussian():
    centre = np.array([[4.37, -6.81]])
    img = gaussian_blobs((32, 32), centre, 1.3)
    c = refine_peak(img, find_candidates(img, n_max=1), method="gaussian")
    np.testing.assert_allclose([c.cols[0] - 16, c.rows[0] - 16], centre[0], atol=1e-9)
    p = refine_peak(img, find_candidates(img, n_max=1), method="parabola")
    np.testing.assert_allclose([p.cols[0] - 16, p.rows[0] - 16], centre[0], atol=0.1)


def _oracle_maxima(img, size, threshold_std):
    from scipy import ndimage

    keep = (img == ndimage.maximum_filter(img, size=size, mode="nearest")) & (img > threshold_std * img.std())
    keep &= img > 0
    return set(zip(*np.nonzero(keep), strict=True))


def test_find_candidates_matches_a_full_maximum_filter_sparse_and_dense():
    rng = np.random.default_rng(3)
    sparse = rng.random((64, 48)).astype(np.float32) ** 8  # peaky: few pixels above 1 std
    sparse[0, 0], sparse[63, 20], sparse[30, 47] = 5.0, 4.0, 3.0  # maxima on the border
    dense = rng.random((64, 48)).astype(np.float32)  # threshold 0: every pixel is tested
    for img, thr in ((sparse, 1.0), (dense, 0.0)):
        for size in (3, 7):
            c = find_candidates(img, n_max=10000, neighbourhood_px=size, threshold_std=thr)
            got = set(zip(c.rows.astype(int), c.cols.astype(int), strict=True))
            assert got == _oracle_maxima(img, size, thr)
            assert np.all(np.diff(c.values) <= 0)


def test_peak_offset_is_exact_for_its_model_and_zero_off_a_maximum():
    true = np.array([-0.4, -0.1, 0.0, 0.25, 0.45])
    x = np.array([-1.0, 0.0, 1.0])
    gauss = np.exp(-((x[:, None] - true[None]) ** 2) / (2 * 1.3**2))  # (3, K) samples at -1, 0, +1
    np.testing.assert_allclose(peak_offset(*gauss), true, atol=1e-12)
    para = 5.0 - (x[:, None] - true[None]) ** 2
    np.testing.assert_allclose(peak_offset(*para, method="parabola"), true, atol=1e-12)
    assert peak_offset(*gauss.astype(np.float32)).dtype == np.float64
    # Not a maximum (flat or a valley): no offset; a shoulder is clipped to half a pixel.
    np.testing.assert_array_equal(peak_offset(np.ones(2), np.ones(2), np.array([1.0, 2.0])), [0.0, 0.0])
    assert peak_offset(np.array([1.0]), np.array([2.0]), np.array([2.5]), "parabola")[0] == 0.5  # vertex at 1.5
    with pytest.raises(ValueError, match="method"):
        peak_offset(*gauss, method="cubic")
