"""Plane geometry that changes inside one measurement: frames map through their own plane, a rotation is refused,
the simulator honours plane requests, and the closed loop (simulator + chain + plane_follow) keeps the planes on
the needle tip. Offline: no Zenoh, the small protocol."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from protocol_factories import make_header, make_lines

from smarttrack.client.follow_bench import closed_loop
from smarttrack.forward.spins import SimulationGrid
from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.protocol.consistency import PlaneRotated, moved_planes
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import CORONAL, SAGITTAL, DeviceState
from smarttrack.simulation.scenarios import GroundTruth, make_scenario
from smarttrack.simulation.sequence import small_header

CHAIN = Path(__file__).resolve().parents[1] / "configs" / "needle-insertion.toml"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("geometry-templates")


# The stream's needle neighbourhood, coarser than the scenario's own: each through-slice state costs a quarter.
GRID = SimulationGrid(spacing_mm=0.5, box_mm=(20.0, 20.0))


def _chain():
    """The shipped needle-insertion chain, its templates on a coarser FORECAST grid (an eighth of the spins)."""
    data = read_chain_data(CHAIN)
    data["template"]["spacing_mm"] = 0.3
    return parse_chain(data, "needle-insertion-coarse.toml")


def _moved(geometry, by_mm):
    position = tuple(float(a + b) for a, b in zip(geometry.position_mm, by_mm, strict=True))
    return dataclasses.replace(geometry, position_mm=position)


def _insertion(n_frames, uid="geom", grid=GRID):
    header = small_header(uid, planes=(CORONAL, SAGITTAL))
    return make_scenario("needle-insertion", n_frames=n_frames, seed=4, header=header, grid=grid)


def test_each_frame_carries_the_plane_its_lines_were_acquired_in():
    header = make_header(n_planes=1)
    lines = make_lines(header, 3, np.random.default_rng(1))
    per = header.profiles_per_frame * header.n_echoes
    shifted = _moved(header.planes[0], (0.0, 2.5, -1.0))
    lines[per : 2 * per] = [dataclasses.replace(ln, position=shifted.position_mm) for ln in lines[per : 2 * per]]
    asm = FrameAssembler(header)
    frames = [f for ln in lines for f in asm.add(ln, 0)] + asm.flush()
    assert [f.geometry for f in frames] == [header.planes[0], shifted, header.planes[0]]
    assert frames[0].geometry is header.planes[0]  # nothing moved: the header's own object
    assert asm.counters["lines_rejected"] == 0


def test_a_plane_moves_between_frames_never_within_one():
    header = make_header(n_planes=1)
    lines = make_lines(header, 1, np.random.default_rng(2))
    asm = FrameAssembler(header)
    asm.add(lines[0], 0)
    with pytest.raises(ProtocolError) as info:
        asm.add(dataclasses.replace(lines[1], position=(0.0, 0.5, 0.0)), 0)
    assert info.value.field == "position" and "between frames" in info.value.reason
    assert asm.counters["lines_rejected"] == 1


def test_a_rotated_plane_is_refused_and_counted():
    header = make_header(n_planes=1)
    line = make_lines(header, 1, np.random.default_rng(3))[0]
    a = np.deg2rad(2.0)  # far less than any template covers, far more than float32 rounding
    read = (float(np.cos(a)), float(np.sin(a)), 0.0)
    slice_dir = (float(-np.sin(a)), float(np.cos(a)), 0.0)
    asm = FrameAssembler(header)
    with pytest.raises(PlaneRotated) as info:
        asm.add(dataclasses.replace(line, read_dir=read, slice_dir=slice_dir), 0)
    assert info.value.field == "read_dir" and "new measurement" in info.value.reason
    assert asm.counters["lines_rotated"] == asm.counters["lines_rejected"] == 1


def test_moved_planes_tells_a_translation_from_any_other_header_change():
    header = make_header(n_planes=2)
    planes = (header.planes[0], _moved(header.planes[1], (3.0, 0.0, 0.0)))
    assert moved_planes(header, dataclasses.replace(header, planes=planes)) == (1,)
    assert moved_planes(header, header) is None
    p1 = header.planes[1]
    turned = dataclasses.replace(p1, read_dir=p1.phase_dir, phase_dir=p1.read_dir)
    assert moved_planes(header, dataclasses.replace(header, planes=(header.planes[0], turned))) is None
    assert moved_planes(header, dataclasses.replace(header, planes=planes, tr_ms=header.tr_ms + 1)) is None


def test_the_simulator_applies_a_request_after_its_latency_and_records_the_plane_in_the_truth():
    sc = _insertion(8, grid=SimulationGrid(spacing_mm=0.6, box_mm=(12.0, 12.0)))  # no tracking: any signal does
    sim = sc.simulator
    moved = _moved(CORONAL, (0.0, 1.5, 0.0))
    lines = sc.lines()
    per = sc.header.profiles_per_frame * sc.header.n_echoes
    first = [next(lines) for _ in range(per)]  # frame 0 (coronal) is under way
    assert sim.request_plane(0, moved, latency_frames=1)  # from frame 2 on (the next is frame 1)
    assert not sim.request_plane(0, dataclasses.replace(moved, read_dir=(0.0, 0.0, 1.0), phase_dir=(1.0, 0.0, 0.0)))
    rest = [ln for _, ln in lines]
    used = [ln.position for _, ln in first] + [ln.position for ln in rest]
    by_frame = [used[g * per] for g in range(8)]
    assert by_frame == [CORONAL.position_mm] + [SAGITTAL.position_mm, moved.position_mm] * 3 + [SAGITTAL.position_mm]
    assert sim.geometries[2] == moved and sim.n_requests_applied == 1 and sim.n_requests_refused == 1
    # The truth says which plane each frame used, and reads back.
    back = GroundTruth.from_jsonl(sc.truth.to_jsonl())
    assert back.frames[2].geometry == moved and back.frames[0].geometry == CORONAL
    np.testing.assert_allclose(back.frames[2].plane_mm, moved.to_plane_mm(back.frames[2].position_mm))


@pytest.mark.slow  # the needle templates of the small protocol are simulated here (the module's cache)
def test_the_tracker_maps_each_frame_through_its_own_plane(cache):
    """The coronal plane moved 4 mm in-plane (along read) mid-stream: through each frame's own geometry the
    track stays on the tip; through the header's plane (frames without their geometry) it jumps 4 mm."""
    sc = _insertion(24, uid="geom-inplane")
    sc.simulator.request_plane(0, _moved(CORONAL, (4.0, 0.0, 0.0)), latency_frames=10)
    lines = [line for _, line in sc.lines()]
    assert sc.simulator.geometries[10].position_mm == (4.0, 0.0, 0.0)
    errors = []
    for keep_geometry in (True, False):
        pipe = Pipeline(_chain(), cache_dir=cache)
        pipe.configure(sc.header)
        asm = FrameAssembler(sc.header)
        err = []
        for line in lines:
            for frame in asm.add(line, 0):
                if not keep_geometry:
                    frame.line_geometry = None
                result = pipe.process(frame)
                true = sc.truth.position_at(frame.time_s)[0]
                if result.poses:
                    err.append(np.linalg.norm(np.subtract(result.poses[0].position_mm, true)))
        errors.append(np.array(err))
    own, header_only = errors
    assert own.size == header_only.size >= 20
    assert own.max() < 1.0, own
    assert header_only[-6:].min() > 2.0, header_only  # the control: the test can fail


