"""The server's per-line work: lines through the worker queue's line lane, in order with the frames, and a
session whose frames are gridded line by line as the offline replay's are (no Zenoh: the session is fed
directly, as in test_server_session.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pipelines_helpers import BlobTemplate, frame_lines, synthetic_frames
from server_helpers import wait_for

from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.incremental import INCREMENTAL
from smarttrack.pipelines.replay import replay_lines
from smarttrack.server.configure import PipelineFactory
from smarttrack.server.events import EventLog
from smarttrack.server.session import SessionManager, SessionSettings, State
from smarttrack.server.worker import LatestFrameQueue, LineWork
from smarttrack.simulation.sequence import small_header


def test_line_lane_keeps_put_order_with_the_frames_and_counts_what_it_drops():
    q: LatestFrameQueue[str] = LatestFrameQueue(capacity=2)
    q.put_line("l0")
    q.put_line("l1")
    q.put("f0")
    q.put_line("l2")
    got = []
    while (item := q.get(timeout_s=0.01)) is not None:
        got.append(item[0].line if isinstance(item[0], LineWork) else item[0])
        if item[0] == "f0":
            q.put("f1")
    assert got == ["l0", "l1", "f0", "l2", "f1"] and q.n_lines_shed == 0
    q.line_capacity = 2
    assert q.put_line("a") and q.put_line("b")
    assert not q.put_line("c")  # the oldest waiting line made room
    assert q.n_lines_dropped == 1 and q.lines_waiting == 2
    # a frame dropped for latest-frame-wins leaves the lines alone when they name no frame
    q.put("g0")
    q.put("g1")
    q.put("g2")
    assert q.n_dropped == 1 and q.lines_waiting == 2


def test_a_dropped_frame_takes_its_lines_out_of_the_lane_and_a_worker_a_frame_behind_sheds_line_work():
    # Behind at 10x real time: without this the lane holds the lines of every dropped frame, and each frame
    # that is kept waits behind all of them.
    q: LatestFrameQueue[str] = LatestFrameQueue(capacity=2)
    for f in range(4):
        for j in range(3):
            q.put_line(f"l{f}.{j}", (0, f))
        q.put(f"f{f}", (0, f))
    q.put_line("l4.0", (0, 4))
    assert q.n_dropped == 2 and q.n_lines_discarded == 6  # frames 0 and 1 and their three lines each
    got = []
    while (item := q.get(timeout_s=0.01)) is not None:
        got.append(item[0].line if isinstance(item[0], LineWork) else item[0])
    # Two frames waiting: the worker is a frame behind, so frame 2's lines are shed (it is reconstructed
    # whole); with one waiting, frame 3's are gridded before it.
    assert got == ["f2", "l3.0", "l3.1", "l3.2", "f3", "l4.0"]
    assert q.n_lines_shed == 3
    assert q.n_lines_dropped == 0  # discarded with a frame or shed is not a line lost to a full lane


class BlobFactory(PipelineFactory):
    """The real factory and Pipeline, with the tests' blob templates given (no template simulation)."""

    def __init__(self, chain, cache_dir, templates):
        super().__init__(chain, cache_dir)
        self.templates = templates

    def configure(self, header):
        pipeline = Pipeline(self.chain, templates=self.templates, cache_dir=self.cache_dir)
        pipeline.configure(header)
        return pipeline, 0.0


def _positions(t):
    return np.array([[-10.3, 5.6], [12.2, -8.7]]) + 20.0 * t  # px, moving: the motion hint changes


def test_a_streaming_session_grids_lines_on_its_worker_and_poses_as_the_offline_path(tmp_path):
    n_frames = 10
    data = read_chain_data(Path(__file__).resolve().parents[1] / "configs" / "spheres.toml")
    data["n_devices"] = 2
    del data["template"]
    chain = parse_chain(data, "spheres-blobs.toml")
    header = small_header("m-inc")
    template = BlobTemplate(header)
    frames = [f for f, _ in synthetic_frames(header, template, _positions, n_frames)]
    lines = [ln for f in frames for ln in frame_lines(f, first_tr=f.frame * header.profiles_per_frame)]
    per_frame = header.profiles_per_frame * header.n_echoes
    collected: list = []
    mgr = SessionManager(
        BlobFactory(chain, tmp_path / "cache", template),
        lambda session: collected.append,
        EventLog(min_interval_s=0.0),
        SessionSettings(max_queued_frames=64),
    )
    session = mgr.on_header("s0", header)
    assert wait_for(lambda: (mgr.poll(), session.state == State.STREAMING)[1], 60)
    for f in range(n_frames):
        for i, line in enumerate(lines[f * per_frame : (f + 1) * per_frame]):
            mgr.on_line("s0", line, 10**9 * f + i)
        # a frame at a time, as a scanner sends them: its tracker update comes before the next frame's lines
        assert wait_for(lambda f=f: (mgr.poll(), session.worker.n_processed == f + 1)[1], 60)
    assert session.worker.n_lines_done == len(lines) and session.worker.n_lines_failed == 0
    mgr.close()  # joins the worker: every frame's sink has run
    assert session.counters["frames_incremental"] == n_frames and not session.counters["frames_whole_frame"]
    served = [p.result for p in collected]
    assert [r.frame for r in served] == list(range(n_frames))
    assert [r.recon_path for r in served] == [INCREMENTAL] * n_frames
    # the same lines offline, every frame reconstructed whole (the reference)
    pipe = Pipeline(chain, templates=template)
    reference = [r for _, r in replay_lines(pipe, header, lines, incremental=False)]
    for ref, got in zip(reference, served, strict=True):
        np.testing.assert_allclose(
            got.outputs["pc_images"], ref.outputs["pc_images"], atol=2e-5 * ref.outputs["pc_images"].max()
        )
        pa = np.array([p.position_mm for p in ref.poses])
        pb = np.array([p.position_mm for p in got.poses])
        # 5 µm: the two gridding paths round differently in float32, and FFTW's plan choice and another CPU's
        # kernels change that rounding from run to run; the ML fit's two fixed steps and the tracker carry a part
        # of it through. Measured up to 0.44 µm on the CI machine and 1.06 µm here; 6x below the stationary
        # accuracy (0.03 mm), and far below what a wrong or lost line moves.
        np.testing.assert_allclose(pb, pa, atol=5e-3)
