"""``smart-client igtl`` against the reference C++ OpenIGTLink library (Debian's libopenigtlink-dev 1.11).

tests/interop/ builds two clients with cmake: our ``igtl_receiver`` (one line per message with the library's CRC
verdict) and the library's example ``ReceiveClient``. A live smart-server tracks the simulator's spheres, the
bridge runs as its own process, and both clients must receive CRC-valid TRANSFORMs whose translations are the
truth in RAS, IMAGEs of the right dimensions and spacing, and a STATUS for a forced ``track_lost``.

Skipped only when the library is not installed and this is not ``make interop`` (SMARTTRACK_INTEROP=1), which
installs it first: there a missing library is a failure. ``.ci/run`` runs ``make interop`` after ``make test``, so CI
cannot pass without proving interoperability (under ``make test`` on a fresh CI machine it skips, saying so).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from server_helpers import REPO, ServerProcess, client_args, free_port, stream_mrd, wait_for

from smarttrack.client.igtl import lps_to_ras
from smarttrack.client.outputs import OutputCollector
from smarttrack.client.streamer import scenario_source
from smarttrack.protocol import keys
from smarttrack.protocol.codec import encode
from smarttrack.protocol.messages import Event
from smarttrack.protocol.mrd import write_mrd
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

pytestmark = pytest.mark.zenoh

N_FRAMES = 32
CONFIG = REPO / "configs" / "spheres.toml"
SCANNER = "interop"
INTEROP_DIR = REPO / "tests" / "interop"
# Where libopenigtlink-dev puts it (another path for another install of the library).
LIBRARY_CONFIG = Path(os.environ.get("SMARTTRACK_OPENIGTLINK_CONFIG", "/usr/lib/openigtlink/OpenIGTLinkConfig.cmake"))


def _required() -> bool:
    return os.environ.get("SMARTTRACK_INTEROP") == "1"


@pytest.fixture(scope="module")
def interop_clients(tmp_path_factory) -> dict[str, Path]:
    missing = [
        what
        for what, ok in [
            ("libopenigtlink-dev", LIBRARY_CONFIG.exists()),
            ("cmake", shutil.which("cmake")),
            ("g++", shutil.which("g++")),
        ]
        if not ok
    ]
    if missing:
        reason = (
            f"{', '.join(missing)} not installed: `make interop` installs them (apt-get install -y "
            "libopenigtlink-dev openigtlink-examples cmake g++) and runs this test"
        )
        if _required():
            pytest.fail(reason)
        if os.environ.get("CI", "").lower() == "true":
            reason += " (.ci/run runs `make interop` next, where a missing library fails)"
        pytest.skip(reason)
    build = Path(os.environ.get("SMARTTRACK_INTEROP_BUILD") or tmp_path_factory.mktemp("interop-build"))
    for cmd in (
        ["cmake", "-S", str(INTEROP_DIR), "-B", str(build), "-DCMAKE_BUILD_TYPE=Release"],
        ["cmake", "--build", str(build), "-j2"],
    ):
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
    clients = {"receiver": build / "igtl_receiver", "example": build / "ReceiveClient"}
    assert clients["receiver"].exists(), "igtl_receiver was not built"
    if not clients["example"].exists():
        assert not _required(), "openigtlink-examples is missing: its ReceiveClient was not built"
        del clients["example"]
    return clients


def _proc(cmd: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        cmd, cwd=REPO, stdout=log.open("w"), stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1")
    )


def _stop(proc: subprocess.Popen, timeout_s: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _fields(line: str, key: str) -> list[float]:
    """The numbers after ``key=`` up to the next ``word=``."""
    part = re.search(rf"{key}=([^=]*?)(?: \w+=|$)", line).group(1)
    return [float(x) for x in part.split()]


@pytest.mark.slow  # a live server, a stream and its clients: 30-60 s
def test_reference_library_receives_crc_valid_transforms_images_and_status(interop_clients, tmp_path):
    source = scenario_source("spheres-linear", n_frames=N_FRAMES, seed=3, small=True)
    mrd = tmp_path / "spheres-linear-small.h5"
    write_mrd(mrd, source.header, (ln for _, ln in source.lines), truth_json=source.truth.to_jsonl())
    config = tmp_path / "spheres-pc.toml"
    config.write_text(f'base = "{CONFIG}"\nname = "spheres-pc"\n[stage.echo_product]\npublish = true\n')
    server = ServerProcess(
        config,
        "--scanner",
        SCANNER,
        "--max-queued-frames",
        "64",
        log_path=tmp_path / "server.log",
        cache_dir=tmp_path / "cache",
    )
    procs: dict[str, subprocess.Popen] = {}
    try:
        server.wait_ready()
        port = free_port()
        procs["igtl"] = _proc(
            [
                sys.executable,
                "-m",
                "smarttrack.client.main",
                "igtl",
                "--port",
                str(port),
                "--scanner",
                SCANNER,
                "--image-rate-hz",
                "5",
                *client_args(server.port),
            ],
            tmp_path / "igtl.log",
        )
        assert wait_for(lambda: "serving OpenIGTLink" in (tmp_path / "igtl.log").read_text(), 30), (
            tmp_path / "igtl.log"
        ).read_text()
        procs["receiver"] = _proc(
            [str(interop_clients["receiver"]), "127.0.0.1", str(port), "1000000"], tmp_path / "receiver.log"
        )
        if "example" in interop_clients:
            procs["example"] = _proc(
                [str(interop_clients["example"]), "127.0.0.1", str(port)], tmp_path / "example.log"
            )
        assert wait_for(lambda: "CONNECTED" in (tmp_path / "receiver.log").read_text(), 10)
        time.sleep(0.5)  # the example client prints nothing when it connects
        p = argparse.ArgumentParser()
        add_zenoh_arguments(p, "client")
        with open_session(p.parse_args(client_args(server.port))) as session:
            collector = OutputCollector(session, scanner=SCANNER, topics=("poses",))
            stream = stream_mrd(mrd, SCANNER, client_args(server.port))
            assert stream.returncode == 0, stream.stdout + stream.stderr + server.log_text()
            assert wait_for(lambda: collector.counts["poses"] >= N_FRAMES, 30)
            session.put(
                keys.ScannerKeys(scanner=SCANNER).events,
                encode(
                    Event(
                        "warning",
                        "track_lost",
                        "device 2 was not seen for 0.6 s",
                        time.time_ns(),
                        {"device": 2, "frame": 31, "plane": 0},
                    )
                ),
                encoding=keys.ENCODING,
            )
            assert wait_for(lambda: "STATUS SmartTrack" in (tmp_path / "receiver.log").read_text(), 10), (
                tmp_path / "receiver.log"
            ).read_text()[-2000:]
            poses = {r.message.frame: r.message for r in collector.take()}
            collector.close()
        assert _stop(procs.pop("igtl")) == 0, (tmp_path / "igtl.log").read_text()
        for name in list(procs):  # the clients end when the bridge closes their connection
            assert procs[name].wait(20) == 0, (tmp_path / f"{name}.log").read_text()[-2000:]
            procs.pop(name)
    finally:
        for proc in procs.values():
            proc.kill()
            proc.wait()
        assert server.terminate() == 0

    lines = (tmp_path / "receiver.log").read_text().splitlines()
    transforms = [ln for ln in lines if ln.startswith("TRANSFORM ")]
    images = [ln for ln in lines if ln.startswith("IMAGE ")]
    statuses = [ln for ln in lines if ln.startswith("STATUS ")]
    assert len(transforms) == sum(d.state != "lost" for pose in poses.values() for d in pose.devices) > 0
    assert all(" crc=1 " in ln for ln in transforms + images + statuses), [ln for ln in lines if " crc=0 " in ln]

    slice_ras = lps_to_ras(source.header.planes[0].slice_dir)
    errors = []
    for ln in transforms:
        dev = int(re.match(r"TRANSFORM Device(\d+)ToRAS ", ln).group(1))
        t_ras = np.asarray(_fields(ln, "t"))
        assert np.allclose(_fields(ln, "r"), [1, 0, 0, 0, 1, 0, 0, 0, 1])
        frames = [
            f
            for f, pose in poses.items()
            for d in pose.devices
            if d.id == dev and np.allclose(lps_to_ras(d.position_mm), t_ras, atol=1e-3)
        ]
        assert frames, f"{ln}: no pose the server published"
        diff = lps_to_ras(source.truth_positions(0, frames[0])) - t_ras
        d = diff[np.argmin(np.linalg.norm(diff, axis=1))]
        errors.append(np.linalg.norm(d - (d @ slice_ras) * slice_ras))  # in-plane: one plane measures that
        assert abs(_fields(ln, "ts")[0] - time.time()) < 600  # Unix time, not the scanner's seconds
    assert max(errors) < 0.5, max(errors)

    nx, ny = source.header.matrix
    du, dv = source.header.pixel_mm
    assert images and all(ln.startswith("IMAGE Anatomical ") for ln in images)
    for ln in images:
        assert _fields(ln, "dims") == [nx, ny, 1] and np.allclose(_fields(ln, "spacing"), [du, dv, 1.0], atol=1e-5)
        assert _fields(ln, "scalar") == [10]  # float32
    assert any("code=4" in ln and "error=track_lost" in ln and "device 2 was not seen" in ln for ln in statuses)

    if "example" in interop_clients:  # the library's own example printed what it unpacked with a valid CRC
        text = (tmp_path / "example.log").read_text()
        assert text.count("Receiving TRANSFORM data type.") == len(transforms)
        assert text.count("Receiving IMAGE data type.") == len(images) > 0
        assert text.count(f"Dimensions            : ({nx}, {ny}, 1)") == len(images)
        assert text.count("Receiving STATUS data type.") == len(statuses)
        assert text.count("========== STATUS ==========") == len(statuses)
