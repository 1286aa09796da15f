"""The OpenIGTLink bridge: its coordinate conversions, messages and plane requests, then live over real Zenoh
sessions and real TCP sockets with pyigtl's own client (hand-built streams here; a server tracking the
simulator in tests/test_client_igtl_live.py)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import socket
import struct
import time

import numpy as np
import pyigtl
import pytest
import zenoh
from protocol_factories import OBLIQUE, make_image
from server_helpers import client_args, free_port, wait_for

from smarttrack.client.igtl import (
    EVENTS_DEVICE,
    GarbageError,
    IgtlBridge,
    ScannerClock,
    StatusCode,
    StatusMessage,
    device_name,
    device_transform,
    event_status,
    image_ijk_to_ras,
    image_message,
    lps_to_ras,
    plane_request_from_transform,
    pose_messages,
    read_message,
)
from smarttrack.protocol import keys
from smarttrack.protocol.codec import decode, encode
from smarttrack.protocol.messages import (
    CORONAL,
    DevicePose,
    Event,
    FrameMetrics,
    Latency,
    PlaneRequest,
    PoseFrame,
)
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

T0_NS = 1_765_000_000_000_000_000


@pytest.fixture
def rng():
    return np.random.default_rng(11)


def _pose(
    frame: int,
    devices: list[tuple[int, tuple, str]],
    uid: str = "m1",
    t_s: float | None = None,
    received_ns: int | None = None,
) -> PoseFrame:
    t_s = 0.1 * frame + 0.05 if t_s is None else t_s
    received_ns = T0_NS + int((t_s + 0.05) * 1e9) if received_ns is None else received_ns
    return PoseFrame(
        uid,
        frame,
        0,
        t_s,
        tuple(DevicePose(i, p, (p[0], p[2]), (0.0, 0.0, 0.0), 1.0, s) for i, p, s in devices),
        Latency(received_ns, received_ns + 1_000_000, 1.0),
    )


# ------------------------------------------------------------------------------------------ functional core
def test_lps_to_ras_flips_x_and_y_and_is_its_own_inverse():
    p = np.array([[10.0, -20.0, 30.0], [-1.5, 2.5, -3.5]])
    assert np.array_equal(lps_to_ras(p), [[-10.0, 20.0, 30.0], [1.5, -2.5, -3.5]])
    assert np.array_equal(lps_to_ras(lps_to_ras(p)), p)


def test_device_transform_translation_in_ras_rotation_identity_or_conjugated():
    m = device_transform((12.0, -7.0, 40.0))
    assert np.array_equal(m[:3, 3], [-12.0, 7.0, 40.0]) and np.array_equal(m[:3, :3], np.eye(3))
    c, s = np.cos(0.3), np.sin(0.3)
    r_lps = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # about z: same angle in RAS
    assert np.allclose(device_transform((0, 0, 0), r_lps)[:3, :3], r_lps)
    r_lps = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about x (L): about R the other way
    r = device_transform((0, 0, 0), r_lps)[:3, :3]
    assert np.allclose(r, [[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])
    # A device axis along +y (posterior) points along -A in RAS
    assert np.allclose(r @ lps_to_ras(r_lps.T @ [0.0, 1.0, 0.0]), [0.0, -1.0, 0.0])


def test_image_ijk_to_ras_puts_each_pixel_where_the_plane_geometry_says(rng):
    image = make_image(rng)  # 24 x 32 on an oblique, off-centre plane
    ny, nx = image.data.shape
    du, dv = image.pixel_spacing_mm
    m = image_ijk_to_ras(image, k_spacing_mm=3.0)
    for row, col in [(0, 0), (ny // 2, nx // 2), (5, 29), (23, 1)]:
        plane_mm = np.array([(col - nx // 2) * du, (row - ny // 2) * dv])  # the tracker's pixel convention
        expected_ras = lps_to_ras(OBLIQUE.to_scanner_mm(plane_mm))
        assert np.allclose((m @ [col, row, 0, 1])[:3], expected_ras)
    assert np.allclose(np.linalg.norm(m[:3, :3], axis=0), [du, dv, 3.0])
    assert np.allclose(m[:3, 2] / 3.0, lps_to_ras(OBLIQUE.slice_dir))


def test_image_message_round_trips_through_pyigtl_with_its_matrix(rng):
    image = make_image(rng, "anatomical")
    packed = image_message(image, 1234.5).pack()
    fields = pyigtl.MessageBase.parse_header(packed[:58])
    back = pyigtl.MessageBase.create_message(fields["message_type"])
    back.unpack(fields, packed[58:])
    assert back.device_name == "Anatomical" and back.world_coordinate_system == "ras"
    assert back.image.shape == (1, 24, 32) and np.array_equal(back.image[0], image.data)
    assert np.allclose(back.ijk_to_world_matrix, image_ijk_to_ras(image), atol=1e-3)
    plane1 = dataclasses.replace(image, plane=1, kind="pc")
    assert image_message(plane1, 0.0).device_name == "PC1"


def test_pose_messages_stop_a_lost_device_and_say_so_once():
    lost: set[int] = set()
    tracked = [(0, (1.0, 2.0, 3.0), "tracking"), (1, (4.0, 5.0, 6.0), "coasting")]
    msgs = pose_messages(_pose(0, tracked), 10.0, lost)
    assert [(type(m).__name__, m.device_name) for m in msgs] == [
        ("TransformMessage", "Device0ToRAS"),
        ("TransformMessage", "Device1ToRAS"),
    ]
    assert np.allclose(msgs[1].matrix[:3, 3], [-4.0, -5.0, 6.0]) and msgs[1].timestamp == 10.0
    one_lost = [tracked[0], (1, (4.0, 5.0, 6.0), "lost")]
    msgs = pose_messages(_pose(1, one_lost), 10.1, lost)
    assert [type(m).__name__ for m in msgs] == ["TransformMessage", "StatusMessage"]
    assert msgs[1].device_name == "Device1ToRAS" and msgs[1].code == StatusCode.NOT_FOUND
    assert [type(m).__name__ for m in pose_messages(_pose(2, one_lost), 10.2, lost)] == ["TransformMessage"]
    msgs = pose_messages(_pose(3, [tracked[0], (1, (4.0, 5.0, 6.0), "reacquired")]), 10.3, lost)
    assert [(type(m).__name__, m.device_name) for m in msgs][1:] == [
        ("StatusMessage", "Device1ToRAS"),
        ("TransformMessage", "Device1ToRAS"),
    ]
    assert msgs[1].code == StatusCode.OK and not lost


def test_event_status_for_warnings_and_errors_only():
    info = Event("info", "session_started", "a header", T0_NS)
    assert event_status(info, 1.0) is None
    ev = Event("warning", "track_lost", "device 2 not seen for 0.5 s", T0_NS, {"device": 2, "frame": 40})
    st = event_status(ev, 1.0)
    assert (st.device_name, st.code, st.subcode, st.error_name) == (
        EVENTS_DEVICE,
        StatusCode.NOT_FOUND,
        1,
        "track_lost",
    )
    assert st.status_string == "warning track_lost: device 2 not seen for 0.5 s (device 2, frame 40)"
    err = event_status(Event("error", "frame_failed_with_a_very_long_code", "boom", T0_NS), 1.0)
    assert (err.code, err.subcode, err.error_name) == (StatusCode.UNKNOWN_ERROR, 2, "frame_failed_with_a_")


def test_status_message_packs_the_v2_status_body_and_unpacks_again():
    packed = StatusMessage(StatusCode.NOT_FOUND, 7, "track_lost", "device 3 lost", 5.25, "Device3ToRAS").pack()
    fields = pyigtl.MessageBase.parse_header(packed[:58])
    assert fields["message_type"] == "STATUS" and fields["body_size"] == 2 + 8 + 20 + len("device 3 lost") + 1
    code, subcode, name = struct.unpack("> H q 20s", packed[58:88])
    assert (code, subcode, name.rstrip(b"\0"), packed[88:]) == (4, 7, b"track_lost", b"device 3 lost\0")
    back = pyigtl.MessageBase.create_message("STATUS")
    back.unpack(fields, packed[58:])
    assert (back.code, back.status_string, back.device_name) == (4, "device 3 lost", "Device3ToRAS")


def test_plane_request_from_a_ras_transform_is_in_scanner_lps():
    m = np.eye(4)
    m[:3, 0] = lps_to_ras(OBLIQUE.read_dir)
    m[:3, 1] = lps_to_ras(OBLIQUE.phase_dir)
    m[:3, 2] = lps_to_ras(OBLIQUE.slice_dir)
    m[:3, 3] = lps_to_ras(OBLIQUE.position_mm)
    req = plane_request_from_transform("PLANE_1", m.astype(np.float32), "igtl test", T0_NS)
    assert req.plane == 1 and req.source == "igtl test" and req.time_ns == T0_NS
    for got, want in zip(dataclasses.astuple(req.geometry), dataclasses.astuple(OBLIQUE), strict=True):
        assert np.allclose(got, want, atol=1e-5)
    assert decode(encode(req), PlaneRequest) == req


@pytest.mark.parametrize(
    "name, change, reason",
    [
        ("PLANE_0", lambda m: m.__setitem__((0, 1), 0.5), "not orthonormal"),
        ("PLANE_0", lambda m: m.__setitem__((2, 2), 2.0), "not orthonormal"),
        ("PLANE_0", lambda m: m.__setitem__((1, 3), np.nan), "finite"),
        ("PLANE_8", lambda m: None, "beyond the 8 planes"),
        ("PLANEX", lambda m: None, "not a plane request"),
    ],
)
def test_plane_request_refuses_what_is_not_a_plane(name, change, reason):
    m = np.eye(4)
    change(m)
    with pytest.raises(ValueError, match=reason):
        plane_request_from_transform(name, m, "igtl test", T0_NS)


def test_scanner_clock_takes_the_least_late_arrival_and_prefers_the_mid_frame():
    clock = ScannerClock()
    offset_s = T0_NS * 1e-9
    # Lines of frame 0 (acquired 0 .. 0.1 s, mid 0.05 s) arrive 2 ms late; its last line at 0.1 s.
    p0 = _pose(0, [], t_s=0.05, received_ns=T0_NS + 102_000_000)
    assert clock.pose_time_s(p0) == pytest.approx(offset_s + 0.05 + 0.052, abs=1e-6)  # half a frame late
    clock.observe_metrics(
        FrameMetrics("m1", 0, 0, 8, 8, 0, 0, T0_NS + 2_000_000, T0_NS + 102_000_000, T0_NS + 110_000_000)
    )
    assert clock.frame_time_s("m1", 0, 0) == pytest.approx(offset_s + 0.052, abs=1e-6)
    p1 = _pose(1, [], t_s=0.15, received_ns=T0_NS + 250_000_000)  # a late frame does not move the estimate
    assert clock.pose_time_s(p1) == pytest.approx(offset_s + 0.152, abs=1e-6)
    assert clock.frame_time_s("m2", 0, 0) is None


def test_read_message_accepts_openigtlink_and_refuses_garbage():
    a, b = socket.socketpair()
    with a, b:
        a.sendall(pyigtl.TransformMessage(np.eye(4), device_name="PLANE_0").pack())
        msg = read_message(b)
        assert isinstance(msg, pyigtl.TransformMessage) and msg.device_name == "PLANE_0"
        a.sendall(pyigtl.StringMessage("hi", device_name="Note").pack())
        assert read_message(b).string == "hi"
        bad_crc = bytearray(pyigtl.TransformMessage(np.eye(4), device_name="X").pack())
        bad_crc[-1] ^= 1
        a.sendall(bytes(bad_crc))
        with pytest.raises(GarbageError, match="CRC"):
            read_message(b)
        a.sendall((b"GET / HTTP/1.1\r\nHost: localhost\r\n\r\n" + b"x" * 58)[:58])
        with pytest.raises(GarbageError, match="header version"):
            read_message(b)
        a.sendall(struct.pack("> H 12s 20s II Q Q", 1, b"IMAGE", b"big", 0, 0, 1 << 40, 0))
        with pytest.raises(GarbageError, match="bytes"):
            read_message(b)
        a.close()
        assert read_message(b) is None


# ------------------------------------------------------------------------------------------ live, hand-built
def _session(port: int) -> zenoh.Session:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    return open_session(p.parse_args(client_args(port)))


@pytest.fixture
def zenoh_hub():
    """A Zenoh router on a free loopback port and a session that plays the server's publishers."""
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as router, _session(port) as server_side:
        yield port, router, server_side


