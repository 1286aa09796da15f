import dataclasses

import numpy as np
import pytest

from smarttrack.forward.spins import SimulationGrid
from smarttrack.forward.templates import DevicePerturbation, build_template
from smarttrack.pipelines.correlation import echo_product, phase_correlate
from smarttrack.pipelines.density import pipe_menon_dcf
from smarttrack.pipelines.nufft import nufft_adjoint
from smarttrack.pipelines.peaks import find_candidates, refine_peak
from smarttrack.protocol.codec import decode, encode
from smarttrack.protocol.consistency import check_line
from smarttrack.protocol.messages import CORONAL, SAGITTAL, AcqFlag
from smarttrack.protocol.timebase import infer_tick_us
from smarttrack.protocol.trajectory import fit_radial_line, forward_order, radial_trajectory
from smarttrack.simulation.scenarios import SCENARIOS, GroundTruth, make_scenario, write_mrd
from smarttrack.simulation.sequence import golden_angle_header, offcentre_reversed_echoes, small_header

STREAM_GRID = SimulationGrid(spacing_mm=0.3, box_mm=(15.0, 15.0))
TINY_GRID = SimulationGrid(spacing_mm=0.5, box_mm=(8.0, 8.0))


@pytest.fixture(scope="module")
def stationary():
    sc = make_scenario("spheres-stationary", header=small_header(), n_frames=8, grid=STREAM_GRID, seed=3)
    return sc, list(sc.lines())


@pytest.fixture(scope="module")
def template(stationary):
    sc, _ = stationary
    grid = SimulationGrid(spacing_mm=0.15, box_mm=(15.0, 15.0))
    return build_template(DevicePerturbation(sc.device, sc.header, grid=grid))


def _kspace(h, lines, profiles):
    ks = np.zeros((h.n_echoes, h.n_coils, len(profiles), h.n_samples), np.complex64)
    col = {p: i for i, p in enumerate(profiles)}
    for ln in lines:
        ks[ln.idx.contrast, :, col[ln.idx.kspace_encode_step_1]] = forward_order(ln.data, ln.has(AcqFlag.IS_REVERSE))
    return ks


def _recon(h, ks, profiles, up=1):
    k = radial_trajectory(np.array(h.angles_rad), h.n_samples)[profiles]
    w = pipe_menon_dcf(k, h.matrix)
    n = h.matrix[0] * up
    flat = (ks * w).reshape(-1, len(profiles), h.n_samples).astype(np.complex64)
    return nufft_adjoint(k / up, flat, (n, n)).reshape(ks.shape[0], ks.shape[1], n, n)


def test_lines_are_what_a_scanner_sends(stationary):
    sc, lines = stationary
    h = sc.header
    assert len(lines) == 8 * h.profiles_per_frame * h.n_echoes
    times = [t for t, _ in lines]
    assert times == sorted(times)
    for n, (t, ln) in enumerate(lines):
        check_line(ln, h)
        assert ln.scan_counter == n and ln.sent_ns == 0 and ln.data.dtype == np.complex64
        assert ln.data.shape == (2, 128) and ln.traj is None
        assert ln.acquisition_time_stamp == round(t * 1e6 / h.tick_us)
        assert ln.has(AcqFlag.IS_REVERSE) == (ln.idx.contrast % 2 == 1)
        first = n % (h.profiles_per_frame * h.n_echoes) == 0
        last = (n + 1) % (h.profiles_per_frame * h.n_echoes) == 0
        assert ln.has(AcqFlag.FIRST_IN_REPETITION) == first and ln.has(AcqFlag.LAST_IN_REPETITION) == last
        assert ln.has(AcqFlag.LAST_IN_MEASUREMENT) == (n == len(lines) - 1)
        assert ln.idx.repetition == n // (h.profiles_per_frame * h.n_echoes)
    # One TR holds one profile with all echoes at TE after its start.
    dt = np.diff([t for t, _ in lines[:4]])
    np.testing.assert_allclose(dt, np.diff(h.te_ms) * 1e-3)


def test_reversed_lines_carry_time_reversed_samples(stationary):
    sc, lines = stationary
    sim = sc.simulator
    _, _, _, clean = sim.frame_kspace(0)  # noise-free, forward order
    n = clean.shape[0]
    resid = np.stack([forward_order(ln.data, ln.has(AcqFlag.IS_REVERSE)) for _, ln in lines[:n]]) - clean
    assert abs(resid.std() / sim.sigma - 1) < 0.05  # only the noise remains


