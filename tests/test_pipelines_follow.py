"""The plane_follow stage: dead band, step and range clamps, rate limit, refusals, outliers, and in the chain."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pipelines_helpers import BlobTemplate, synthetic_frames
from test_pipelines_chain import CONFIGS

from smarttrack.forward.provider import TemplateProvider
from smarttrack.pipelines.chain import ChainConfigError, Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.follow import PlaneFollow, clamp_move, plane_correction
from smarttrack.pipelines.frame import Frame
from smarttrack.pipelines.registry import ChainContext, parse_params
from smarttrack.pipelines.tracking import Tracker, TrackerSettings
from smarttrack.protocol.codec import decode, encode
from smarttrack.protocol.messages import CORONAL, SAGITTAL, DevicePose, DeviceState, PlaneRequest
from smarttrack.simulation.sequence import small_header

FRAME_S = 0.1  # one undersampled frame; dual-plane frames alternate the planes


def _header():
    return small_header("follow-test", planes=(CORONAL, SAGITTAL))


def _stage(header, **params):
    stage = PlaneFollow(parse_params(PlaneFollow, params))
    ctx = ChainContext(header=header, n_devices=1)
    stage.configure(ctx)
    return stage, ctx


def _frame(header, r: int, plane: int, pose: DevicePose | None) -> Frame:
    """A frame as the stage sees it after the tracker: its number, plane, time and the tracker's poses."""
    empty = np.zeros((header.n_echoes, header.n_coils, 0, header.n_samples), np.complex64)
    frame = Frame(
        header,
        r,
        plane,
        np.zeros(0, np.int64),
        empty,
        np.zeros((header.n_echoes, 0), bool),
        np.zeros((header.n_echoes, 0), bool),
        np.zeros(0),
        np.zeros((header.n_echoes, 0)),
        np.zeros(0, np.int64),
        r * FRAME_S,
        0,
        0,
    )
    frame.outputs["poses"] = () if pose is None else (pose,)
    return frame


def _pose(tip_mm, state=DeviceState.TRACKING, sd_mm=0.2, device=0) -> DevicePose:
    return DevicePose(
        id=device,
        position_mm=tuple(float(x) for x in tip_mm),
        plane_mm=(0.0, 0.0),
        velocity_mm_s=(0.0, 0.0, 0.0),
        score=1.0,
        state=state,
        position_sd_mm=(sd_mm,) * 3,
    )


def _run(stage, ctx, tips, states=None, start=0):
    """Frames alternating plane 0 / 1 with the tip at ``tips[r]``; (requests, events) per frame."""
    out = []
    for r, tip in enumerate(tips, start):
        state = DeviceState.TRACKING if states is None else states[r - start]
        frame = _frame(ctx.header, r, r % 2, None if tip is None else _pose(tip, state))
        stage.process(frame, ctx)
        out.append((list(frame.outputs["plane_requests"]), list(frame.outputs.get("events", []))))
    return out


def _requests(out):
    return [q for reqs, _ in out for q in reqs]


def _events(out, code):
    return [e for _, evs in out for e in evs if e.code == code]


def test_plane_correction_moves_along_the_slab_normal_only_unless_in_plane():
    tip = np.array([3.0, -4.0, 12.0])
    assert np.allclose(plane_correction(CORONAL, tip), [0.0, -4.0, 0.0])  # coronal: slice along y
    assert np.allclose(plane_correction(SAGITTAL, tip), [3.0, 0.0, 0.0])  # sagittal: slice along x
    assert np.allclose(plane_correction(CORONAL, tip, in_plane=True), tip)
    move, cut = clamp_move(np.array([3.0, 4.0, 0.0]), 2.5)
    assert cut and np.allclose(move, [1.5, 2.0, 0.0])
    assert clamp_move(np.array([0.3, 0.0, 0.0]), 2.5) == (pytest.approx(np.array([0.3, 0.0, 0.0])), False)


def test_tip_inside_the_dead_band_moves_no_plane():
    header = _header()
    stage, ctx = _stage(header, dead_band_mm=1.5)
    # 1.4 mm off both slab centres (coronal y, sagittal x), and far off the FOV centre in-plane.
    out = _run(stage, ctx, [(1.4, -1.4, 20.0)] * 20)
    assert _requests(out) == [] and stage.n_requests == 0


