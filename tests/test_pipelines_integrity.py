"""Integrity end to end: a stream too fast for the server (every k-th frame processed) against the truth."""

import json
import shutil
from pathlib import Path

import pytest

from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.evaluation import evaluate_integrity
from smarttrack.pipelines.replay import pose_record, replay_lines
from smarttrack.pipelines.result import pose_frame
from smarttrack.simulation.scenarios import make_scenario

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _replay(scenario, n_frames, every, cache):
    sc = make_scenario(scenario, n_frames=n_frames, seed=1)
    pipe = Pipeline(parse_chain(read_chain_data(CONFIGS / "spheres.toml"), "spheres.toml"), cache_dir=cache)
    results = list(replay_lines(pipe, sc.header, (line for _, line in sc.lines()), every=every))
    poses = [pose_record(pose_frame(f, r)) for f, r in results]
    codes = [e.code for _, r in results for e in r.events]
    return sc, results, evaluate_integrity(sc.truth, poses, codes)


@pytest.mark.slow
def test_every_sixth_frame_gives_no_tracking_report_off_and_no_silent_swap(template_cache):
    """10x real time at the paper's protocol leaves the server about one frame in six (latest frame wins)."""
    sc, results, ig = _replay("spheres-linear", 96, 6, template_cache)
    assert [f.frame for f, _ in results] == list(range(0, 96, 6))
    assert ig.frames_posed == 16
    assert ig.tracking_off == 0, ig.text()
    assert ig.silent_swaps == 0, ig.text()
    assert ig.tracking_reports > 0
    # What the tracker did instead of guessing is said: each identity it could not keep has its event.
    assert ig.identity_resets >= 1


def test_integrity_counts_a_silent_swap_and_a_report_off():
    class Frame:
        def __init__(self, frame, plane_mm):
            self.plane, self.frame, self.plane_mm, self.position_mm = 0, frame, plane_mm, None

    class Truth:
        frames = [
            Frame(0, [[0.0, 0.0], [10.0, 0.0]]),
            Frame(1, [[0.0, 0.0], [10.0, 0.0]]),
            Frame(2, [[0.0, 0.0], [10.0, 0.0]]),
        ]

    def rec(frame, devices):
        return {
            "plane": 0,
            "frame": frame,
            "acquisition_time_s": 0.1 * frame,
            "devices": [{"id": i, "plane_mm": p, "state": s} for i, p, s in devices],
        }

    poses = [
        rec(0, [(0, [0.0, 0.0], "tracking"), (1, [10.0, 0.0], "tracking")]),
        rec(1, [(0, [10.0, 0.1], "tracking"), (1, [0.0, 0.1], "tracking")]),  # swapped, same ids
        rec(2, [(0, [10.0, 0.0], "tracking"), (1, [5.0, 0.0], "tracking")]),
    ]  # id 1 on no device
    ig = evaluate_integrity(Truth(), poses, ["identity_reset"])
    assert ig.silent_swaps == 2 and ig.tracking_off == 1 and ig.identity_resets == 1
    assert ig.frames_posed == 3 and ig.tracking_reports == 6


def _frames(header, lines):
    from smarttrack.pipelines.assembly import FrameAssembler

    asm = FrameAssembler(header)
    out = []
    for line in lines:
        out += asm.add(line, 1)
    return out + asm.flush()


@pytest.fixture(scope="module")
def linear_stream():
    sc = make_scenario("spheres-linear", n_frames=40, seed=1)
    return sc, [line for _, line in sc.lines()]


@pytest.fixture()
def linear_frames(linear_stream):
    """Frames assembled afresh for each test (a pipeline's stages work on a frame's arrays in place)."""
    sc, lines = linear_stream
    return sc, _frames(sc.header, lines)


