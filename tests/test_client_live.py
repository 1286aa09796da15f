"""The live clients against a real smart-server process tracking a simulated scenario over Zenoh.

``smart-client stream`` plays an MRD file of the small ``spheres-linear`` scenario, ``watch --jsonl`` and
``record`` run beside it as their own processes; the poses must match the ground truth within the
pipeline's accuracy. The soak command runs briefly with its own spawned server.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from server_helpers import REPO, ServerProcess, client_args, stream_mrd, wait_for

from smarttrack.pipelines.evaluation import evaluate_tracks
from smarttrack.protocol.mrd import write_mrd

pytestmark = pytest.mark.zenoh

N_FRAMES = 32  # four fully sampled windows of the small protocol (acceleration 8)
CONFIG = REPO / "configs" / "spheres.toml"


def _client(*argv: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "smarttrack.client.main", *argv],
        cwd=REPO,
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


@pytest.fixture(scope="module")
def cache(tmp_path_factory, small_templates):
    """One cache directory for this module's servers, starting with the session's small-protocol templates."""
    cache = tmp_path_factory.mktemp("cache") / "cache"
    shutil.copytree(small_templates("spheres"), cache)
    return cache


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory, small_stream):
    d = tmp_path_factory.mktemp("scenario")
    source = small_stream("spheres-linear", N_FRAMES, 3)  # the session's stream (tests/conftest.py)
    path = d / "spheres-linear-small.h5"
    write_mrd(path, source.header, (ln for _, ln in source.lines), truth_json=source.truth.to_jsonl())
    return path, source


def test_client_stream_watch_record_track_the_spheres_within_pipeline_accuracy(scenario_file, cache, tmp_path):
    path, source = scenario_file
    # Frames queue up rather than drop here (a loaded test machine): this test is about correct poses.
    server = ServerProcess(
        CONFIG, "--scanner", "live", "--max-queued-frames", "64", log_path=tmp_path / "server.log", cache_dir=cache
    )
    try:
        server.wait_ready()
        zenoh = client_args(server.port)
        watch = _client(
            "watch", "--scanner", "live", "--jsonl", str(tmp_path / "watch.jsonl"), *zenoh, log=tmp_path / "watch.log"
        )
        record = _client(
            "record", "--scanner", "live", "--out", str(tmp_path / "rec"), *zenoh, log=tmp_path / "record.log"
        )
        for name in ("watch", "record"):  # both subscribed before the first frame
            assert wait_for(lambda n=name: "(Ctrl-C to stop)" in (tmp_path / f"{n}.log").read_text(), 30), name
        stream = stream_mrd(path, "live", zenoh)
        assert stream.returncode == 0, stream.stdout + stream.stderr + server.log_text()
        assert f"streamed {len(source.lines)} lines" in stream.stdout
        wait_for(lambda: (tmp_path / "watch.jsonl").read_text().count('"type": "poses"') >= N_FRAMES, 20)
        for p in (watch, record):
            p.send_signal(signal.SIGINT)
        assert watch.wait(30) == 0, (tmp_path / "watch.log").read_text()
        assert record.wait(60) == 0, (tmp_path / "record.log").read_text()
    finally:
        for p in ("watch", "record"):
            proc = locals().get(p)
            if proc is not None and proc.poll() is None:
                proc.kill()
        assert server.terminate() == 0
    records = [json.loads(line) for line in open(tmp_path / "watch.jsonl")]
    poses = [r for r in records if r["type"] == "poses"]
    metrics = [r for r in records if r["type"] == "metrics"]
    assert [p["frame"] for p in poses] == list(range(N_FRAMES))
    assert all(m["lines_missing"] == 0 for m in metrics) and len(metrics) == N_FRAMES
    tracked = [p for p in poses if len(p["devices"]) == source.n_devices]
    assert len(tracked) >= N_FRAMES - source.header.acceleration  # initialized within one window
    truth = np.stack([source.truth_positions(0, p["frame"]) for p in tracked])
    plane = source.header.planes[0]
    est = np.stack([[d["plane_mm"] for d in p["devices"]] for p in tracked])
    states = np.asarray([[d["state"] for d in p["devices"]] for p in tracked])
    ev = evaluate_tracks(plane.to_plane_mm(truth), est, states, np.asarray([p["acquisition_time_s"] for p in tracked]))
    assert ev.mean_mm < 1.0 and ev.max_mm < 3.0 and ev.identity_swaps == 0, ev.text()
    rec = tmp_path / "rec"
    assert (rec / "poses.jsonl").exists() and (rec / "images.npz").exists()
    images = np.load(rec / "images.npz")
    assert images["data"].shape[1:] == (source.header.matrix[1], source.header.matrix[0])
    videos = list(rec.glob("tracking.*"))
    assert len(videos) == 1 and videos[0].stat().st_size > 10_000
    assert ("GIF" in (rec.parent / "record.log").read_text()) == (videos[0].suffix == ".gif")


def test_client_soak_reports_latency_losses_memory_and_accuracy(cache, small_stream, streams_dir, tmp_path):
    small_stream("spheres-linear", 24, 0)  # the session's stream, kept in the streams folder the command reads
    out = tmp_path / "soak"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "smarttrack.client.main",
            "soak",
            "--scenario",
            "spheres-linear",
            "--small",
            "--frames",
            "24",
            "--seed",
            "0",
            "--duration-s",
            "6",
            "--rate",
            "1",
            "--out",
            str(out),
            "--streams-dir",
            str(streams_dir),
            "--cache-dir",
            str(cache),
            "--warmup-s",
            "2",
            "--spawn-server",
            "--config",
            str(CONFIG),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["lines"]["lost"] == 0
    assert report["stream"]["lines_sent"] == report["lines"]["received_by_server"] > 0
    lat = report["latency_end_to_end_ms"]
    assert lat["n"] == report["frames"]["poses_received"] > 0 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert report["server_rss"]["rss_end_kb"] > 10_000
    assert report["accuracy"]["mean_mm"] < 1.5
    for name in ("report.txt", "latency_histogram.png", "server_rss.png", "position_error.png", "server.log"):
        assert (out / name).stat().st_size > 0, name
    assert "p99" in (out / "report.txt").read_text()