@pytest.fixture
def bridge(zenoh_hub):
    port, _, _ = zenoh_hub
    with _session(port) as s:
        b = IgtlBridge(s, scanner="s1", port=0, image_rate_hz=1000.0, queue_size=16)
        try:
            yield b
        finally:
            b.close()


def _put(session: zenoh.Session, key: str, msg) -> None:
    session.put(key, encode(msg), encoding=keys.ENCODING)


def _client(b: IgtlBridge, n_before: int | None = None) -> pyigtl.OpenIGTLinkClient:
    n = b.n_clients if n_before is None else n_before
    c = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=b.port)
    assert wait_for(lambda: b.n_clients > n, 10), "the client did not connect"
    return c


@pytest.mark.zenoh
def test_bridge_sends_transforms_and_status_for_a_lost_device_and_server_events(zenoh_hub, bridge):
    _, _, server = zenoh_hub
    k = keys.ScannerKeys(scanner="s1")
    c = _client(bridge)
    try:
        _put(server, k.poses, _pose(0, [(0, (1.0, 2.0, 3.0), "tracking"), (1, (4.0, 5.0, 6.0), "tracking")]))
        m0 = c.wait_for_message("Device1ToRAS", timeout=10)
        assert m0 is not None and np.allclose(m0.matrix[:3, 3], [-4.0, -5.0, 6.0])
        assert m0.timestamp == pytest.approx(T0_NS * 1e-9 + 0.05 + 0.05, abs=1e-3)
        _put(server, k.poses, _pose(1, [(0, (1.5, 2.0, 3.0), "tracking"), (1, (4.0, 5.0, 6.0), "lost")]))
        st = c.wait_for_message("Device1ToRAS", timeout=10)
        assert isinstance(st, StatusMessage) and st.code == StatusCode.NOT_FOUND and "lost" in st.status_string
        assert np.allclose(c.wait_for_message("Device0ToRAS", timeout=10).matrix[:3, 3], [-1.5, -2.0, 3.0])
        # A forced track_lost from the server, as the tracker publishes it
        _put(
            server,
            k.events,
            Event(
                "warning",
                "track_lost",
                "device 1 was not seen for 0.6 s",
                time.time_ns(),
                {"device": 1, "frame": 1, "plane": 0},
            ),
        )
        _put(server, k.events, Event("info", "session_started", "not an alarm", time.time_ns()))
        ev = c.wait_for_message(EVENTS_DEVICE, timeout=10)
        assert isinstance(ev, StatusMessage) and ev.code == StatusCode.NOT_FOUND and ev.error_name == "track_lost"
        assert ev.status_string.startswith("warning track_lost: device 1 was not seen")
        assert wait_for(lambda: bridge.counters.statuses == 2, 5), bridge.counters
        assert c.wait_for_message(EVENTS_DEVICE, timeout=0.5) is None  # the info event sent nothing
        assert bridge.counters.transforms == 3
    finally:
        c.stop()