def test_echo1_image_shows_the_phantom_in_place(stationary):
    sc, lines = stationary
    h = sc.header
    prof = np.arange(h.n_profiles)
    img = _recon(h, _kspace(h, [ln for _, ln in lines], list(prof)), prof)
    sos = np.sqrt((np.abs(img[0]) ** 2).sum(0))
    geom = h.planes[0]
    n = h.matrix[0]
    yy, xx = np.mgrid[:n, :n]
    pts = np.stack([xx.ravel() - n // 2, yy.ravel() - n // 2], -1).astype(float)
    rot, trans = sc.simulator.phantom_motion.pose_at([0.0])
    rho, _ = sc.simulator.background.phantom.density_at(geom, h.pixel_mm, rot, trans, pts)
    coil = sc.simulator.background.coils.at(geom.to_scanner_mm(pts * np.array(h.pixel_mm)))
    expected = (rho * np.sqrt((np.abs(coil) ** 2).sum(-1))).reshape(n, n)

    def corr(a, b):
        return np.corrcoef(a.ravel(), b.ravel())[0, 1]

    assert corr(sos, expected) > 0.95
    inside = expected > 0.5 * expected.max()
    assert abs(np.median(sos[inside] / expected[inside]) - 1) < 0.15  # unit density reads about 1
    # Orientation: the darker landmark (density 0.5 at +x read, +z phase) is where it belongs, not mirrored.
    fov = h.fov_mm[0]
    col, row = n // 2 + 0.12 * fov / h.pixel_mm[0], n // 2 + 0.2 * fov / h.pixel_mm[1]

    def disk(r, c):
        return sos[(yy - r) ** 2 + (xx - c) ** 2 <= 4].mean()

    body = np.median(sos[inside])
    assert disk(row, col) < 0.7 * body
    for r, c in ((n - row, col), (row, n - col), (n - row, n - col)):
        assert disk(r, c) > 0.85 * body


def _pc_positions(h, ks, tpl, profiles, up):
    pc = phase_correlate(ks, tpl.kspace[:, profiles])
    prod = echo_product(np.sqrt((np.abs(_recon(h, pc, profiles, up)) ** 2).sum(1)))
    c = refine_peak(prod, find_candidates(prod, n_max=10, neighbourhood_px=7 * up + (up + 1) % 2))
    n = h.matrix[0] * up
    return np.stack([c.cols - n // 2, c.rows - n // 2], -1) / up


def test_pc_product_peaks_at_the_true_device_positions(stationary, template):
    sc, lines = stationary
    h = sc.header
    truth_px = sc.truth.frame(0, 0).plane_mm / np.array(h.pixel_mm)
    prof = list(range(h.n_profiles))
    got = _pc_positions(h, _kspace(h, [ln for _, ln in lines], prof), template, prof, up=1)
    err = np.linalg.norm(got[:, None] - truth_px[None], axis=-1).min(axis=0)
    assert err.max() < 0.3  # fully sampled
    single = []
    for rep in range(3):  # single undersampled frames
        sel = [ln for _, ln in lines if ln.idx.repetition == rep]
        profiles = sorted({ln.idx.kspace_encode_step_1 for ln in sel})
        got = _pc_positions(h, _kspace(h, sel, profiles), template, profiles, up=2)
        single.append(np.linalg.norm(got[:, None] - truth_px[None], axis=-1).min(axis=0))
    single = np.concatenate(single)
    assert np.median(single) < 0.3 and single.max() < 0.6


def test_stream_device_signal_is_not_the_template_shifted(stationary, template):
    sc, _ = stationary
    sim = sc.simulator
    h = sc.header
    state = sim._state(0, 0, 0)  # device 0's neighbourhood, all profiles, unit coil
    ref = sim._refs[(0, 0)]
    k = radial_trajectory(np.array(h.angles_rad), h.n_samples)
    ramp = np.exp(-2j * np.pi * (k @ (ref.uv_mm / np.array(h.pixel_mm))))
    resid = []
    for e in range(h.n_echoes):
        t = (template.kspace[e] * ramp).ravel()
        s = state[e].ravel()
        alpha = np.vdot(t, s) / np.vdot(t, t)  # best complex scale
        resid.append(np.linalg.norm(s - alpha * t) / np.linalg.norm(s))
    print("residual after the best scale, per echo:", np.round(resid, 3))
    # Alike, not identical (noise-free, before background, streaks of the other markers and noise): the
    # marker's own size and susceptibility, the closed-form vs voxelized field, its slice position, the lattice,
    # the local T2* and the B0 gradient all differ from the template's assumptions.
    assert all(0.02 < r < 0.5 for r in resid)


def test_truth_save_load_and_interpolation(tmp_path, stationary):
    sc, _ = stationary
    p = sc.truth.save(tmp_path / "truth.jsonl")
    back = GroundTruth.load(p)
    assert len(back.frames) == 8 and back.frames[3].frame == 3 and back.frames[3].plane == 0
    np.testing.assert_allclose(back.frames[0].position_mm, sc.truth.frames[0].position_mm)
    np.testing.assert_allclose(back.position_at(back.frames[2].time_s), sc.position_at(back.frames[2].time_s))
    assert sc.position_at(0.1).shape == (5, 3) and sc.position_at(np.array([0.1, 0.2])).shape == (2, 5, 3)
    (tmp_path / "bad.jsonl").write_text('{"plane": 0}\n')
    with pytest.raises(ValueError, match="line 1"):
        GroundTruth.load(tmp_path / "bad.jsonl")


def test_linear_motion_reaches_40_mm_per_s_and_moves_within_a_frame():
    sc = make_scenario("spheres-linear", header=small_header(), n_frames=2, grid=TINY_GRID)
    t = np.linspace(0, 20, 20001)
    z = sc.position_at(t)[:, 0, 2]
    speed = np.abs(np.diff(z) / np.diff(t))
    assert 35 < speed.max() <= 40.01
    _, _, t_line = sc.simulator.frame_lines(0)
    assert np.ptp(sc.position_at(t_line)[:, 0, 2]) > 0  # per readout, not per frame


def test_dualplane_interleaves_coronal_and_sagittal_frames():
    h = small_header(planes=(CORONAL, SAGITTAL))
    sc = make_scenario("dualplane-needle", header=h, n_frames=4, grid=TINY_GRID, snr=float("inf"))
    per_frame = h.profiles_per_frame * h.n_echoes
    lines = [ln for _, ln in sc.lines()]
    assert [ln.idx.slice for ln in lines[::per_frame]] == [0, 1, 0, 1]
    assert [ln.idx.repetition for ln in lines[::per_frame]] == [0, 0, 1, 1]
    for ln in lines:
        check_line(ln, h)
    assert lines[per_frame].read_dir == SAGITTAL.read_dir
    assert [(f.plane, f.frame) for f in sc.truth.frames] == [(0, 0), (1, 0), (0, 1), (1, 1)]
    with pytest.raises(ValueError, match="needs 2 plane"):
        make_scenario("dualplane-needle", header=small_header())


def test_write_mrd_round_trips_lines_and_truth(tmp_path):
    from smarttrack.protocol.mrd import read_mrd, read_truth_json

    sc = make_scenario("needle-45", header=small_header(), n_frames=2, grid=TINY_GRID)
    n = write_mrd(sc, tmp_path / "s.h5", truth_path=tmp_path / "s.jsonl")
    assert n == 2 * 8 * 4
    header, it = read_mrd(tmp_path / "s.h5")
    with it:
        back = list(it)
    assert header.reconstruction_hash() == sc.header.reconstruction_hash()
    orig = [ln for _, ln in sc.lines()]
    assert len(back) == n and all(np.array_equal(a.data, b.data) for a, b in zip(back, orig, strict=True))
    embedded = GroundTruth.from_jsonl(read_truth_json(tmp_path / "s.h5"))
    np.testing.assert_allclose(
        embedded.frames[1].position_mm, GroundTruth.load(tmp_path / "s.jsonl").frames[1].position_mm
    )


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_builds_with_devices_in_view(name):
    sc = make_scenario(name, n_frames=4)
    assert sc.n_devices == (5 if name.startswith("spheres") else 1)
    half = np.array(sc.header.fov_mm) / 2
    for f in sc.truth.frames:
        assert np.all(np.abs(f.plane_mm) < half - 10)
        assert np.all(np.abs(sc.header.planes[f.plane].slice_offset_mm(f.position_mm)) < 7.5)


def test_make_scenario_rejects_unknown_names():
    with pytest.raises(ValueError, match="unknown scenario 'spheres'"):
        make_scenario("spheres")


def test_offcentre_echoes_are_simulated_at_their_own_k():
    # Every spoke passes through k = 0 at TE; on a stationary, noise-free stream the sample at k = 0 is the
    # same on all profiles of a frame, and only at the echo's own centre (65 on the reversed echoes).
    h = offcentre_reversed_echoes(small_header())
    sc = make_scenario("spheres-stationary", header=h, n_frames=1, grid=TINY_GRID, snr=float("inf"), traj=True)
    lines = [ln for _, ln in sc.lines()]
    for e in range(h.n_echoes):
        fwd = np.stack([forward_order(ln.data, ln.has(AcqFlag.IS_REVERSE)) for ln in lines if ln.idx.contrast == e])
        spread = np.abs(fwd - fwd.mean(axis=0)).max(axis=0).sum(axis=0)  # (n_samples,) over profiles and coils
        c = int(h.echo_center(e))
        assert c == (65 if e % 2 else 64)
        assert spread[c] < 1e-3 * spread[c - 1] and spread[c] < 1e-3 * spread[c + 1]


def test_lines_carry_their_traj_in_acquisition_order():
    h = offcentre_reversed_echoes(small_header())
    sc = make_scenario("needle-stationary", header=h, n_frames=2, grid=TINY_GRID, traj=True)
    lines = [ln for _, ln in sc.lines()]
    k_max = max(float(np.linalg.norm(ln.traj, axis=-1).max()) for ln in lines)
    assert k_max == pytest.approx(65 / 128)  # 0.5078: past the sampled [-0.5, 0.5)
    for ln in lines:
        e, p = ln.idx.contrast, ln.idx.kspace_encode_step_1
        assert ln.traj.dtype == np.float32 and ln.traj.shape == (h.n_samples, 2)
        assert ln.center_sample == round(h.echo_center(e))  # forward order on the wire
        fit = fit_radial_line(forward_order(ln.traj.T, ln.has(AcqFlag.IS_REVERSE)).T)
        assert fit.residual < 1e-6 and fit.center == pytest.approx(h.echo_center(e), abs=1e-4)
        assert np.cos(fit.angle_rad - h.angles_rad[p]) == pytest.approx(1.0)
        back = decode(encode(ln))
        np.testing.assert_array_equal(back.traj, ln.traj)
    # Without traj the wire order is the same, only the traj is absent.
    plain = [ln for _, ln in make_scenario("needle-stationary", header=h, n_frames=2, grid=TINY_GRID).lines()]
    assert all(a.traj is None and np.array_equal(a.data, b.data) for a, b in zip(plain, lines, strict=True))


def test_stamps_in_a_vendor_tick_for_a_header_without_one():
    h = dataclasses.replace(small_header(), tick_us=None)
    with pytest.raises(ValueError, match="stamp_tick_us"):
        make_scenario("spheres-stationary", header=h, n_frames=1, grid=TINY_GRID)
    sc = make_scenario("spheres-stationary", header=h, n_frames=2, grid=TINY_GRID, stamp_tick_us=2500.0)
    lines = list(sc.lines())
    assert all(ln.acquisition_time_stamp == round(t * 1e6 / 2500.0) for t, ln in lines)
    first_echo = [ln.acquisition_time_stamp for _, ln in lines if ln.idx.contrast == 0]
    assert infer_tick_us(first_echo, h.tr_ms) == pytest.approx(2500.0, rel=0.05)


def test_golden_angle_stream_has_a_new_pattern_every_frame():
    h = golden_angle_header(6, small_header("golden"))
    sc = make_scenario("spheres-stationary", header=h, n_frames=6, grid=TINY_GRID)
    lines = [ln for _, ln in sc.lines()]
    per_frame = {}
    for ln in lines:
        check_line(ln, h)
        per_frame.setdefault(ln.idx.repetition, set()).add(ln.idx.kspace_encode_step_1)
    assert sorted(per_frame) == list(range(6))
    assert all(len(p) == h.profiles_per_frame for p in per_frame.values())
    assert set().union(*per_frame.values()) == set(range(h.n_profiles))


def test_noise_lines_are_flagged_and_timed_like_a_scanner_stream():
    from smarttrack.simulation.noise_stream import noise_lines

    h = small_header("noise")
    per_frame = h.profiles_per_frame * h.n_echoes
    lines = noise_lines(h, 2, plane=0, first_frame=1, last_in_measurement=True)
    assert len(lines) == 2 * per_frame
    for n, (t, ln) in enumerate(lines):
        check_line(ln, h)
        assert ln.scan_counter == n and ln.idx.repetition == 1 + n // per_frame
        assert ln.acquisition_time_stamp == round(t * 1e6 / h.tick_us)
        assert ln.has(AcqFlag.IS_REVERSE) == (ln.idx.contrast % 2 == 1)
        assert ln.has(AcqFlag.FIRST_IN_REPETITION) == (n % per_frame == 0)
        assert ln.has(AcqFlag.LAST_IN_REPETITION) == ((n + 1) % per_frame == 0)
        assert ln.has(AcqFlag.LAST_IN_MEASUREMENT) == (n == len(lines) - 1)
    # Frame 1 starts where frame 0 would have ended: one TR per profile, each echo at its TE.
    assert lines[0][0] == pytest.approx(h.profiles_per_frame * h.tr_ms * 1e-3 + h.te_ms[0] * 1e-3)
    assert not any(ln.has(AcqFlag.LAST_IN_MEASUREMENT) for _, ln in noise_lines(h, 1))
    with pytest.raises(ValueError, match="tick"):
        noise_lines(dataclasses.replace(h, tick_us=None), 1)