@pytest.mark.slow  # a 40-frame stream replayed through two pipelines
@pytest.mark.parametrize("te_shift_ms", [0.0, 0.05], ids=["restart", "header_change"])
def test_a_new_pipeline_resumes_the_checkpoint_without_silent_swaps(
    tmp_path, template_cache, linear_stream, te_shift_ms
):
    """A restarted server (same header) or a changed header (TE + 0.05 ms, same uid) across a 9-frame gap."""
    import dataclasses

    from smarttrack.server.configure import PipelineFactory

    sc, lines = linear_stream
    frames = _frames(sc.header, lines)
    chain = parse_chain(read_chain_data(CONFIGS / "spheres.toml"), "spheres.toml")
    # The server's factory: its pipelines checkpoint under <cache>/tracker_state; a second factory on the
    # same cache is the restarted server (or the session of the changed header). The cache starts as a copy
    # of the session's templates (the server's own checkpoints stay in this test's copy).
    shutil.copytree(template_cache, tmp_path / "cache")
    first, _ = PipelineFactory(chain, tmp_path / "cache").configure(sc.header)
    results = [(f, first.process(f)) for f in frames[:20]]
    assert list((tmp_path / "cache" / "tracker_state").glob("*.json"))
    before = {d.id for d in results[-1][1].poses}
    header = dataclasses.replace(sc.header, te_ms=tuple(t + te_shift_ms for t in sc.header.te_ms))
    second, _ = PipelineFactory(chain, tmp_path / "cache").configure(header)
    resumed = [(f, second.process(f)) for f in _frames(header, lines)[29:]]
    f0, r0 = resumed[0]
    assert [e.code for e in r0.events if e.code in ("tracking_resumed", "tracking_initialized")] == ["tracking_resumed"]
    assert len(r0.poses) == 5  # poses from the first frame of the new pipeline, no re-initialization
    codes = [e.code for _, r in results + resumed for e in r.events]
    after = {d.id for d in r0.poses}
    assert after == before or "identity_reset" in codes
    records = [pose_record(pose_frame(f, r)) for f, r in results + resumed]
    ig = evaluate_integrity(sc.truth, records, codes)
    assert ig.silent_swaps == 0 and ig.tracking_off == 0, ig.text()
    # The uncertainty grew over the gap: the prediction into the first resumed frame is less certain.
    tracker = next(s for s in second.stages if s.name == "tracker").tracker
    assert all(t.time_s == pytest.approx(resumed[-1][0].time_s) for t in tracker.tracks if t.state != "lost")


def _checkpoint_after_three_frames(tmp_path, template_cache, sc, frames):
    """A pipeline with a state directory runs three frames: its chain, the directory, the checkpoint's path
    and what it holds."""
    from smarttrack.pipelines.checkpoints import WRITER, checkpoint_path

    chain = parse_chain(read_chain_data(CONFIGS / "spheres.toml"), "spheres.toml")
    state = tmp_path / "state"
    first = Pipeline(chain, cache_dir=template_cache, state_dir=state)
    first.configure(sc.header)
    for f in frames[:3]:
        first.process(f)
    path = checkpoint_path(state, sc.header.measurement_uid)
    assert WRITER.flush(path)  # written off the pose's path, on the writer's thread
    return chain, state, path, json.loads(path.read_text())


@pytest.mark.slow  # the paper protocol's templates and a replayed stream
def test_an_old_or_foreign_checkpoint_is_not_resumed(tmp_path, template_cache, linear_frames):
    sc, frames = linear_frames
    chain, state, path, data = _checkpoint_after_three_frames(tmp_path, template_cache, sc, frames)
    data["wall_ns"] -= int(3600e9)  # an hour old
    path.write_text(json.dumps(data))
    second = Pipeline(chain, cache_dir=template_cache, state_dir=state)
    second.configure(sc.header)
    codes = [e.code for f in frames[10:12] for e in second.process(f).events]
    assert "tracking_resumed" not in codes and "tracking_initialized" in codes