@pytest.mark.zenoh
def test_bridge_sends_rate_limited_images_with_their_matrix(zenoh_hub, bridge, rng):
    _, _, server = zenoh_hub
    k = keys.ScannerKeys(scanner="s1")
    c = _client(bridge)
    try:
        image = dataclasses.replace(make_image(rng, "anatomical"), geometry=CORONAL)
        _put(server, k.images("anatomical"), image)
        _put(server, k.images("pc"), dataclasses.replace(image, kind="pc"))  # not asked for: not sent
        got = c.wait_for_message("Anatomical", timeout=10)
        assert got is not None and np.array_equal(got.image[0], image.data)
        assert np.allclose(got.ijk_to_world_matrix, image_ijk_to_ras(image), atol=1e-4)
        bridge.image_rate_hz = 1e-3  # one image per 1000 s: the next ones are skipped, counted
        for _ in range(3):
            _put(server, k.images("anatomical"), image)
        assert wait_for(lambda: bridge.counters.images_skipped_rate == 3, 10), bridge.counters
        assert bridge.counters.images_sent == 1
    finally:
        c.stop()


@pytest.mark.zenoh
def test_plane_request_from_a_client_arrives_on_zenoh_and_a_bad_one_is_refused(zenoh_hub, bridge):
    _, _, server = zenoh_hub
    received: list[PlaneRequest] = []
    sub = server.declare_subscriber(
        keys.ScannerKeys(scanner="s1").plane_request,
        lambda s: received.append(decode(s.payload.to_bytes(), PlaneRequest)),
    )
    c = _client(bridge)
    try:
        m = np.eye(4)
        m[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]).T  # columns: R, S, P
        m[:3, 3] = [10.0, -20.0, 35.0]
        c.send_message(pyigtl.TransformMessage(m, device_name="PLANE_0"), wait=True)
        assert wait_for(lambda: received, 10), bridge.counters
        req = received[0]
        assert req.plane == 0 and req.source.startswith("igtl 127.0.0.1:") and req.source.endswith("PLANE_0")
        assert np.allclose(req.geometry.position_mm, [-10.0, 20.0, 35.0])
        assert np.allclose(req.geometry.read_dir, [-1.0, 0.0, 0.0])  # R in LPS
        assert np.allclose(req.geometry.phase_dir, [0.0, 0.0, 1.0])
        assert np.allclose(req.geometry.slice_dir, [0.0, 1.0, 0.0])
        m[0, 1] = 0.3  # not orthonormal
        c.send_message(pyigtl.TransformMessage(m, device_name="PLANE_1"), wait=True)
        reply = c.wait_for_message("PLANE_1", timeout=10)
        assert isinstance(reply, StatusMessage) and reply.code == StatusCode.CONFIG_ERROR
        assert "not orthonormal" in reply.status_string
        assert bridge.counters.plane_requests == 1 and bridge.counters.plane_requests_rejected == 1
        assert len(received) == 1
    finally:
        c.stop()
        sub.undeclare()


