import json
import logging

import numpy as np
import pytest

from smarttrack.forward.devices import make_device
from smarttrack.forward.provider import (
    DENSE_N_THETA,
    TableSettings,
    TemplateProvider,
    angular_grid_divisions,
    box_radius_px,
    build_table,
    choose_n_theta,
    load_or_build,
    nyquist_n_theta,
    template_path,
)
from smarttrack.forward.spins import SimulationGrid
from smarttrack.forward.templates import (
    TEMPLATE_VERSION,
    DevicePerturbation,
    TemplateMismatch,
    TemplateTable,
    build_template,
    padded_sample_times_s,
)
from smarttrack.forward.timing import sample_times_s
from smarttrack.pipelines.density import pipe_menon_dcf
from smarttrack.pipelines.nufft import nufft_adjoint
from smarttrack.protocol.trajectory import radial_angles, radial_trajectory
from smarttrack.simulation.sequence import paper_header, small_header

GRID = SimulationGrid(spacing_mm=0.15, box_mm=(15.0, 15.0))
COARSE = TableSettings(grid=SimulationGrid(spacing_mm=0.3, box_mm=(12.0, 12.0)))


@pytest.fixture(scope="module")
def header():
    return small_header()


@pytest.fixture(scope="module")
def sphere_template(header):
    return build_template(DevicePerturbation(make_device("sphere"), header, grid=GRID))


@pytest.fixture(scope="module")
def sphere_provider(header):
    return TemplateProvider.build(make_device("sphere"), header, TableSettings(grid=GRID))


@pytest.fixture(scope="module")
def sphere_physics(header):
    return DevicePerturbation(make_device("sphere"), header, grid=GRID)


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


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


def test_sphere_template_white_marker_is_positive_contrast(header, sphere_provider):
    img = _images(header, sphere_provider.profiles(0))  # perturbation of a unit background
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


def test_n_theta_makes_the_header_spokes_table_rows_above_nyquist():
    paper = paper_header()
    assert angular_grid_divisions(paper.angles_rad) == 384  # multiples of pi / 192
    assert angular_grid_divisions(small_header().angles_rad) == 128
    assert angular_grid_divisions(radial_angles(192, 16, alternate=False)) == 384
    golden = np.mod(np.arange(192) * np.pi * (3 - np.sqrt(5)), 2 * np.pi)
    assert angular_grid_divisions(golden) is None
    # Nyquist: 4 pi rho_max R, R the box corner (12.5 mm / 1.198 mm per pixel * sqrt 2), rho_max 198 / 384.
    grid, pad = SimulationGrid(), TableSettings().pad
    r = box_radius_px(paper, grid)
    assert r == pytest.approx(np.hypot(83, 83) * 0.15 / paper.pixel_mm[0])
    assert nyquist_n_theta(paper, grid, pad) == pytest.approx(4 * np.pi * (192 + pad) / 384 * r)
    assert choose_n_theta(paper, grid, pad) == 384  # 4 x Nyquist = 381 -> the grid's own 384
    wide = SimulationGrid(box_mm=(40.0, 40.0))
    assert choose_n_theta(paper, wide, pad) == 768  # 4 x Nyquist = 610: the next multiple of 384
    off_grid = paper_header(angles_rad=tuple(golden))
    assert choose_n_theta(off_grid, grid, pad) == DENSE_N_THETA


def test_spokes_at_table_angles_are_exact_forecast(header, sphere_template, sphere_provider):
    table = sphere_provider.tables[0]
    assert table.samples.shape == (4, 256, 128 + 2 * table.pad) and table.n_theta == 256
    got = sphere_provider.profiles(0)
    assert got.shape == sphere_template.kspace.shape and got.dtype == np.complex64
    # Two FORECAST evaluations of the same k (one for the table, one per profile): float32 precision.
    for e in range(header.n_echoes):
        assert _rel(got[e], sphere_template.kspace[e]) < 2e-5
    # And a table angle is the table row itself, bit for bit.
    rows = np.array([0, 3, 100, 255])
    centers = np.array([[header.echo_center(e)] * rows.size for e in range(4)])
    out = sphere_provider.spokes(0, 2 * np.pi * rows / 256, centers)
    np.testing.assert_array_equal(out, table.samples[:, rows, table.pad : table.pad + 128])