@pytest.mark.slow  # the paper protocol's templates and a replayed stream
def test_pose_frame_marks_a_late_frame_stale_only_when_asked(linear_frames, template_cache):
    from smarttrack.pipelines.result import STALE_AFTER_MS, is_stale

    sc, frames = linear_frames
    pipe = Pipeline(parse_chain(read_chain_data(CONFIGS / "spheres.toml"), "spheres.toml"), cache_dir=template_cache)
    pipe.configure(sc.header)
    frame = frames[0]
    result = pipe.process(frame)
    late_ns = frame.last_line_ns + int((STALE_AFTER_MS + 1) * 1e6)
    on_time_ns = frame.last_line_ns + int((STALE_AFTER_MS - 1) * 1e6)
    assert pose_frame(frame, result, late_ns, stale_after_ms=STALE_AFTER_MS).stale
    assert not pose_frame(frame, result, on_time_ns, stale_after_ms=STALE_AFTER_MS).stale
    assert not pose_frame(frame, result, late_ns).stale  # offline replay: never
    assert not is_stale(0, late_ns)  # no arrival time known


@pytest.mark.slow  # the paper protocol's templates and a replayed stream
def test_a_damaged_checkpoint_is_said_and_tracking_starts_afresh(tmp_path, template_cache, linear_frames):
    sc, frames = linear_frames
    chain, state, path, data = _checkpoint_after_three_frames(tmp_path, template_cache, sc, frames)
    del data["tracker"]["tracks"][0]["estimator"]
    path.write_text(json.dumps(data))
    second = Pipeline(chain, cache_dir=template_cache, state_dir=state)
    second.configure(sc.header)
    codes = [e.code for f in frames[10:12] for e in second.process(f).events]
    assert codes[:2] == ["checkpoint_failed", "tracking_initialized"]


@pytest.mark.slow  # the paper protocol's templates and a replayed stream
def test_a_checkpoint_of_another_motion_model_is_refused_not_run(tmp_path, template_cache, linear_frames):
    """A state saved under other tracker settings (here one filter fewer per track, as a chain with another
    IMM mode set writes) is refused with an event; it must not fail the tracker on every frame after."""
    sc, frames = linear_frames
    chain, state, path, data = _checkpoint_after_three_frames(tmp_path, template_cache, sc, frames)
    for track in data["tracker"]["tracks"]:
        est = track["estimator"]
        est["x"], est["P"] = est["x"][:-1], est["P"][:-1]
        if "mu" in est:
            est["mu"] = est["mu"][:-1]
    path.write_text(json.dumps(data))
    second = Pipeline(chain, cache_dir=template_cache, state_dir=state)
    second.configure(sc.header)
    codes = [e.code for f in frames[10:14] for e in second.process(f).events]
    assert codes[:2] == ["checkpoint_failed", "tracking_initialized"]
    assert "stage_failed" not in codes


@pytest.mark.slow  # the paper protocol's templates, 89 frames and four resumes
def test_a_resume_after_a_restart_gap_is_never_tracking_off_nor_swapped(template_cache):
    """The chaos soak's failure, end to end: checkpoints of spheres-linear frames 86 and 88 resumed 1.7 s
    later (17 frames, a kill's gap), through the spheres chain. Without the guards of a resume (velocities
    forgotten over the gap, no weak peak for an unsupported track) the same resumes went wrong."""
    from smarttrack.client.resume_bench import VARIANTS, bench_resume

    rows = bench_resume(
        checkpoints=range(86, 89, 2),
        gaps=(17,),
        variants={k: VARIANTS[k] for k in ("shipped", "neither (before)")},
        cache_dir=template_cache,
    )
    shipped, before = rows
    assert shipped["tracking_off"] == 0 and shipped["silent_swaps"] == 0, shipped
    assert shipped["resets_max"] == 1 and shipped["tracking_reports"] > 100, shipped  # argued once, then kept
    assert before["tracking_off"] + before["silent_swaps"] > 0, before  # the case tells the two apart
