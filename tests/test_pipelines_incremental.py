"""Gridding line by line (pipelines/incremental.py) against the whole-frame path, its reference and oracle."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pipelines_helpers import BlobTemplate, frame_lines, golden_angle_sampling, synthetic_frames

from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.incremental import INCREMENTAL, FineGrid
from smarttrack.pipelines.nufft import AdjointPlan, NufftPoints
from smarttrack.pipelines.patterns import spoke_points
from smarttrack.pipelines.registry import Stage, get_stage
from smarttrack.pipelines.replay import replay_lines
from smarttrack.simulation.sequence import small_header

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
N_FRAMES = 12


def _chain(n_devices: int = 2, **stage_overrides):
    data = read_chain_data(CONFIGS / "spheres.toml")
    data["n_devices"] = n_devices
    del data["template"]
    # The spheres chain without its k-space ML refinement: this module compares the two PC and gridding
    # paths, whose images agree to float32; the ML fit's joint device set follows the order of near-equal
    # secondary candidates and moves the poses by ~1e-3 mm where that order flips.
    data["stage"] = [s for s in data["stage"] if s["name"] not in ("noise_estimation", "ml_refinement")]
    for stage in data["stage"]:
        stage.update(stage_overrides.get(stage["name"], {}))
    return parse_chain(data, "x.toml")


def _positions(t):
    # two devices moving at 20 px/s: the tracker's motion hint changes every frame
    return np.array([[-10.3, 5.6], [12.2, -8.7]]) + 20.0 * t


@pytest.fixture(scope="module")
def stream():
    header = small_header()
    template = BlobTemplate(header)
    frames = [f for f, _ in synthetic_frames(header, template, _positions, N_FRAMES)]
    lines = [ln for f in frames for ln in frame_lines(f, first_tr=f.frame * header.profiles_per_frame)]
    return header, template, lines


def _run(header, template, lines, incremental: bool, chain=None):
    pipe = Pipeline(chain or _chain(), templates=template)
    return pipe, [r for _, r in replay_lines(pipe, header, lines, incremental=incremental)]


def _assert_same(reference, results, paths=None):
    assert [r.frame for r in results] == [r.frame for r in reference]
    for ref, got in zip(reference, results, strict=True):
        a, b = ref.outputs["pc_images"], got.outputs["pc_images"]
        np.testing.assert_allclose(b, a, rtol=0, atol=2e-5 * np.abs(a).max())
        if "anatomical" in ref.outputs:
            x, y = ref.outputs["anatomical"], got.outputs["anatomical"]
            np.testing.assert_allclose(y, x, rtol=0, atol=2e-5 * np.abs(x).max())
        pa = np.array([p.position_mm for p in ref.poses])
        pb = np.array([p.position_mm for p in got.poses])
        np.testing.assert_allclose(pb, pa, atol=1e-4)  # mm
        assert [p.state for p in got.poses] == [p.state for p in ref.poses]
    if paths is not None:
        assert [r.recon_path for r in results] == paths


def test_fine_grid_spreading_matches_finufft_type1():
    shape = (64, 48)
    rng = np.random.default_rng(3)
    n, p = 64, 6
    angles = rng.uniform(0, 2 * np.pi, p)
    pts = NufftPoints(spoke_points(angles, np.full(p, 31.7), n))
    data = (rng.standard_normal((3, p * n)) + 1j * rng.standard_normal((3, p * n))).astype(np.complex64)
    want = AdjointPlan(pts, shape, 3, eps=1e-3, upsampfac=1.25)(data)
    grid = FineGrid(shape, 1e-3, 1.25)
    assert grid.nf[0] >= 1.25 * shape[0] and grid.nf[1] >= 1.25 * shape[1]
    acc = np.zeros((3, grid.n_cells), np.complex64)
    assert grid.backend in ("fftw", "scipy")
    for j in rng.permutation(p):  # any order of the profiles: spreading is a sum
        op = grid.operator(pts.x_phase.reshape(p, n)[j], pts.x_read.reshape(p, n)[j])
        op.spread(acc, slice(0, 3), data.reshape(3, p, n)[:, j])
    # scipy.fft on a grid FFTW cannot take (not 64-byte aligned), then in place with finufft's FFTW where found
    unaligned = np.zeros(acc.size + 1, np.complex64)[1:].reshape(acc.shape)
    unaligned[:] = acc
    np.testing.assert_allclose(grid.images(unaligned), want, rtol=0, atol=1e-5 * np.abs(want).max())
    aligned = grid.new_grid(3)
    aligned[:] = acc
    np.testing.assert_allclose(grid.images(aligned), want, rtol=0, atol=1e-5 * np.abs(want).max())


def test_spreading_operators_are_shared_by_grids_and_bounded_in_bytes():
    """A second grid of the same size and options gets the operators the first built (a protocol configured
    again builds none); the cache drops the least recently used beyond its bytes."""
    from smarttrack.pipelines.incremental import OPERATORS, OperatorCache

    shape, n, p = (32, 32), 32, 4
    angles = np.linspace(0, np.pi, p, endpoint=False) + 0.123
    pts = NufftPoints(spoke_points(angles, np.full(p, 15.5), n))
    x_phase, x_read = pts.x_phase.reshape(p, n), pts.x_read.reshape(p, n)
    first, second = FineGrid(shape, 1e-3, 1.25), FineGrid(shape, 1e-3, 1.25)
    hits = OPERATORS.counters["hits"]
    ops = [first.operator(x_phase[j], x_read[j]) for j in range(p)]
    assert [second.operator(x_phase[j], x_read[j]) for j in range(p)] == ops  # the same objects
    assert OPERATORS.counters["hits"] - hits >= p
    # other options or other points: other operators
    assert FineGrid(shape, 1e-4, 1.25).operator(x_phase[0], x_read[0]) is not ops[0]
    assert first.operator(x_phase[0] + np.float32(1e-3), x_read[0]) is not ops[0]
    small = OperatorCache(max_bytes=int(2.5 * ops[0].nbytes))
    for j, op in enumerate(ops):
        small.put(("k", j), op)
    assert small.nbytes <= small.max_bytes and small.counters["evicted"] == p - 2
    assert small.get(("k", 0)) is None and small.get(("k", p - 1)) is ops[p - 1]


_PLANNING_RACE = """
import threading
from smarttrack.pipelines.incremental import FineGrid
from smarttrack.pipelines.nufft import AdjointPlan