def test_spokes_off_table_match_forecast_within_the_measured_error(header, sphere_provider, sphere_physics):
    rng = np.random.default_rng(3)
    n = 8
    angles = rng.uniform(0, 2 * np.pi, n)
    shift = rng.uniform(-1.5, 1.5, (header.n_echoes, n))
    centers = np.array([[header.echo_center(e)] * n for e in range(4)])
    linear = TemplateProvider(header, sphere_provider.tables, interpolation="linear")
    cubic_a, linear_a = sphere_provider.spokes(0, angles, centers), linear.spokes(0, angles, centers)
    shifted = sphere_provider.spokes(0, angles, centers + shift)
    for e in range(header.n_echoes):
        times = sample_times_s(header)[e][None]
        exact = sphere_physics.echo(e, radial_trajectory(angles, header.n_samples, header.echo_center(e)), times)
        # Measured: cubic 0.7-3e-6 (FORECAST's own precision), linear 1.4e-4.
        assert _rel(cubic_a[e], exact) < 2e-5
        assert 1e-5 < _rel(linear_a[e], exact) < 1e-3
        k = np.stack(
            [radial_trajectory(angles[p : p + 1], header.n_samples, centers[e, p] + shift[e, p])[0] for p in range(n)]
        )
        exact = sphere_physics.echo(e, k, times)
        # Up to 1.5 samples off the table's k = 0: measured 1.5-3.7e-3, the sample-time mismatch (9 us dwell).
        assert _rel(shifted[e], exact) < 8e-3


def _blob(f0_hz):
    """An analytic template: an off-centre Gaussian blob whose phase turns at f0 over the readout."""

    def evaluate(plane, echo, k, t):
        k = np.asarray(k)
        g = np.exp(-2 * np.pi**2 * 1.5**2 * (k[..., 0] ** 2 + k[..., 1] ** 2))
        return g * np.exp(-2j * np.pi * (k[..., 0] * 3.0 - k[..., 1] * 2.0 + f0_hz * t)) * (echo + 1)

    return evaluate


def test_extra_centre_tables_are_exact_and_shifts_keep_k_at_the_tables_sample_time(header):
    evaluate = _blob(2000.0)
    c = header.readout_center
    prov = TemplateProvider.from_function(header, evaluate, TableSettings(extra_centers=((1, c + 1.0),)))
    assert prov.tables[0].samples.shape[0] == 5 and list(prov.tables[0].echoes) == [0, 1, 2, 3, 1]
    angles = np.array([0.3, 2.0, 5.5])
    times = sample_times_s(header)
    # Echo 1 served at the declared centre c + 1: its own table, exact up to the angle interpolation.
    centers = np.array([[c] * 3, [c + 1.0] * 3, [c] * 3, [c] * 3])
    got = prov.spokes(0, angles, centers)
    for e in range(4):
        ref = evaluate(0, e, radial_trajectory(angles, header.n_samples, centers[e, 0]), times[e][None])
        assert _rel(got[e], ref) < 1e-5
    # Echo 2 half a sample off its table: k is right (cubic along the readout: 1.5e-4 here), the time is the
    # table's sample at that k, 4.5 us early: 0.057 rad at 2 kHz.
    shifted = prov.spokes(0, angles, centers + np.array([[0], [0], [0.5], [0]]))
    k = radial_trajectory(angles, header.n_samples, c + 0.5)
    dwell = times[2][1] - times[2][0]
    assert _rel(shifted[2], evaluate(0, 2, k, times[2][None] - 0.5 * dwell)) < 5e-4
    mismatch = _rel(shifted[2], evaluate(0, 2, k, times[2][None]))
    assert mismatch == pytest.approx(2 * np.sin(np.pi * 2000.0 * 0.5 * dwell), rel=1e-2)  # |1 - e^{i phi}|