@pytest.mark.zenoh
def test_garbage_closes_that_connection_only_and_disconnects_are_cleaned_up(zenoh_hub, bridge, caplog):
    _, _, server = zenoh_hub
    good = _client(bridge)
    try:
        with socket.create_connection(("127.0.0.1", bridge.port)) as raw, caplog.at_level(logging.WARNING):
            assert wait_for(lambda: bridge.n_clients == 2, 10)
            raw.sendall(b"\x00\x07" + b"garbage" * 20)
            raw.settimeout(10)
            assert raw.recv(100) == b""  # the bridge closed it
        assert wait_for(lambda: bridge.n_clients == 1, 10) and bridge.counters.garbage_connections == 1
        assert "not OpenIGTLink" in caplog.text and "header version 7" in caplog.text
        _put(server, keys.ScannerKeys(scanner="s1").poses, _pose(0, [(0, (1.0, 2.0, 3.0), "tracking")]))
        assert good.wait_for_message("Device0ToRAS", timeout=10) is not None  # the good one goes on
    finally:
        good.stop()
    assert wait_for(lambda: bridge.n_clients == 0, 10)
    assert bridge.counters.clients_disconnected == 2


@pytest.mark.zenoh
def test_stalled_client_neither_delays_a_good_one_nor_the_zenoh_side(zenoh_hub, bridge):
    _, _, server = zenoh_hub
    k = keys.ScannerKeys(scanner="s1")
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # fills at once; it never reads
    stalled.connect(("127.0.0.1", bridge.port))
    assert wait_for(lambda: bridge.n_clients == 1, 10)
    good = _client(bridge)
    late = None
    n_frames, n_devices = 1000, 80  # 8.5 kB a frame: 8.5 MB, more than the socket buffers can take (4 MB each)
    try:
        for f in range(n_frames):
            devices = [(d, (float(f), float(d), 0.0), "tracking") for d in range(n_devices)]
            _put(server, k.poses, _pose(f, devices))
            if f == n_frames // 2:
                late = _client(bridge)  # connects mid-measurement: gets the frames from here on
        assert wait_for(lambda: bridge.counters.frames == n_frames, 30), bridge.counters
        last = [-float(n_frames - 1), -(n_devices - 1.0), 0.0]

        def got_last(c):
            m = c.wait_for_message(device_name(n_devices - 1), timeout=0.1)
            return m is not None and np.allclose(m.matrix[:3, 3], last)

        assert wait_for(lambda: got_last(good), 30), "the good client did not get the last frame"
        assert wait_for(lambda: got_last(late), 30), "the late client did not get the last frame"
        assert bridge.counters.messages_dropped_slow_client > 0  # only the stalled client's queue overflowed
        assert bridge.n_clients == 3
    finally:
        good.stop()
        if late is not None:
            late.stop()
        stalled.close()
