import numpy as np
import pytest

from smarttrack.forward.devices import grid_points_mm, make_device
from smarttrack.forward.fieldshift import device_field_t, field_shift_t, sphere_field_t

B0 = 1.5


def _sphere_case():
    a, h, shape, off = 1.0, 0.25, (64, 64, 48), (0.1, -0.07, 0.03)
    chi = make_device("sphere", radius_mm=a, delta_chi_ppm=5000.0).rasterize(shape, h, off)
    p = grid_points_mm(shape, h, off)
    ref = sphere_field_t(p, (0, 0, 0), a, 5000e-6, B0)
    far = np.linalg.norm(p, axis=-1) >= 3 * a
    return chi, h, ref, far


def _rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.mark.parametrize("method", ["alias_subtraction", "zero_pad"])
def test_fourier_field_of_voxelized_sphere_matches_analytic_beyond_three_radii(method):
    chi, h, ref, far = _sphere_case()
    got = field_shift_t(chi, h, B0, method=method, pad=3.0)
    assert _rel(got[far], ref[far]) < 0.02


def test_periodic_field_is_visibly_aliased():
    chi, h, ref, far = _sphere_case()
    assert _rel(field_shift_t(chi, h, B0, method="periodic")[far], ref[far]) > 0.1


def test_sphere_field_sign_and_inside():
    p = np.array([[0, 0, 2.0], [2.0, 0, 0], [0, 0, 0.1]])
    f = sphere_field_t(p, (0, 0, 0), 1.0, 1e-3, B0)
    np.testing.assert_allclose(f, [1e-3 * B0 / 3 * 2 / 8, -1e-3 * B0 / 3 / 8, 0.0])


def test_field_shift_follows_b0_direction():
    chi, h, _, _ = _sphere_case()
    along_z = field_shift_t(chi, h, B0, (0, 0, 1))
    along_x = field_shift_t(np.transpose(chi, (2, 1, 0)), h, B0, (1, 0, 0))
    np.testing.assert_allclose(np.transpose(along_x, (2, 1, 0)), along_z, atol=1e-9)


def test_field_shift_rejects_bad_input():
    with pytest.raises(ValueError, match="3D"):
        field_shift_t(np.zeros((4, 4)), 0.1, B0)
    with pytest.raises(ValueError, match="non-finite"):
        field_shift_t(np.full((4, 4, 4), np.nan), 0.1, B0)
    with pytest.raises(ValueError, match="unknown field method"):
        field_shift_t(np.zeros((4, 4, 4)), 0.1, B0, method="fast")
    with pytest.raises(ValueError, match="multiple of the coarse factor"):
        field_shift_t(np.zeros((6, 6, 6)), 0.1, B0, coarse_factor=4)


def test_device_field_includes_shaft_outside_the_grid():
    # Needle along B0 whose 12 mm shaft leaves a 4 mm box: the reference holds the whole needle on a big grid.
    needle = make_device("needle", direction=(0, 0, 1), tip="cone", shaft_length_mm=12.0)
    h = 0.2
    small, _ = device_field_t(needle, (20, 20, 20), h, B0, (0, 0, 1))
    chi_big = needle.rasterize((40, 40, 120), h, offset_mm=(0, 0, 6.0))
    big = field_shift_t(chi_big, h, B0, method="zero_pad", pad=2.0)
    ref = big[10:30, 10:30, 80:100]  # the small box inside the big grid (tip 6 mm above its centre)
    without_shaft, _ = device_field_t(
        make_device("needle", direction=(0, 0, 1), tip="cone", shaft_length_mm=2.0), (20, 20, 20), h, B0, (0, 0, 1)
    )
    assert _rel(small, ref) < 0.05
    assert _rel(without_shaft, ref) > 0.2