def test_spokes_refuses_what_it_cannot_serve(header):
    prov = TemplateProvider.from_function(header, _blob(0.0), TableSettings(n_theta=64, max_center_shift=2.0))
    c = np.full((4, 2), float(header.readout_center))
    assert prov.spokes(0, np.array([0.1, 0.2]), c).shape == (4, 2, 128)
    assert prov.spokes(0, np.zeros(0), np.zeros((4, 0))).shape == (4, 0, 128)
    with pytest.raises(ValueError, match="plane 1 out of range"):
        prov.spokes(1, np.array([0.1, 0.2]), c)
    with pytest.raises(ValueError, match=r"centers must be \(n_echoes, P\)"):
        prov.spokes(0, np.array([0.1, 0.2]), c[:, :1])
    with pytest.raises(ValueError, match="non-finite"):
        prov.spokes(0, np.array([0.1, np.nan]), c)
    far = c.copy()
    far[3, 1] += 2.5
    with pytest.raises(ValueError, match=r"echo 3: spoke 1's k = 0 .* 2\.500 samples .* serve up to 2 \(declare"):
        prov.spokes(0, np.array([0.1, 0.2]), far)
    with pytest.raises(ValueError, match="interpolation"):
        TemplateProvider(header, prov.tables, interpolation="sinc")


def test_table_save_load_roundtrip_and_bad_files(tmp_path, sphere_provider):
    table = sphere_provider.tables[0]
    back = TemplateTable.load(table.save(tmp_path / "t.npz"))
    np.testing.assert_array_equal(back.samples, table.samples)
    np.testing.assert_array_equal(back.centers, table.centers)
    assert back.metadata() == table.metadata() and back.version == TEMPLATE_VERSION == 2
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="not a template file"):
        TemplateTable.load(tmp_path / "bad.npz")


def test_check_matches_names_the_mismatching_fields(header, sphere_provider):
    table = sphere_provider.tables[0]
    table.check_matches(header, 0, TableSettings(grid=GRID).resolved(header))
    other = small_header(te_ms=(1.73, 3.18, 4.62, 6.2))
    with pytest.raises(TemplateMismatch, match="te_ms") as exc:
        table.check_matches(other, 0)
    assert exc.value.fields == ("te_ms",)
    with pytest.raises(TemplateMismatch, match="plane"):
        table.check_matches(header, 1)
    with pytest.raises(TemplateMismatch, match="table samples"):
        table.check_matches(small_header(n_samples=256, sample_time_us=4.5), 0)
    with pytest.raises(TemplateMismatch, match="settings.eps") as exc:
        table.check_matches(header, 0, TableSettings(grid=GRID, eps=1e-4).resolved(header))
    assert exc.value.fields == ("settings.eps",)
    with pytest.raises(TemplateMismatch, match="te_ms"):
        TemplateProvider(other, [table])


def test_template_path_keys_and_load_or_build_cache(tmp_path, header):
    p1 = template_path(tmp_path, "sphere", {}, header, 0)
    assert p1 == template_path(tmp_path, "sphere", {"radius_mm": 0.25}, header, 0)
    assert p1 != template_path(tmp_path, "sphere", {"radius_mm": 0.3}, header, 0)
    assert p1 != template_path(tmp_path, "sphere", {}, small_header(tr_ms=9.0), 0)
    assert p1 != template_path(tmp_path, "sphere", {}, header, 0, COARSE)
    assert p1 != template_path(tmp_path, "sphere", {}, header, 0, TableSettings(n_theta=512))
    assert p1 != template_path(tmp_path, "sphere", {}, header, 0, TableSettings(extra_centers=((1, 63.0),)))
    dev = make_device("sphere")
    with pytest.raises(FileNotFoundError, match="expected"):
        load_or_build(tmp_path, dev, header, 0, COARSE, build_if_missing=False)
    built = load_or_build(tmp_path, dev, header, 0, COARSE)
    path = template_path(tmp_path, "sphere", {}, header, 0, COARSE)
    assert path.exists() and not list(tmp_path.glob("*.tmp*"))
    again = load_or_build(tmp_path, dev, header, 0, COARSE, build_if_missing=False)
    np.testing.assert_array_equal(again.samples, built.samples)
    assert again.settings == COARSE.resolved(header) and again.settings["n_theta"] == 256