@pytest.mark.slow  # two 60-frame closed-loop runs, simulated as they go (about 30 s on the shared machine)
def test_closed_loop_keeps_the_slabs_on_the_tip(cache):
    """needle-insertion on the small protocol, 4 s: following, the planes move and the tip stays near both slab
    centres while the device is tracked all along; fixed, the coronal slab falls behind the tip."""
    runs = {}
    for follow in (True, False):
        chain = _chain()
        stages = [
            (n, dataclasses.replace(p, dead_band_mm=0.5, confirm_frames=1, min_interval_s=0.2))
            if n == "plane_follow"
            else (n, p)
            for n, p in chain.stages
        ]
        pipe = Pipeline(dataclasses.replace(chain, stages=tuple(stages)), cache_dir=cache)
        runs[follow] = closed_loop(_insertion(60, uid="geom-loop"), pipe, follow=follow, latency_frames=1)
    followed, fixed = runs[True].summary(), runs[False].summary()
    assert runs[True].requests_applied >= 2 and runs[False].requests_applied == 0
    assert followed["frames_lost"] == fixed["frames_lost"] == 0
    assert all(f.state == DeviceState.TRACKING for f in runs[True].frames[2:])
    assert followed["rms_mm"] < 0.5, followed
    assert followed["max_slab_offset_mm"]["0"] < 1.3 < fixed["max_slab_offset_mm"]["0"], (followed, fixed)
    ys = [f.plane_positions_mm[0][1] for f in runs[True].frames]
    assert ys[-1] > 0.5 and np.all(np.diff(ys) >= 0)  # the coronal plane went with the needle, never back
