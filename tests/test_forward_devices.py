import numpy as np
import pytest

from smarttrack.forward.devices import FileDevice, grid_points_mm, make_device


def test_sphere_rasterize_volume_and_subvoxel_centroid():
    sph = make_device("sphere", radius_mm=1.0, delta_chi_ppm=100.0)
    h, off = 0.25, (0.07, -0.11, 0.05)
    chi, frac = sph.rasterize_materials((24, 24, 24), h, off)
    vol = frac.sum() * h**3
    assert abs(vol / (4 / 3 * np.pi) - 1) < 0.01
    p = grid_points_mm((24, 24, 24), h)  # positions relative to the grid centre
    centroid = (frac[..., None] * p).sum(axis=(0, 1, 2)) / frac.sum()
    np.testing.assert_allclose(centroid, off, atol=0.01)
    np.testing.assert_allclose(chi, frac * 100e-6, rtol=1e-5, atol=1e-12)


def test_needle_cross_section_areas_per_material():
    n = make_device("needle", direction=(0, 0, 1), shaft_length_mm=10.0)
    h = 0.05
    # 3 mm of shaft, well behind the tip: 60 slices along z centred 5 mm behind the tip.
    chi, frac = n.rasterize_materials((24, 24, 60), h, offset_mm=(0, 0, 5.0))
    per_mm_total = frac.sum() * h**3 / 3.0
    assert abs(per_mm_total / (np.pi * 0.454**2) - 1) < 0.02  # 20 G outer radius
    ro, ri = 0.908 / 2, 0.603 / 2
    chi_per_mm = chi.sum() * h**3 / 3.0
    want = 190e-6 * np.pi * (ro**2 - ri**2) + 600e-6 * np.pi * ri**2
    assert abs(chi_per_mm / want - 1) < 0.02


def test_needle_direction_rotates_with_the_grid():
    h, shape = 0.1, (20, 20, 30)
    along_z = make_device("needle", direction=(0, 0, 1), tip="cone", shaft_length_mm=2.0).rasterize(shape, h)
    along_x = make_device("needle", direction=(1, 0, 0), tip="cone", shaft_length_mm=2.0)
    # Grid axis 2 along scanner x: the x-needle on this grid is the z-needle on the identity grid.
    axes = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])
    rotated = along_x.rasterize(shape, h, axes=axes)
    np.testing.assert_allclose(rotated, along_z, atol=1e-7)
    assert along_z.sum() > 0


def test_bevel_tip_is_asymmetric_cone_is_not():
    h, shape = 0.05, (30, 30, 12)
    bevel = make_device("needle", direction=(0, 0, 1), tip="bevel", bevel_dir=(1, 0, 0)).rasterize(shape, h)
    cone = make_device("needle", direction=(0, 0, 1), tip="cone").rasterize(shape, h)
    x = grid_points_mm(shape, h)[..., 0]
    assert (bevel * x).sum() / bevel.sum() > 0.05  # material leans towards the sharp edge
    assert abs((cone * x).sum() / cone.sum()) < 1e-3


def test_make_device_rejects_unknown_names_and_parameters():
    with pytest.raises(ValueError, match="unknown device 'cube'"):
        make_device("cube")
    with pytest.raises(ValueError, match=r"no parameters \['radius'\]"):
        make_device("sphere", radius=1.0)
    with pytest.raises(ValueError, match="direction"):
        make_device("needle", direction=(0, 0, 0))


def test_file_device_resamples_a_saved_map(tmp_path):
    sph = make_device("sphere", radius_mm=1.0, delta_chi_ppm=50.0)
    chi = sph.rasterize((40, 40, 40), 0.1) / 1e-6
    path = tmp_path / "sphere.npz"
    np.savez(path, delta_chi_ppm=chi, spacing_mm=0.1)
    dev = make_device("file", path=str(path))
    assert isinstance(dev, FileDevice) and dev.params == {"path": str(path)}
    got, frac = dev.rasterize_materials((20, 20, 20), 0.2, offset_mm=(0.1, 0, 0))
    want, _ = sph.rasterize_materials((20, 20, 20), 0.2, offset_mm=(0.1, 0, 0))
    assert abs(got.sum() / want.sum() - 1) < 0.02
    with pytest.raises(ValueError, match="does not exist"):
        make_device("file", path=str(tmp_path / "missing.npz"))