def test_old_template_files_are_rebuilt_with_a_log_line_not_misread(tmp_path, header, caplog):
    dev = make_device("sphere")
    path = template_path(tmp_path, "sphere", {}, header, 0, COARSE)
    # A version 1 file: the per-profile (n_echoes, n_profiles, n_samples) k-space under the same name.
    meta = {"version": 1, "device": "sphere", "plane": 0, "header_hash": header.reconstruction_hash()}
    np.savez(path, kspace=np.zeros((4, 64, 128), np.complex64), metadata=np.array(json.dumps(meta)))
    with pytest.raises(FileNotFoundError, match="version 1, this code reads 2.*building is off"):
        load_or_build(tmp_path, dev, header, 0, COARSE, build_if_missing=False)
    with caplog.at_level(logging.INFO, logger="smarttrack.forward.provider"):
        table = load_or_build(tmp_path, dev, header, 0, COARSE)
    assert any("template file version 1, this code reads 2: rebuilding" in r.getMessage() for r in caplog.records)
    assert TemplateTable.load(path).version == 2 and np.abs(table.samples).max() > 0
    # A file that is not a template at all (a disk error, a stray write): rebuilt too.
    path.write_bytes(b"nope")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="smarttrack.forward.provider"):
        again = load_or_build(tmp_path, dev, header, 0, COARSE)
    assert any("is not a template file" in r.getMessage() for r in caplog.records)
    np.testing.assert_allclose(again.samples, table.samples, rtol=0, atol=1e-5 * np.abs(table.samples).max())


def test_padded_sample_times_continue_the_readout(header):
    for e in (0, 1):
        t = padded_sample_times_s(header, e, 3)
        np.testing.assert_allclose(t[3:-3], sample_times_s(header)[e], rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.diff(t), np.diff(t)[0], rtol=0, atol=1e-15)


def test_build_table_matches_its_own_forecast_points(header):
    # The table's k and times, rebuilt independently: row r, column j is angle 2 pi r / n_theta, sample j - pad.
    table = build_table(make_device("sphere"), header, 0, COARSE)
    physics = DevicePerturbation(make_device("sphere"), header, grid=COARSE.grid)
    r, pad = np.array([5, 77]), table.pad
    s = np.arange(-pad, header.n_samples + pad)
    e = 1
    u = np.stack([np.cos(2 * np.pi * r / table.n_theta), np.sin(2 * np.pi * r / table.n_theta)], -1)
    k = ((s - header.echo_center(e)) / header.n_samples)[None, :, None] * u[:, None, :]
    t = header.te_ms[e] * 1e-3 - (s - header.echo_center(e)) * header.sample_time_us * 1e-6  # echo 1 reversed
    assert _rel(table.samples[e, r], physics.echo(e, k, t[None])) < 2e-5


def test_an_in_plane_b0_gradient_is_the_template_at_k_moved_by_the_gradient_times_t(header):
    # A linear background field g . r adds exp(-2 pi i (g t) . r) to every spin, device and background alike:
    # the template with it is the template without it at k + g t. Built independently here from the header's
    # geometry; a gradient along the slice instead changes the slab's dephasing, not k.
    geom = header.planes[0]
    g_mm = 4.0 * np.asarray(geom.read_dir) - 2.5 * np.asarray(geom.phase_dir)  # Hz/mm, in plane only
    g_px = np.array([g_mm @ np.asarray(geom.read_dir), g_mm @ np.asarray(geom.phase_dir)]) * np.asarray(header.pixel_mm)
    with_gradient = DevicePerturbation(make_device("sphere"), header, grid=COARSE.grid, b0_gradient_hz_per_mm=g_mm)
    without = DevicePerturbation(make_device("sphere"), header, grid=COARSE.grid)
    angles = np.array(header.angles_rad[:6])
    for e in (0, 2):
        k = radial_trajectory(angles, header.n_samples, header.echo_center(e))
        t = np.broadcast_to(sample_times_s(header)[e][None, :], k.shape[:-1])
        moved = without.echo(e, k + g_px * t[..., None], t)
        assert _rel(with_gradient.echo(e, k, t), moved) < 2e-4
        assert _rel(without.echo(e, k, t), moved) > 1e-2  # the gradient matters at these times
    assert with_gradient.settings["b0_gradient_hz_per_mm"] == [float(v) for v in g_mm]
    assert "b0_gradient_hz_per_mm" not in without.settings  # tables made before the option still match
    slice_only = DevicePerturbation(
        make_device("sphere"), header, grid=COARSE.grid, b0_gradient_hz_per_mm=3.0 * np.asarray(geom.slice_dir)
    )
    k = radial_trajectory(angles, header.n_samples, header.echo_center(2))
    t = np.broadcast_to(sample_times_s(header)[2][None, :], k.shape[:-1])
    assert _rel(slice_only.echo(2, k, t), without.echo(2, k, t)) > 1e-3