def test_tip_outside_the_dead_band_centres_each_slab_keeping_orientation():
    header = _header()
    stage, ctx = _stage(header, dead_band_mm=1.5, confirm_frames=2)
    out = _run(stage, ctx, [(2.5, -2.0, 20.0)] * 4)
    first = _requests(out[:1])
    assert first == []  # confirm_frames 2: the first evaluation off centre moves nothing
    reqs = _requests(out)
    assert sorted(q.plane for q in reqs) == [0, 1]
    for q in reqs:
        prescribed = header.planes[q.plane]
        assert (q.geometry.read_dir, q.geometry.phase_dir, q.geometry.slice_dir) == (
            prescribed.read_dir,
            prescribed.phase_dir,
            prescribed.slice_dir,
        )
        assert abs(q.geometry.slice_offset_mm(np.array([2.5, -2.0, 20.0]))) < 1e-9  # tip at the slab centre
        assert q.reason == "follow" and q.source == "plane_follow device 0"
        assert (q.measurement_uid, q.frame, q.from_plane) == ("follow-test", 1, 1)
        assert decode(encode(q), PlaneRequest) == q
    # In-plane the FOV centre stays: only the through-plane coordinate moved.
    assert {q.plane: q.geometry.position_mm for q in reqs} == {0: (0.0, -2.0, 0.0), 1: (2.5, 0.0, 0.0)}
    assert _requests(out[2:]) == []  # centred: nothing more to ask


def test_in_plane_option_also_centres_the_fov_on_the_tip():
    header = _header()
    stage, ctx = _stage(header, in_plane=True, in_plane_dead_band_mm=5.0, max_step_mm=50.0)
    reqs = _requests(_run(stage, ctx, [(0.5, 0.2, 12.0)] * 3))
    assert {q.plane for q in reqs} == {0, 1}
    # The FOV centre goes onto the tip in-plane; through-plane the tip is inside the dead band and stays.
    assert {q.plane: q.geometry.position_mm for q in reqs} == {
        0: pytest.approx((0.5, 0.0, 12.0)),
        1: pytest.approx((0.0, 0.2, 12.0)),
    }


def test_a_large_move_is_cut_to_the_step_limit_with_an_event_and_continued_later():
    header = _header()
    stage, ctx = _stage(header, max_step_mm=3.0, min_interval_s=0.0, confirm_frames=1, planes=(0,))
    out = _run(stage, ctx, [(0.0, 10.0, 0.0)] * 6)
    ys = [q.geometry.position_mm[1] for q in _requests(out)]
    assert ys == pytest.approx([3.0, 6.0, 9.0, 10.0])
    assert [q.reason for q in _requests(out)] == ["follow_clamped"] * 3 + ["follow"]
    clamped = _events(out, "plane_request_clamped")
    assert len(clamped) == 3 and clamped[0].level == "warning"
    assert clamped[0].context["limit"] == "step" and clamped[0].context["wanted_mm"] == pytest.approx(10.0)
    assert clamped[0].context["limit_mm"] == 3.0 and clamped[0].context["request_plane"] == 0


def test_a_plane_never_goes_farther_than_the_range_limit_from_its_prescription():
    header = _header()
    stage, ctx = _stage(header, max_step_mm=30.0, max_offset_mm=5.0, min_interval_s=0.0, confirm_frames=1, planes=(1,))
    out = _run(stage, ctx, [(20.0, 0.0, 0.0)] * 5)
    reqs = _requests(out)
    assert len(reqs) == 1 and reqs[0].geometry.position_mm == pytest.approx((5.0, 0.0, 0.0))
    assert reqs[0].reason == "follow_clamped"
    clamped = _events(out, "plane_request_clamped")
    assert clamped[0].context["limit"] == "range" and clamped[0].context["wanted_mm"] == pytest.approx(20.0)


def test_requests_are_rate_limited_per_plane_on_acquisition_time():
    header = _header()
    stage, ctx = _stage(header, min_interval_s=0.5, dead_band_mm=0.5, confirm_frames=1)
    tips = [(0.0, 10.0 * r * FRAME_S, 0.0) for r in range(60)]  # 10 mm/s through the coronal slab
    reqs = [q for q in _requests(_run(stage, ctx, tips)) if q.plane == 0]
    times = np.array([q.frame * FRAME_S for q in reqs])
    assert len(reqs) >= 8 and np.diff(times).min() >= 0.5 - 1e-9
    assert np.diff([q.geometry.position_mm[1] for q in reqs]).max() <= 3.0 + 1e-9  # the step limit


@pytest.mark.parametrize("state", [DeviceState.COASTING, DeviceState.LOST, DeviceState.REACQUIRED, None])
def test_no_request_while_the_device_is_not_tracking(state):
    header = _header()
    stage, ctx = _stage(header, confirm_frames=1, min_interval_s=0.0)
    tip = (8.0, 8.0, 0.0)  # far off both slab centres
    assert _run(stage, ctx, [None] * 3) == [([], [])] * 3  # before the tracker has the device: silent
    assert _requests(_run(stage, ctx, [(0.0, 0.0, 0.0)] * 2, start=3)) == []  # tracking, centred
    tips = [None] * 10 if state is None else [tip] * 10
    out = _run(stage, ctx, tips, states=[state] * 10, start=5)
    assert _requests(out) == [] and stage.n_refused == 13
    paused = _events(out, "plane_follow_paused")
    assert len(paused) == 1 and paused[0].context["state"] == (state or "absent")
    back = _run(stage, ctx, [tip] * 2, start=15)
    assert len(_events(back, "plane_follow_resumed")) == 1 and back[0][1][0].context["paused_frames"] == 10
    assert {q.plane for q in _requests(back)} == {0, 1}


