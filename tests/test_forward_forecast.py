import numpy as np

from smarttrack.forward.fieldshift import sphere_field_t
from smarttrack.forward.forecast import direct_signal, forecast_echo, separable_background_echo
from smarttrack.forward.timing import GAMMA_BAR_HZ_PER_T, sample_times_s
from smarttrack.protocol.trajectory import radial_trajectory
from smarttrack.simulation.sequence import small_header


def _sphere_spins(n_uv=24, n_z=10, h=0.3, px=1.2, slice_mm=3.0):
    """Spins of a slab around a 0.25 mm steel sphere (analytic field), as a template would hold them."""
    u = (np.arange(n_uv) - (n_uv - 1) / 2) * h
    z = (np.arange(n_z) - (n_z - 1) / 2) * slice_mm / n_z
    U, V, Z = np.meshgrid(u, u, z, indexing="ij")
    p = np.stack([U, V, Z], -1).reshape(-1, 3)
    # plane frame: (read, phase, slice) with B0 along phase, as in a coronal plane
    f = GAMMA_BAR_HZ_PER_T * sphere_field_t(p, (0, 0, 0), 0.25, 5000e-6, 1.5, b0_dir=(0, 1, 0))
    keep = np.linalg.norm(p, axis=-1) > 0.25
    w = np.full(keep.sum(), h * h * slice_mm / n_z / (px * px * slice_mm))
    return w, p[keep, :2] / px, p[keep, 2], f[keep]


def _rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_forecast_cartesian_case_matches_brute_force():
    w, r, z, f = _sphere_spins()
    n_read, n_phase, dwell = 32, 16, 9e-6
    kr = (np.arange(n_read) - n_read // 2) / n_read
    kp = (np.arange(n_phase) - n_phase // 2) / n_phase
    k = np.stack(np.broadcast_arrays(kr[None, :], kp[:, None]), -1)  # (phase lines, read samples, 2)
    t = 3.18e-3 + (np.arange(n_read) - n_read // 2)[None, :] * dwell * np.ones((n_phase, 1))
    kz = 2 * np.pi / 3.0
    got = forecast_echo(w, r, z, f, k, t, kz, t2star_ms=30.0)
    ref = direct_signal(w, r, z, f, k, t, kz, t2star_ms=30.0)
    assert got.dtype == np.complex64 and got.shape == (n_phase, n_read)
    assert _rel(got, ref) < 1e-4


def test_forecast_radial_path_matches_direct_dft_in_double():
    h = small_header()
    w, r, z, f = _sphere_spins(n_uv=16, n_z=6)
    k = radial_trajectory(np.array(h.angles_rad[:8]), h.n_samples)
    t = np.broadcast_to(sample_times_s(h)[1], k.shape[:-1])  # a reversed echo
    got = forecast_echo(w, r, z, f, k, t, 0.0, eps=1e-12, dtype=np.complex128)
    ref = direct_signal(w, r, z, f, k, t, 0.0)
    assert _rel(got, ref) < 1e-5


def test_separable_background_matches_direct_sum():
    rng = np.random.default_rng(7)
    n_u, n_v, n_z, step = 12, 10, 8, (0.2, 0.25)
    rho = rng.random((n_u, n_v)) + 1j * rng.random((n_u, n_v))
    prof, z = rng.random(n_z), np.linspace(-6, 6, n_z)
    origin = (-1.1, 0.4)
    U, V, Z = np.meshgrid(origin[0] + step[0] * np.arange(n_u), origin[1] + step[1] * np.arange(n_v), z, indexing="ij")
    w = (rho[:, :, None] * prof[None, None, :]).ravel()
    g, gz, f0 = (4.0, -3.0), 2.0, 25.0
    f = f0 + g[0] * U.ravel() + g[1] * V.ravel() + gz * Z.ravel()
    k = rng.uniform(-0.5, 0.5, (300, 2))
    t = rng.uniform(1e-3, 7e-3, 300)
    pos = np.stack([U.ravel(), V.ravel()], -1)
    ref = direct_signal(w, pos, Z.ravel(), f, k, t, 0.5, t2star_ms=40.0)
    got = separable_background_echo(
        rho,
        step,
        origin,
        prof,
        z,
        k,
        t,
        0.5,
        f0_hz=f0,
        gradient_hz_per_px=g,
        gradient_hz_per_mm_slice=gz,
        t2star_ms=40.0,
        eps=1e-12,
        dtype=np.complex128,
    )
    assert _rel(got, ref) < 1e-9


def test_uniform_background_dephases_on_white_marker_echoes():
    h = small_header()
    n_uv, n_z, sp = 20, 50, 0.3  # 50 x 0.3 mm = the 15 mm slice
    u = (np.arange(n_uv) - (n_uv - 1) / 2) * sp
    z = (np.arange(n_z) - (n_z - 1) / 2) * sp
    U, V, Z = np.meshgrid(u, u, z, indexing="ij")
    r = np.stack([U.ravel(), V.ravel()], -1) / h.pixel_mm[0]
    w = np.full(U.size, sp**3 / (h.pixel_mm[0] ** 2 * h.slice_thickness_mm))
    k = radial_trajectory(np.array(h.angles_rad), h.n_samples)
    times = sample_times_s(h)
    kz = 2 * np.pi / h.slice_thickness_mm
    echo1 = forecast_echo(w, r, Z.ravel(), np.zeros(U.size), k, times[0], 0.0)
    for e in (1, 2, 3):
        wm = forecast_echo(w, r, Z.ravel(), np.zeros(U.size), k, times[e], kz)
        assert np.abs(wm).max() < 1e-3 * np.abs(echo1).max()