def test_a_b0_gradient_that_is_not_three_finite_values_is_refused(header):
    with pytest.raises(ValueError, match="b0_gradient_hz_per_mm"):
        DevicePerturbation(make_device("sphere"), header, grid=COARSE.grid, b0_gradient_hz_per_mm=(1.0, np.nan, 0.0))
    with pytest.raises(ValueError, match="b0_gradient_hz_per_mm"):
        TableSettings(b0_gradient_hz_per_mm=(1.0, 2.0))  # type: ignore[arg-type]


@pytest.mark.parametrize("interpolation", ["cubic", "linear"])
def test_spoke_derivatives_are_the_interpolants_own_and_match_the_blobs_slopes(header, interpolation):
    prov = TemplateProvider.from_function(header, _blob(0.0), interpolation=interpolation)
    n_theta, c = prov.tables[0].n_theta, float(header.readout_center)
    rng = np.random.default_rng(4)
    off = (rng.uniform(0, 2 * np.pi, 6), c + rng.uniform(-1.5, 1.5, (4, 6)))  # between table angles and samples
    on = (2 * np.pi * np.array([0, 7, 100]) / n_theta, np.full((4, 3), c))  # on them: the slopes' mean
    for angles, centers in (off, on):
        got = prov.spoke_derivatives(0, angles, centers)
        assert got.shape == (2, 4, angles.size, 128) and got.dtype == np.complex64
        # Central differences of the same interpolant, steps within one table cell and one sample.
        d_angle, d_center = 1e-3, 0.25
        want_angle = (prov.spokes(0, angles + d_angle, centers) - prov.spokes(0, angles - d_angle, centers)) / (
            2 * d_angle
        )
        want_center = (prov.spokes(0, angles, centers + d_center) - prov.spokes(0, angles, centers - d_center)) / (
            2 * d_center
        )
        # Measured, of the largest slope, cubic: angle 4-8e-5, centre 0.4-1.0e-3 (the readout's 1-sample cells);
        # linear: 1e-2 and 1e-1 between nodes (its slope is constant in each cell), 3e-5 at them.
        tol = 2e-3 if interpolation == "cubic" else 0.2
        assert np.abs(got[0] - want_angle).max() < tol * np.abs(want_angle).max()
        assert np.abs(got[1] - want_center).max() < tol * np.abs(want_center).max()
        # And the blob's own slopes, up to the interpolation's error: dT/dtheta = r grad T . u_perp,
        # dT/dc = -grad T . u / n.
        u = np.stack([np.cos(angles), np.sin(angles)], -1)[None, :, None]  # (1, P, 1, 2)
        r = (np.arange(128)[None, None, :] - centers[:, :, None]) / 128  # (E, P, S)
        k = r[..., None] * u
        t = np.stack([_blob(0.0)(0, e, k[e], 0.0) for e in range(4)])
        grad = t[..., None] * (-4 * np.pi**2 * 1.5**2 * k - 2j * np.pi * np.array([3.0, -2.0]))
        exact_angle = r * (grad[..., 0] * -u[..., 1] + grad[..., 1] * u[..., 0])
        exact_center = -(grad * u).sum(-1) / 128
        # Measured, cubic: angle 2e-6-3e-5, centre 0.7-9e-4 (the differences above: 7e-4); linear 1.6e-2, 1e-1.
        exact_tol = 2e-3 if interpolation == "cubic" else 0.2
        assert np.abs(got[0] - exact_angle).max() < exact_tol * np.abs(exact_angle).max()
        assert np.abs(got[1] - exact_center).max() < exact_tol * np.abs(exact_center).max()


def test_spoke_derivatives_refuse_what_spokes_refuses(header):
    prov = TemplateProvider.from_function(header, _blob(0.0), TableSettings(n_theta=64, max_center_shift=2.0))
    c = np.full((4, 2), float(header.readout_center))
    assert prov.spoke_derivatives(0, np.zeros(0), np.zeros((4, 0))).shape == (2, 4, 0, 128)
    with pytest.raises(ValueError, match="plane 1 out of range"):
        prov.spoke_derivatives(1, np.array([0.1, 0.2]), c)
    far = c.copy()
    far[3, 1] += 2.5
    with pytest.raises(ValueError, match=r"echo 3: spoke 1's k = 0 .* 2\.500 samples"):
        prov.spoke_derivatives(0, np.array([0.1, 0.2]), far)