def test_no_move_along_a_direction_where_the_tip_is_too_uncertain():
    header = _header()
    stage, ctx = _stage(header, confirm_frames=1, max_position_sd_mm=1.0, planes=(0,))
    uncertain_y = DevicePose(
        id=0,
        position_mm=(8.0, 8.0, 0.0),
        plane_mm=(0.0, 0.0),
        velocity_mm_s=(0.0,) * 3,
        score=1.0,
        state=DeviceState.TRACKING,
        position_sd_mm=(0.2, 2.5, 0.2),
    )
    for r in range(6):
        frame = _frame(header, r, 0, uncertain_y)  # coronal only: its slab normal y is what is not known
        stage.process(frame, ctx)
        assert frame.outputs["plane_requests"] == []
    assert stage.n_uncertain == 6 and stage.n_refused == 0
    frame = _frame(header, 6, 0, _pose((8.0, 8.0, 0.0), sd_mm=0.2))
    stage.process(frame, ctx)
    assert [q.plane for q in frame.outputs["plane_requests"]] == [0]


def test_an_operator_move_of_the_plane_is_where_the_next_request_starts():
    header = _header()
    stage, ctx = _stage(header, confirm_frames=1, min_interval_s=0.0, planes=(0,))
    frame = _frame(header, 0, 0, _pose((0.0, 2.0, 0.0)))
    frame.line_geometry = dataclasses.replace(CORONAL, position_mm=(0.0, 2.0, 0.0))  # the scanner's plane now
    stage.process(frame, ctx)
    assert frame.outputs["plane_requests"] == []  # the plane the frame shows already holds the tip


def _dual_plane_track(tips_mm, outliers, seed=3):
    """Poses of a real Tracker fed dual-plane candidates of ``tips_mm[r]`` with 0.15 mm noise; ``outliers[r]``
    is None, or (u, v) mm offsets of a false candidate that is *stronger* than the true one (``replace``: the
    true one missing that frame)."""
    rng = np.random.default_rng(seed)
    header = _header()
    tracker = Tracker(TrackerSettings(), 1, 1.2, fov_mm=header.fov_mm, slice_thickness_mm=header.slice_thickness_mm)
    poses = []
    for r, tip in enumerate(tips_mm):
        t = r * FRAME_S
        geometry = header.planes[r % 2]
        true = geometry.to_plane_mm(np.asarray(tip)) + rng.normal(0, 0.15, 2)
        if r == 0:
            tracker.initialize(geometry.to_scanner_mm(true[None]), np.array([1.0]), t)
        else:
            cand, scores = true[None], np.array([1.0])
            if outliers[r] is not None:
                offset, replace_true = outliers[r]
                false = true + np.asarray(offset)
                cand, scores = (
                    (false[None], np.array([1.5])) if replace_true else (np.stack([false, true]), np.array([1.5, 1.0]))
                )
            tracker.step(t, geometry, cand, scores)
        tr = tracker.tracks[0]
        poses.append(
            DevicePose(
                id=tr.id,
                position_mm=tuple(tr.position_mm.tolist()),
                plane_mm=(0.0, 0.0),
                velocity_mm_s=tuple(tr.velocity_mm_s.tolist()),
                score=float(tr.score),
                state=tr.state,
                position_sd_mm=tuple(tracker.position_sd_mm(tr, t).tolist()),
            )
        )
    return header, poses