def work(i):
    for r in range(4):
        FineGrid((64 + 2 * (r % 2), 64), 1e-3, 1.25)  # finufft plans made and freed, and the grid's FFTW plans
        AdjointPlan(None, (64, 64), n_trans=4, eps=1e-3, upsampfac=1.25, fftw="measure")

threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
for t in threads:
    t.start()
for t in threads:
    t.join()
print("ok")
"""


def test_fine_grids_and_finufft_plans_made_in_threads_at_once_do_not_corrupt_the_heap():
    """Pipelines configure on their own worker threads: the grid's FFTW plans and finufft's must not be planned
    at once (forward.planner.FFTW_PLANNER); without the lock this aborted the process ("corrupted size vs.
    prev_size") in 3 runs of 3. In a child process, so that a crash is a failure, not a lost worker."""
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", _PLANNING_RACE], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]


def test_stage_interface_without_on_line_is_unchanged():
    assert not get_stage("echo_product").handles_lines()
    assert get_stage("phase_correlation").handles_lines()

    class Plain(Stage):
        def process(self, frame, ctx):
            pass

    assert not Plain.handles_lines()
    assert Plain(Plain.Params()).on_line(None, None) is None  # the default does nothing


def test_incremental_matches_the_whole_frame_path(stream):
    header, template, lines = stream
    _, reference = _run(header, template, lines, incremental=False)
    assert all(r.recon_path == "whole_frame:no_lines" for r in reference)
    pipe, results = _run(header, template, lines, incremental=True)
    _assert_same(reference, results, [INCREMENTAL] * N_FRAMES)
    assert any("motion_compensation_mm_s" in r.outputs for r in results)  # the hint was used, and agreed
    assert len(pipe.line_ms) == len(lines)
    # switched off in the chain: the whole-frame path, saying why
    _, off = _run(header, template, lines, True, _chain(phase_correlation={"incremental": False}))
    _assert_same(reference, off, ["whole_frame:disabled"] * N_FRAMES)


def test_lines_out_of_order_missing_and_duplicated_match_the_whole_frame_path(stream):
    header, template, lines = stream
    rng = np.random.default_rng(7)
    per_frame = header.profiles_per_frame * header.n_echoes
    mixed = []
    for r in range(N_FRAMES):
        chunk = lines[r * per_frame : (r + 1) * per_frame]
        order = rng.permutation(len(chunk))
        if r % 3 == 1:
            order = order[: len(order) - 2]  # two lines lost (the profiles stay: the pattern is the same)
        if r == 4:  # a whole profile lost: another pattern, known only when the frame completes
            lost = chunk[0].idx.kspace_encode_step_1
            order = np.array([i for i in order if chunk[i].idx.kspace_encode_step_1 != lost])
        picked = [chunk[i] for i in order]
        picked += [picked[i] for i in rng.choice(len(picked), 3, replace=False)]  # resent copies
        mixed += picked
    _, reference = _run(header, template, mixed, incremental=False)
    _, results = _run(header, template, mixed, incremental=True)
    paths = [INCREMENTAL] * N_FRAMES
    paths[4] = "whole_frame:pattern_mismatch"
    _assert_same(reference, results)
    # A frame that lost lines completes only when the next one starts, whose first line then precedes the
    # tracker's update of the motion hint: that frame is reconstructed whole, and says so.
    for r, got in enumerate(results):
        assert got.recon_path in (paths[r], "whole_frame:motion_hint_changed"), (r, got.recon_path)
    assert sum(r.recon_path == INCREMENTAL for r in results) >= N_FRAMES // 2


def test_foreign_numbering_is_learned_and_golden_angle_falls_back():
    header = small_header()
    template = BlobTemplate(header)
    n = 2 * header.acceleration + 2
    frames = [f for f, _ in synthetic_frames(header, template, _positions, n)]
    angular = np.argsort(np.argsort(np.asarray(header.angles_rad)))  # profiles numbered by angle
    lines = [ln for f in frames for ln in frame_lines(f, angular, with_traj=True, first_tr=f.frame * 8)]
    _, reference = _run(header, template, lines, incremental=False)
    _, results = _run(header, template, lines, incremental=True)
    _assert_same(reference, results)
    paths = [r.recon_path for r in results]
    # the first sight of each pattern in the foreign numbering is reconstructed whole, every repeat line by line
    assert all(p != INCREMENTAL for p in paths[: header.acceleration])
    assert paths[header.acceleration :] == [INCREMENTAL] * (n - header.acceleration)

    golden = [f for f, _ in synthetic_frames(header, template, _positions, 3, sampling=golden_angle_sampling(header))]
    g_lines = [ln for f in golden for ln in frame_lines(f, with_traj=True, first_tr=f.frame * 8)]
    g_ref = _run(header, template, g_lines, incremental=False)[1]
    g_got = _run(header, template, g_lines, incremental=True)[1]
    _assert_same(g_ref, g_got)
    assert all(r.recon_path.startswith("whole_frame:") for r in g_got)


def test_a_failing_line_stage_sends_its_frame_whole_with_an_event(stream):
    header, template, lines = stream
    first = lines[: header.profiles_per_frame * header.n_echoes]
    _, reference = _run(header, template, first, incremental=False)
    pipe = Pipeline(_chain(), templates=template)
    pipe.configure(header)
    asm = FrameAssembler(header)
    # a readout two samples short: the assembler would refuse it; fed to the per-line work, a stage fails on it
    pipe.on_line(dataclasses.replace(first[5], data=first[5].data[:, :-2]))
    assert pipe.line_counters["line_stage_failed"] == 1
    frames = []
    for line in first:
        frames += asm.add(line, 1)
        pipe.on_line(line)
    result = pipe.process(frames[0])
    assert result.recon_path == "whole_frame:line_failed"
    assert [e.code for e in result.events if e.code == "line_stage_failed"] == ["line_stage_failed"]
    _assert_same(reference, [result])


def test_a_line_that_never_reached_the_grid_sends_its_frame_whole(stream):
    header, template, lines = stream
    first = lines[: header.profiles_per_frame * header.n_echoes]
    _, reference = _run(header, template, first, incremental=False)
    pipe = Pipeline(_chain(), templates=template)
    pipe.configure(header)
    asm = FrameAssembler(header)
    frames = []
    for i, line in enumerate(first):
        frames += asm.add(line, 1)
        if i != 9:  # the assembler has it, the per-line work never saw it (a lane that dropped it)
            pipe.on_line(line)
    result = pipe.process(frames[0])
    assert result.recon_path == "whole_frame:lines_not_gridded"
    _assert_same(reference, [result])


def _reordered(header, lines, seed, lose):
    """The first four frames' lines shuffled within each frame, ``lose(r, lines)`` applied to frame ``r``'s,
    and the first two of each frame sent again."""
    rng = np.random.default_rng(seed)
    per_frame = header.profiles_per_frame * header.n_echoes
    mixed = []
    for r in range(4):
        chunk = lines[r * per_frame : (r + 1) * per_frame]
        picked = lose(r, [chunk[i] for i in rng.permutation(len(chunk))])
        mixed += picked + picked[:2]  # resent copies
    return mixed


def _readout_chain(*stages):
    """The spheres chain's readout stages (and ``stages`` after them), no template."""
    data = read_chain_data(CONFIGS / "spheres.toml")
    del data["template"]
    data["stage"] = [{"name": n} for n in ("readout_reversal", "readout_oversampling", *stages)]
    return parse_chain(data, "x.toml")


def test_noise_estimate_from_lines_as_they_arrive_equals_the_whole_frames(stream, monkeypatch):
    """``noise_estimation`` takes each line's margin powers as it arrives; at the frame's end its sigma is the
    whole-frame estimate's exactly, with lines out of order, lost and resent, and no frame is estimated whole."""
    from smarttrack.pipelines import ml_refinement

    header, template, lines = stream

    def lose(r, picked):
        if r != 1:
            return picked
        # two lines of the estimate's echo (the last) lost
        lost = [i for i, ln in enumerate(picked) if ln.idx.contrast == header.n_echoes - 1][:2]
        return [ln for i, ln in enumerate(picked) if i not in lost]

    mixed = _reordered(header, lines, 3, lose)
    whole_calls = []
    whole = ml_refinement.estimate_noise_sigma

    def counted(*args, **kwargs):
        whole_calls.append(1)
        return whole(*args, **kwargs)

    monkeypatch.setattr(ml_refinement, "estimate_noise_sigma", counted)
    sigmas = {}
    for incremental in (False, True):
        pipe = Pipeline(_readout_chain("noise_estimation"), templates=template)
        whole_calls.clear()
        sigmas[incremental] = [
            r.outputs["noise_sigma"] for _, r in replay_lines(pipe, header, mixed, incremental=incremental)
        ]
        assert len(whole_calls) == (0 if incremental else len(sigmas[incremental]))
    assert len(sigmas[True]) == len(sigmas[False]) >= 3
    for a, b in zip(sigmas[False], sigmas[True], strict=True):
        np.testing.assert_array_equal(a, b)
        assert np.all(np.isfinite(a))


def test_working_kspace_from_lines_as_they_arrive_equals_the_whole_frames(stream, monkeypatch):
    """``readout_oversampling`` keeps each line's crop as it arrives and hands the frame's working k-space on
    from them: the whole-frame crop exactly, with lines out of order, lost and resent; a chain whose earlier
    k-space stage has no ``on_line`` crops every frame whole."""
    from smarttrack.pipelines.recon_stages import ReadoutReversal

    header, template, lines = stream
    mixed = _reordered(header, lines, 5, lambda r, picked: picked[3:] if r == 2 else picked)  # three lines lost
    spaces = {}
    for incremental in (False, True):
        pipe = Pipeline(_readout_chain(), templates=template)
        spaces[incremental] = [
            r.outputs["kspace"] for _, r in replay_lines(pipe, header, mixed, incremental=incremental)
        ]
        crop = next(s for s in pipe.stages if s.name == "readout_oversampling")
        frames = len(spaces[incremental])
        assert crop.counters == ({"frames_from_lines": frames} if incremental else {"frames_whole": frames})
    assert len(spaces[True]) == len(spaces[False]) == 4
    for a, b in zip(spaces[False], spaces[True], strict=True):
        np.testing.assert_array_equal(b, a)
    monkeypatch.setattr(ReadoutReversal, "on_line", Stage.on_line)
    pipe = Pipeline(_readout_chain(), templates=template)
    got = [r.outputs["kspace"] for _, r in replay_lines(pipe, header, mixed, incremental=True)]
    assert not pipe.ctx.line_readouts
    assert next(s for s in pipe.stages if s.name == "readout_oversampling").counters == {}
    for a, b in zip(spaces[False], got, strict=True):
        np.testing.assert_array_equal(b, a)
