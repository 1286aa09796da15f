"""Cold and prepared starts of a real smart-server process on loopback, tracking a simulated scenario.

The server meets the small ``spheres-linear`` protocol with an empty cache: it simulates the template
(seconds) while the header and then the lines arrive at once, in real time, as a scanner sends them. No
frame may be lost to the cold start, and the tracker must not swap identities. A second server, started
with ``--prepare`` on the cache the first one filled, must pose the first frame at once.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading

import pytest
from server_helpers import REPO, ServerProcess, client_args, free_port

from smarttrack.client.live import run_live, track_accuracy
from smarttrack.client.streamer import scenario_source
from smarttrack.protocol.codec import header_to_dict
from smarttrack.protocol.keys import ScannerKeys
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

pytestmark = pytest.mark.zenoh

CONFIG = REPO / "configs" / "spheres.toml"
N_FRAMES = 64  # 4.3 s of scan; the cold template takes about 3-5 s, so both backlog and live frames occur


@pytest.fixture(scope="module")
def source():
    return scenario_source("spheres-linear", n_frames=N_FRAMES, seed=5, small=True)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def _live(server: ServerProcess, source, scanner: str):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    with open_session(p.parse_args(client_args(server.port))) as session:
        return run_live(
            session,
            ScannerKeys("smart", scanner),
            source,
            1.0,
            None,
            threading.Event(),
            loop=False,
            wait_configured=False,
        )


def _codes(result):
    return [r.message.code for r in result.events]


def _session(result, uid):
    return [s for s in result.status_after.sessions if s.get("measurement_uid") == uid][-1]


def test_server_cold_start_poses_every_frame_in_order_without_a_swap(source, cache, tmp_path):
    server = ServerProcess(CONFIG, "--scanner", "cold", log_path=tmp_path / "server.log", cache_dir=cache)
    try:
        server.wait_ready()
        result = _live(server, source, "cold")
    finally:
        assert server.terminate() == 0, server.log_text()
    log = server.log_text()
    frames = [r.message.frame for r in result.poses]
    assert frames == list(range(N_FRAMES)), log  # none lost to the cold start, none dropped
    codes = _codes(result)
    assert codes.index("session_started") < codes.index("session_configuring") < codes.index("session_catching_up")
    assert "frame_dropped" not in codes and "configure_buffer_full" not in codes
    configuring = next(r.message for r in result.events if r.message.code == "session_configuring")
    assert configuring.context["templates"] == "miss" and configuring.context["estimate_s"] > 1.0
    catching_up = next(r.message for r in result.events if r.message.code == "session_catching_up")
    assert catching_up.context["frames"] >= 10  # seconds of frames arrived while the template was simulated
    acc = track_accuracy(result, first_pass=True)
    assert acc is not None
    ev = acc[0]
    assert ev["identity_swaps"] == 0 and ev["mean_mm"] < 0.6, ev
    status = result.status_after
    assert status.config["cache_dir"] == str(cache)
    assert status.counters["cache_misses"] == 1 and status.counters["backlog_lines"] == 0
    s = _session(result, source.header.measurement_uid)
    assert s["configure_s"] > 1.0 and s["templates"] == "miss" and s["catch_up_frames"] >= 10
    assert s["frames_dropped"] == 0 and s["frames_dropped_catching_up"] == 0
    assert list((cache / "templates").glob("sphere-*.npz")) and (cache / "configure-times.json").exists()


def test_server_prepared_at_start_poses_the_first_frame_at_once(source, cache, tmp_path):
    header_file = tmp_path / "protocol.json"
    header_file.write_text(json.dumps(header_to_dict(source.header)))
    server = ServerProcess(
        CONFIG, "--scanner", "warm", "--prepare", str(header_file), log_path=tmp_path / "server.log", cache_dir=cache
    )
    try:
        server.wait_ready(60)
        result = _live(server, source, "warm")
    finally:
        assert server.terminate() == 0, server.log_text()
    log = server.log_text()
    assert "prepared " in log and "(templates: hit)" in log  # the first server's template, from the cache
    assert [r.message.frame for r in result.poses] == list(range(N_FRAMES))
    configuring = next(r.message for r in result.events if r.message.code == "session_configuring")
    assert configuring.context["templates"] == "hit" and configuring.context["fftw_planned"] is True
    s = _session(result, source.header.measurement_uid)
    assert s["configure_s"] < 1.5, log  # 0.06 s here when nothing else runs
    assert result.status_after.config["prepared"] == [str(header_file)]
    assert result.status_after.counters["cache_hits"] >= 2  # the prepare (twice) and the session


def test_server_prepare_of_an_unusable_file_exits_2_naming_it(tmp_path):
    bad = tmp_path / "protocol.json"
    bad.write_text('{"matrix": [64, 64]}')
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "smarttrack.server.main",
            "--config",
            str(CONFIG),
            "--cache-dir",
            str(tmp_path / "cache"),
            "--prepare",
            str(bad),
            "-l",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "protocol.json" in r.stderr, r.stderr