@pytest.mark.parametrize("replace_true", [False, True], ids=["extra_peak", "replaced_peak"])
def test_injected_detection_outliers_do_not_make_the_planes_jump(replace_true):
    n = 120
    # The tip advances 0.7 mm/s through the coronal slab (y) and 0.5 mm/s through the sagittal one (x); the
    # tracker's planes stay where they are (nothing here honours a request), so it stays within their slabs
    # (7.5 mm half-thickness, plus the tracker's support margin): candidates outside would not support it.
    tips = [(0.5 * r * FRAME_S, 0.7 * r * FRAME_S, 5.0) for r in range(n)]
    rng = np.random.default_rng(11)
    outliers = [None] * n
    for r in rng.choice(np.arange(5, n), size=15, replace=False):
        # A false peak 6-15 mm off in either in-plane direction, i.e. through the other plane's slab.
        outliers[r] = (rng.choice([-1, 1], 2) * rng.uniform(6.0, 15.0, 2), replace_true)
    header, poses = _dual_plane_track(tips, outliers)
    stage, ctx = _stage(header)
    moves = {0: [], 1: []}
    for r, pose in enumerate(poses):
        frame = _frame(header, r, r % 2, pose)
        stage.process(frame, ctx)
        for q in frame.outputs["plane_requests"]:
            axis = 1 if q.plane == 0 else 0
            moves[q.plane].append((r, q.geometry.position_mm[axis], tips[r][axis]))
    for plane in (0, 1):
        assert moves[plane], f"plane {plane} never followed the tip"
        pos = np.array([m[1] for m in moves[plane]])
        truth = np.array([m[2] for m in moves[plane]])
        # Never a jump: each request moves at most the step limit, and lands near where the tip truly is.
        assert np.abs(np.diff(np.concatenate([[0.0], pos]))).max() <= 3.0 + 1e-9
        assert np.abs(pos - truth).max() < 1.5, (plane, np.abs(pos - truth).max())
    # And the planes kept up: the last request of the coronal plane is within the dead band of the tip.
    assert abs(moves[0][-1][1] - tips[-1][1]) < 1.5 + 0.7 * 0.5
    # Frames the outliers made coast (or, three in a row, lose the device) asked for nothing.
    assert all(poses[r].state == DeviceState.TRACKING for plane in (0, 1) for r, _, _ in moves[plane])
    assert any(p.state != DeviceState.TRACKING for p in poses) == replace_true


def test_configure_refuses_a_chain_without_a_tracker_or_with_a_foreign_plane():
    header = _header()
    data = read_chain_data(CONFIGS / "spheres.toml")
    data["stage"] = [t for t in data["stage"] if t["name"] != "tracker"] + [{"name": "plane_follow", "device": 0}]
    with pytest.raises(ChainConfigError, match=r"follow.toml: stage\[\d+\] 'plane_follow': consumes 'poses'.*tracker"):
        parse_chain(data, "follow.toml")
    with pytest.raises(ValueError, match="planes"):
        _stage(header, planes=(2,))
    ctx = ChainContext(header=header, n_devices=2)
    with pytest.raises(ValueError, match="n_devices 1"):
        PlaneFollow(PlaneFollow.Params()).configure(ctx)


def _follow_chain(**params):
    data = read_chain_data(CONFIGS / "spheres.toml")
    data["n_devices"] = 1
    del data["template"]
    data["stage"].append({"name": "plane_follow", **params})
    return parse_chain(data, "follow.toml")


def test_bad_parameters_name_the_stage_and_key():
    with pytest.raises(ChainConfigError, match=r"'plane_follow'\.max_step_mm: must be > 0"):
        _follow_chain(max_step_mm=0.0)
    with pytest.raises(ChainConfigError, match=r"'plane_follow'\.dead_band_mm: expected a number"):
        _follow_chain(dead_band_mm="1 mm")


def test_the_chain_carries_the_requests_in_its_result_and_a_failed_frame_has_none():
    """The whole chain on a synthetic device 15 mm off the FOV centre: with in_plane following the requests
    are in FrameResult.plane_requests; a frame whose stages fail has none, and the next frame goes on."""
    header = small_header("follow-chain")
    template = BlobTemplate(header)
    provider = TemplateProvider.from_function(
        header, lambda plane, echo, k, t: template.echo_kspace(echo, k), name="blob"
    )
    pipe = Pipeline(_follow_chain(in_plane=True, in_plane_dead_band_mm=5.0, min_interval_s=0.0), templates=provider)
    pipe.configure(header)
    device_px = np.array([[12.5, 0.0]])  # 15 mm along read
    results = []
    for frame, _ in synthetic_frames(header, template, lambda t: device_px, 10):
        if frame.frame == 6:
            frame.kspace = frame.kspace[:, :, :, :7]  # a broken frame: the readout stages fail on it
        results.append(pipe.process(frame))
    assert results[6].plane_requests == () and any(e.code == "stage_failed" for e in results[6].events)
    reqs = [q for r in results for q in r.plane_requests]
    assert reqs and all(q.plane == 0 and q.reason in ("follow", "follow_clamped") for q in reqs)
    assert all(r.plane_requests == tuple(r.outputs.get("plane_requests", ())) for i, r in enumerate(results) if i != 6)
    # The FOV centre walks to the device along read, by at most the step limit per request.
    xs = [q.geometry.position_mm[0] for q in reqs]
    assert np.diff([0.0, *xs]).max() <= 3.0 + 1e-9 and xs[-1] == pytest.approx(15.0, abs=0.5)
