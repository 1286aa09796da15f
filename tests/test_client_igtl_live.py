"""The OpenIGTLink bridge on a live stream: smart-server tracks the simulator's spheres, ``smart-client stream``
plays them, the bridge serves them and pyigtl's client reads TRANSFORMs and IMAGEs that must match the truth."""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import pyigtl
import pytest
from server_helpers import REPO, ServerProcess, client_args, stream_mrd, wait_for

from smarttrack.client.igtl import IgtlBridge, lps_to_ras
from smarttrack.client.outputs import OutputCollector
from smarttrack.protocol.mrd import write_mrd
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

pytestmark = pytest.mark.zenoh

N_FRAMES = 32
CONFIG = REPO / "configs" / "spheres.toml"
SCANNER = "igtl"


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory, small_stream):
    d = tmp_path_factory.mktemp("scenario")
    source = small_stream("spheres-linear", N_FRAMES, 3)  # the session's stream (tests/conftest.py)
    path = d / "spheres-linear-small.h5"
    write_mrd(path, source.header, (ln for _, ln in source.lines), truth_json=source.truth.to_jsonl())
    return path, source


class _Poller:
    """Every message pyigtl's client receives, in order (it keeps only the latest per name: poll it often)."""

    def __init__(self, client: pyigtl.OpenIGTLinkClient):
        self.client, self.messages, self._stop = client, [], threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.messages.extend(self.client.get_latest_messages())
            time.sleep(0.001)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.client.stop()


@pytest.mark.slow  # a live server, a stream and its clients: 30-60 s
def test_transforms_match_the_truth_in_ras_and_land_on_the_bright_spots(scenario_file, warm_cache, tmp_path):
    path, source = scenario_file
    config = tmp_path / "spheres-pc.toml"  # the shipped chain, publishing its phase-correlation product too
    config.write_text(f'base = "{CONFIG}"\nname = "spheres-pc"\n[stage.echo_product]\npublish = true\n')
    server = ServerProcess(
        config,
        "--scanner",
        SCANNER,
        "--max-queued-frames",
        "64",
        log_path=tmp_path / "server.log",
        cache_dir=warm_cache,
    )
    try:
        server.wait_ready()
        p = argparse.ArgumentParser()
        add_zenoh_arguments(p, "client")
        with open_session(p.parse_args(client_args(server.port))) as session:
            collector = OutputCollector(session, scanner=SCANNER, topics=("poses", "images"))
            with IgtlBridge(session, scanner=SCANNER, port=0, image_rate_hz=1000.0, send_pc=True) as bridge:
                poller = _Poller(pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=bridge.port))
                try:
                    assert wait_for(lambda: bridge.n_clients == 1, 10)
                    stream = stream_mrd(path, SCANNER, client_args(server.port))
                    assert stream.returncode == 0, stream.stdout + stream.stderr + server.log_text()
                    assert wait_for(lambda: bridge.counters.frames >= N_FRAMES, 30), bridge.counters
                    time.sleep(0.5)  # the last messages on their way to the client
                finally:
                    poller.stop()
                counters = bridge.counters.as_dict()
            received = collector.take()
            collector.close()
    finally:
        assert server.terminate() == 0
    poses = {r.message.frame: r.message for r in received if r.topic == "poses"}
    pc_images = [r.message for r in received if r.topic == "images" and r.message.kind == "pc"]
    assert len(poses) == N_FRAMES and counters["frames"] == N_FRAMES and counters["transforms"] > 0

    # Every TRANSFORM is a Zenoh pose in RAS (float32 exact), matched to its frame by value.
    transforms = [m for m in poller.messages if isinstance(m, pyigtl.TransformMessage)]
    assert len(transforms) >= counters["transforms"] // 2, (len(transforms), counters)
    # One plane measures only in-plane positions: the through-plane coordinate is the plane's (the spheres sit
    # up to 0.8 mm off it), so the in-plane part of the RAS error is held to 0.5 mm, the 3D error reported.
    slice_ras = lps_to_ras(source.header.planes[0].slice_dir)
    in_plane, full, by_frame = [], [], {}
    for m in transforms:
        dev = int(m.device_name[len("Device") : -len("ToRAS")])
        t_ras = m.matrix[:3, 3]
        assert np.array_equal(m.matrix[:3, :3], np.eye(3))
        frames = [
            f
            for f, pose in poses.items()
            for d in pose.devices
            if d.id == dev and np.allclose(lps_to_ras(d.position_mm), t_ras, atol=1e-3)
        ]
        assert frames, f"{m.device_name} at {t_ras} is no pose the server published"
        f = frames[0]
        by_frame.setdefault(f, {})[dev] = t_ras
        diff = lps_to_ras(source.truth_positions(0, f)) - t_ras
        nearest = np.argmin(np.linalg.norm(diff, axis=1))  # the nearest sphere: ids are the tracker's
        full.append(np.linalg.norm(diff[nearest]))
        in_plane.append(np.linalg.norm(diff[nearest] - (diff[nearest] @ slice_ras) * slice_ras))
    in_plane, full = np.asarray(in_plane), np.asarray(full)
    print(
        f"TRANSFORM vs truth in RAS over {len(full)} transforms: in-plane median {np.median(in_plane):.3f} mm, "
        f"max {in_plane.max():.3f} mm; 3D median {np.median(full):.3f} mm, max {full.max():.3f} mm"
    )
    assert in_plane.max() < 0.5

    # The PC image's bright spots are where the TRANSFORMs of the same frame are.
    images = [m for m in poller.messages if isinstance(m, pyigtl.ImageMessage) and m.device_name == "PC"]
    checked = 0
    for m in images:
        same = [im for im in pc_images if im.data.shape == m.image.shape[1:] and np.array_equal(im.data, m.image[0])]
        assert same, "an IMAGE that the server did not publish"
        frame = same[0].frame
        if frame not in by_frame or len(by_frame[frame]) < source.n_devices:
            continue
        inv = np.linalg.inv(m.ijk_to_world_matrix)
        img = np.abs(m.image[0])
        for t_ras in by_frame[frame].values():
            i, j = (inv @ [*t_ras, 1.0])[:2]
            col, row = int(round(i)), int(round(j))
            win = img[row - 3 : row + 4, col - 3 : col + 4]
            peak_row, peak_col = np.unravel_index(np.argmax(win), win.shape)
            assert abs(peak_row - 3) <= 1 and abs(peak_col - 3) <= 1, (frame, t_ras, (row, col))
        checked += 1
    assert checked >= 5, f"only {checked} PC images with every device's TRANSFORM of their frame"
