import numpy as np
import pytest

from smarttrack.forward.devices import make_device
from smarttrack.forward.spins import SimulationGrid
from smarttrack.forward.templates import (
    Template,
    TemplateMismatch,
    build_library,
    build_template,
    load_or_build,
    needle_directions,
    template_path,
)
from smarttrack.pipelines.density import pipe_menon_dcf
from smarttrack.pipelines.nufft import nufft_adjoint
from smarttrack.protocol.trajectory import radial_trajectory
from smarttrack.simulation.sequence import small_header

GRID = SimulationGrid(spacing_mm=0.3, box_mm=(12.0, 12.0))


@pytest.fixture(scope="module")
def header():
    return small_header()


@pytest.fixture(scope="module")
def sphere_template(header):
    return build_template(make_device("sphere"), header, grid=SimulationGrid(spacing_mm=0.15, box_mm=(15.0, 15.0)))


def _images(header, kspace):
    k = radial_trajectory(np.array(header.angles_rad), header.n_samples)
    w = pipe_menon_dcf(k, header.matrix)
    return nufft_adjoint(k, (kspace * w).astype(np.complex64), header.matrix)


def test_template_shape_metadata_and_scale(header, sphere_template):
    t = sphere_template
    assert t.kspace.shape == (4, 64, 128) and t.kspace.dtype == np.complex64
    assert t.device == "sphere" and t.device_params == {"radius_mm": 0.25, "delta_chi_ppm": 5000.0}
    assert t.header_hash == header.reconstruction_hash() and t.plane == 0
    # Echo 1 at k = 0 is minus the signal the sphere removes, in pixels: a void of about a pixel or two.
    dc = t.kspace[0, :, header.readout_center]
    assert np.allclose(dc, dc[0], rtol=1e-3) and -10 < dc[0].real < -0.2


def test_sphere_template_white_marker_is_positive_contrast(header, sphere_template):
    img = _images(header, sphere_template.kspace)  # perturbation of a unit background
    c = header.matrix[0] // 2
    echo1 = 1.0 + img[0]  # add the uniform background back (echo 1 only; it dephases on the others)
    near = slice(c - 3, c + 4)
    assert np.abs(echo1[c, c]) < 0.7  # signal void at the sphere on the anatomical echo
    for e in (1, 2, 3):
        wm = np.abs(img[e])
        # Bright near the sphere (a good part of the echo-1 background level), dark elsewhere.
        assert wm[near, near].max() > 0.25
        assert wm[near, near].max() > 20 * np.median(wm)
    # The artifact is centred: its centroid sits at the FOV centre.
    w = np.abs(img[2]) ** 2
    yy, xx = np.mgrid[: w.shape[0], : w.shape[1]]
    assert abs((w * xx).sum() / w.sum() - c) < 0.2 and abs((w * yy).sum() / w.sum() - c) < 0.2


def test_template_save_load_roundtrip(tmp_path, sphere_template):
    p = sphere_template.save(tmp_path / "t.npz")
    back = Template.load(p)
    np.testing.assert_array_equal(back.kspace, sphere_template.kspace)
    assert back.metadata() == sphere_template.metadata()
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a template file"):
        Template.load(tmp_path / "bad.npz")


def test_check_matches_names_the_mismatching_fields(header, sphere_template):
    sphere_template.check_matches(header, 0)
    other = small_header(te_ms=(1.73, 3.18, 4.62, 6.2))
    with pytest.raises(TemplateMismatch, match="te_ms") as exc:
        sphere_template.check_matches(other, 0)
    assert exc.value.fields == ("te_ms",)
    with pytest.raises(TemplateMismatch, match="plane"):
        sphere_template.check_matches(header, 1)
    bigger = small_header(n_profiles=128, acceleration=8)
    with pytest.raises(TemplateMismatch, match="kspace shape"):
        sphere_template.check_matches(bigger, 0)


def test_template_path_keys_and_load_or_build_cache(tmp_path, header):
    p1 = template_path(tmp_path, "sphere", {}, header, 0)
    assert p1 == template_path(tmp_path, "sphere", {"radius_mm": 0.25}, header, 0)
    assert p1 != template_path(tmp_path, "sphere", {"radius_mm": 0.3}, header, 0)
    assert p1 != template_path(tmp_path, "sphere", {}, small_header(tr_ms=9.0), 0)
    assert p1 != template_path(tmp_path, "sphere", {}, header, 0, grid=GRID)
    dev = make_device("sphere")
    with pytest.raises(FileNotFoundError, match="expected"):
        load_or_build(tmp_path, dev, header, grid=GRID, build_if_missing=False)
    built = load_or_build(tmp_path, dev, header, grid=GRID)
    path = template_path(tmp_path, "sphere", {}, header, 0, grid=GRID)
    assert path.exists()
    again = load_or_build(tmp_path, dev, header, grid=GRID, build_if_missing=False)
    np.testing.assert_array_equal(again.kspace, built.kspace)


def test_needle_library_templates_differ_by_orientation(header):
    dirs = needle_directions((0, 0, 1), 30.0, n_rings=1, per_ring=2)
    assert len(dirs) == 3 and all(abs(np.linalg.norm(d) - 1) < 1e-12 for d in dirs)
    lib = build_library([make_device("needle", direction=d, shaft_length_mm=20.0) for d in dirs[:2]], header,
                        grid=GRID)
    a, b = (t.kspace[2] for t in lib)
    assert np.linalg.norm(a - b) > 0.2 * np.linalg.norm(a)
    assert lib[1].device_params["direction"] == pytest.approx(list(dirs[1]))
