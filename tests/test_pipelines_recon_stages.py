"""Reconstruction stages on sampling patterns: any numbering, measured traj, off-centre echoes, golden angle,
the pattern cache and the density weights on disk."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pipelines_helpers import (
    BlobTemplate,
    ForecastTemplates,
    frame_lines,
    golden_angle_sampling,
    synthetic_frames,
    track_frames,
)

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.correlation import coil_combine_sos, phase_correlate
from smarttrack.pipelines.frame import header_spokes
from smarttrack.pipelines.nufft import nufft_adjoint
from smarttrack.pipelines.patterns import spoke_points
from smarttrack.pipelines.readout import remove_readout_oversampling, to_forward_order
from smarttrack.pipelines.recon_stages import _Window
from smarttrack.simulation.sequence import small_header

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
POSITIONS = np.array([[-10.3, 5.6], [12.2, -8.7]])  # px, stationary


def _chain(n_devices=2, **stage_overrides):
    data = read_chain_data(CONFIGS / "spheres.toml")
    data["n_devices"] = n_devices
    del data["template"]
    for stage in data["stage"]:
        stage.update(stage_overrides.get(stage["name"], {}))
    return parse_chain(data, "x.toml")


def _assembled(header, lines):
    asm = FrameAssembler(header)
    frames = [f for line in lines for f in asm.add(line, 1)] + asm.flush()
    return frames, asm


def test_any_profile_numbering_and_traj_give_the_frames_the_same_reconstruction():
    header = small_header()
    template = BlobTemplate(header)
    frames = [f for f, _ in synthetic_frames(header, template, lambda t: POSITIONS, 8)]
    # Profiles numbered by angle (an MRD convention): the angular index of each spoke over 2 pi.
    angular = np.argsort(np.argsort(np.asarray(header.angles_rad)))
    streams = {
        "native": [ln for f in frames for ln in frame_lines(f, first_tr=f.frame * 8)],
        "angle-numbered, traj": [
            ln for f in frames for ln in frame_lines(f, angular, with_traj=True, first_tr=f.frame * 8)
        ],
    }
    products = {}
    for name, lines in streams.items():
        assembled, asm = _assembled(header, lines)
        assert len(assembled) == 8 and all(f.complete for f in assembled) and not asm.counters["lines_rejected"]
        pipe = Pipeline(_chain(), templates=template)
        pipe.configure(header)
        products[name] = [pipe.process(f).outputs["pc_product"] for f in assembled]
        assert pipe.ctx.patterns.counters["misses"] == header.acceleration  # the header's own, at configure
    for a, b in zip(products["native"], products["angle-numbered, traj"], strict=True):
        np.testing.assert_allclose(b, a, rtol=2e-3, atol=2e-3 * a.max())


def _bipolar(header):
    """The reversed echoes one raw sample off centre, as bipolar readouts do (|k| up to 0.508 here)."""
    return np.array(
        [header.readout_center + (1.0 if header.is_echo_reversed(e) else 0.0) for e in range(header.n_echoes)]
    )


def test_off_centre_echoes_from_traj_are_reconstructed_at_their_own_points():
    header = small_header()
    template = BlobTemplate(header)
    centers = _bipolar(header)
    sampling = golden_angle_sampling(header, centers)
    ((frame, _),) = synthetic_frames(header, template, lambda t: POSITIONS, 1, sampling=sampling)
    (assembled,), _ = _assembled(header, frame_lines(frame, with_traj=True))
    np.testing.assert_allclose(assembled.centers, frame.centers, atol=1e-3)
    pipe = Pipeline(_chain(), templates=template)
    pipe.configure(header)
    out = pipe.process(assembled).outputs
    pattern = out["pattern"]
    assert [g.echoes for g in pattern.groups] == [(0, 2), (1, 3)]
    # Reference: every echo on its own, exact transform, at its own working k.
    k = remove_readout_oversampling(to_forward_order(assembled.kspace, assembled.reversed), 2)
    tmpl = remove_readout_oversampling(template.spokes(0, assembled.angles_rad, assembled.centers), 2)
    m = phase_correlate(k, tmpl)
    for e in range(header.n_echoes):
        traj = spoke_points(assembled.angles_rad, assembled.centers[e] / 2, 64)
        weighted = (m[e] * pattern.dcf[e]).astype(np.complex128)
        ref = coil_combine_sos(nufft_adjoint(traj, weighted, (64, 64), eps=1e-9), axis=0)
        assert np.abs(out["pc_images"][e] - ref).max() < 5e-3 * ref.max()
    # The same data read as centred (the traj ignored) puts the off-centre echoes' points wrong.
    wrong = dataclasses.replace(assembled, centers=np.full_like(assembled.centers, header.readout_center), outputs={})
    assert np.abs(pipe.process(wrong).outputs["pc_images"][1] - out["pc_images"][1]).max() > 0.05 * ref.max()


@pytest.mark.parametrize("method", ["auto", "pipe_menon", "radial"])
def test_golden_angle_stream_tracks_with_every_frame_a_new_pattern(method):
    header = small_header()
    template = BlobTemplate(header)
    sampling = golden_angle_sampling(header, _bipolar(header))
    pipe = Pipeline(
        _chain(density_compensation={"method": method, "max_patterns": 16}, anatomical_image={"emit_partial": False}),
        templates=template,
    )
    pipe.configure(header)
    before = dict(pipe.ctx.patterns.counters)
    frames = synthetic_frames(header, template, lambda t: POSITIONS, 24, sampling=sampling)
    ev, results = track_frames(pipe, frames, header)
    assert ev.n_frames == 24 and ev.mean_mm < 0.15 and ev.identity_swaps == 0
    counters = pipe.ctx.patterns.counters
    assert counters["misses"] - before["misses"] == 24 and len(pipe.ctx.patterns) == 16
    # auto: the closed form for every pattern first met while streaming (none repeats here)
    assert counters["dcf_first_sight"] == (24 if method == "auto" else 0)
    assert not [e for r in results for e in r.events if e.code == "stage_failed"]
    # The window of 8 frames (the header's acceleration) publishes once full.
    assert [bool(r.images) for r in results] == [False] * 7 + [True] * 17


def test_repeating_patterns_are_built_at_configure_and_reused():
    header = small_header()
    template = BlobTemplate(header)
    pipe = Pipeline(_chain(), templates=template)
    pipe.configure(header)
    calls = template.calls
    assert len(pipe.ctx.patterns) == header.acceleration and calls == header.acceleration
    pc = next(s for s in pipe.stages if s.name == "phase_correlation")
    (pool,) = pc.plan_pools.values()  # one batch size: 4 echoes x 2 coils + the anatomical segment's 2 coils
    assert pool.n_trans == 10 and len(pool) == header.acceleration  # a plan per pattern, pointed at configure
    assert pool.setpts_calls == header.acceleration
    ev, _ = track_frames(pipe, synthetic_frames(header, template, lambda t: POSITIONS, 20), header)
    assert ev.mean_mm < 0.15
    assert pipe.ctx.patterns.counters["misses"] == header.acceleration and template.calls == calls
    assert pool.setpts_calls == header.acceleration  # no setpts while streaming


def test_header_echo_centres_without_traj_make_echo_groups():
    header = dataclasses.replace(small_header(), echo_center_samples=(64.0, 65.0, 64.0, 65.0))
    template = BlobTemplate(header)
    pipe = Pipeline(
        _chain(peak_refinement={"method": "cancellation"}, phase_correlation={"motion_compensation": True}),
        templates=template,
    )
    pipe.configure(header)
    pc = next(s for s in pipe.stages if s.name == "phase_correlation")
    assert sorted(pc.plan_pools) == [4, 6]  # echoes (1, 3); echoes (0, 2) + anatomy
    ev, results = track_frames(pipe, synthetic_frames(header, template, lambda t: POSITIONS, 12), header)
    assert ev.mean_mm < 0.15 and ev.identity_swaps == 0
    assert not [e for r in results for e in r.events if e.code == "stage_failed"]


def test_density_weights_are_kept_on_disk_between_pipelines(tmp_path):
    header = small_header()
    template = BlobTemplate(header)
    first = Pipeline(_chain(), templates=template, cache_dir=tmp_path)
    first.configure(header)
    files = sorted((tmp_path / "dcf").glob("*.npy"))
    assert len(files) == header.acceleration + 1  # the 8 patterns and the full table of the window
    again = Pipeline(_chain(), templates=template, cache_dir=tmp_path)
    again.configure(header)
    counters = again.ctx.patterns.counters
    assert counters["dcf_disk_hits"] == header.acceleration + 1 and counters["dcf_computed"] == 0
    frame, _ = next(synthetic_frames(header, template, lambda t: POSITIONS, 1))
    np.testing.assert_array_equal(
        again.process(frame).outputs["dcf"], first.process(dataclasses.replace(frame, outputs={})).outputs["dcf"]
    )
    radial = Pipeline(_chain(density_compensation={"method": "radial"}), templates=template, cache_dir=tmp_path)
    radial.configure(header)  # analytic weights cost less than a file: not cached
    assert len(list((tmp_path / "dcf").glob("*.npy"))) == header.acceleration + 1


def test_window_replaces_a_patterns_slot_and_otherwise_the_oldest():
    window = _Window(3, 1, (2, 2))
    one = np.ones((1, 2, 2), np.complex64)
    for key, scale in (("a", 1), ("b", 2), ("c", 4)):
        window.put(key, scale * one)
    assert window.full and window.total[0, 0, 0] == 7
    window.put("b", 8 * one)  # the same pattern again: its own slot
    assert window.keys == ["a", "b", "c"] and window.total[0, 0, 0] == 13
    window.put("d", 16 * one)  # a new pattern: the oldest slot ('a')
    assert window.keys == ["d", "b", "c"] and window.total[0, 0, 0] == 28
    np.testing.assert_array_equal(window.total, window.images.sum(axis=0))


def test_forecast_provider_matches_the_template_table():
    # The tests' exact provider is the model of forward.templates, evaluated at the spokes asked for.
    from smarttrack.forward.devices import make_device
    from smarttrack.forward.spins import SimulationGrid
    from smarttrack.forward.templates import DevicePerturbation, template_kspace

    header = small_header()
    grid = SimulationGrid(spacing_mm=0.3, box_mm=(8.0, 8.0))
    device = make_device("sphere")
    table = template_kspace(DevicePerturbation(device, header, 0, grid=grid))
    provider = ForecastTemplates(device, header, grid=grid)
    profiles = np.array([5, 17, 40])
    got = provider.spokes(0, *header_spokes(header, profiles))
    np.testing.assert_allclose(got, table[:, profiles], rtol=1e-4, atol=1e-4 * np.abs(table).max())
    # An off-centre echo samples other points, at other times: other values.
    angles, centers = header_spokes(header, profiles)
    shifted = provider.spokes(0, angles, centers + 1.0)
    assert np.abs(shifted - got).max() > 0.01 * np.abs(got).max()


@pytest.mark.slow  # FORECAST evaluated at every spoke of three samplings, and as a table
def test_phase_correlation_asks_the_provider_for_each_patterns_raw_spokes():
    # FORECAST evaluated exactly at the frame's own spokes (the tests' provider) against the angular-table
    # provider the chains use: the same template samples for the header's spokes (table rows), and samples
    # within the table's interpolation error for off-table spokes (golden angle, off-centre echoes).
    from smarttrack.forward.devices import make_device
    from smarttrack.forward.provider import TableSettings, TemplateProvider
    from smarttrack.forward.spins import SimulationGrid

    header = small_header()
    grid = SimulationGrid(spacing_mm=0.3, box_mm=(8.0, 8.0))
    device = make_device("sphere")
    exact = ForecastTemplates(device, header, grid=grid)
    table = TemplateProvider.build(device, header, TableSettings(grid=grid))
    blob = BlobTemplate(header)
    ((on_table, _),) = synthetic_frames(header, blob, lambda t: POSITIONS, 1)
    sampling = golden_angle_sampling(header, _bipolar(header))
    ((off_table, _),) = synthetic_frames(header, blob, lambda t: POSITIONS, 1, sampling=sampling)
    outs = {}
    for name, provider in (("exact", exact), ("table", table)):
        pipe = Pipeline(_chain(), templates=provider)
        pipe.configure(header)
        outs[name] = [pipe.process(dataclasses.replace(f, outputs={})) for f in (on_table, off_table)]
        assert all(e.code != "stage_failed" for r in outs[name] for e in r.events), name
    for i, rtol in ((0, 1e-4), (1, 2e-3)):
        a, b = (outs[n][i].outputs["pc_template"] for n in ("exact", "table"))
        np.testing.assert_allclose(b, a, rtol=rtol, atol=rtol * np.abs(a).max())
    direct = remove_readout_oversampling(exact.spokes(0, off_table.angles_rad, off_table.centers), 2)
    # (FORECAST's finufft sums are not bit-reproducible between calls: float32 tolerance)
    np.testing.assert_allclose(
        outs["exact"][1].outputs["pc_template"], direct, rtol=1e-4, atol=1e-5 * np.abs(direct).max()
    )
