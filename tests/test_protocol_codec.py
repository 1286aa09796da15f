"""Protocol v1 codec: every message round-trips; every validation rule names the field it refused."""

from __future__ import annotations

import copy
import dataclasses
import json
import tracemalloc

import msgpack
import numpy as np
import pytest
from protocol_factories import (
    OBLIQUE,
    make_event,
    make_follow_request,
    make_header,
    make_image,
    make_line,
    make_metrics,
    make_plane_request,
    make_pose_frame,
    make_status,
)

from smarttrack.protocol import codec, limits
from smarttrack.protocol.codec import decode, encode, from_dict, header_from_dict, header_to_dict, to_dict
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import (
    AcqFlag,
    Event,
    FrameMetrics,
    Image,
    PlaneRequest,
    PoseFrame,
    ReadoutLine,
    SequenceHeader,
    Status,
)


def assert_same(a, b) -> None:
    """Field-by-field equality of two messages, arrays by value, dtype and shape."""
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(x, np.ndarray) and isinstance(y, np.ndarray), f.name
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert np.array_equal(x, y), f.name
        else:
            assert x == y, f.name
            assert type(x) is type(y), f.name


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


# --------------------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("n_planes", [1, 2])
def test_header_round_trip_single_and_dual_plane(n_planes):
    header = make_header(n_planes=n_planes)
    back = decode(encode(header), SequenceHeader)
    assert_same(header, back)
    assert back == header
    assert len(back.planes) == n_planes


def test_header_round_trip_oblique_plane_and_explicit_center():
    header = dataclasses.replace(
        make_header(), planes=(OBLIQUE,), center_sample=30, white_marker_cycles=1.5, b0_dir=(0.0, 0.0, -1.0)
    )
    assert decode(encode(header)) == header


def test_header_round_trip_per_echo_centres_reversal_and_unknown_tick():
    header = dataclasses.replace(
        make_header(),
        echo_center_samples=(32.0, 33.0, 32.0, 33.0),
        echo_reversed=(False, True, False, True),
        tick_us=None,
    )
    back = decode(encode(header))
    assert back == header
    assert back.echo_center(1) == 33.0 and back.is_echo_reversed(1) and back.tick_us is None


@pytest.mark.parametrize(
    "key, value, field",
    [
        ("echo_center_samples", [32.0, 33.0], "echo_center_samples"),  # one per echo
        ("echo_center_samples", [32.0, 33.0, 32.0, 64.0], "echo_center_samples[3]"),  # past the last sample
        ("echo_reversed", [False, True, 1, True], "echo_reversed[2]"),
        ("tick_us", 0.0, "tick_us"),
    ],
)
def test_header_per_echo_fields_are_validated(header_dict, key, value, field):
    with pytest.raises(ProtocolError) as info:
        decode(msgpack.packb({**header_dict, key: value}, use_bin_type=True))
    assert info.value.field == field


def test_header_dict_round_trip_through_json():
    header = make_header(n_planes=2)
    d = json.loads(json.dumps(header_to_dict(header)))
    assert header_from_dict(d) == header


@pytest.mark.parametrize("with_traj", [False, True])
@pytest.mark.parametrize("echo", [0, 1])
def test_line_round_trip_with_and_without_traj(rng, with_traj, echo):
    header = make_header()
    line = make_line(
        header,
        frame=5,
        j=3,
        echo=echo,
        plane=0,
        rng=rng,
        scan_counter=77,
        with_traj=with_traj,
        flags=AcqFlag.LAST_IN_REPETITION.bit,
    )
    back = decode(encode(line), ReadoutLine)
    assert_same(line, back)
    assert back.has(AcqFlag.IS_REVERSE) == (echo == 1)
    assert back.has(AcqFlag.LAST_IN_REPETITION)
    assert (back.number_of_samples, back.active_channels) == (header.n_samples, header.n_coils)


@pytest.mark.parametrize("with_traj", [False, True])
def test_line_map_is_the_generic_map_of_its_fields(rng, with_traj):
    """to_dict spells a ReadoutLine out for speed: the same map as the dataclass walk, numpy scalars included."""
    line = make_line(make_header(), frame=1, j=2, echo=1, plane=0, rng=rng, with_traj=with_traj)
    line = dataclasses.replace(line, scan_counter=np.uint32(7), position=tuple(np.float32(x) for x in (1, 2, 3)))
    fast = to_dict(line, arrays=True)
    generic = {"v": 1, "type": "line", **codec._wire_value(line, True), "number_of_samples": 64, "active_channels": 2}
    assert fast == generic
    assert type(fast["scan_counter"]) is int and all(type(x) is float for x in fast["position"])
    assert list(fast) == list(generic)  # the field order too
    with pytest.raises(TypeError):
        to_dict(line)  # arrays have no JSON form


def test_line_round_trip_keeps_full_64_bit_fields(rng):
    line = dataclasses.replace(
        make_line(make_header(), 0, 0, 0, 0, rng), sent_ns=2**63 - 1, flags=2**64 - 1, scan_counter=2**32 - 1
    )
    assert_same(line, decode(encode(line)))


def test_line_round_trip_of_non_contiguous_data(rng):
    line = make_line(make_header(), 0, 0, 0, 0, rng)
    strided = np.asfortranarray(line.data)
    back = decode(encode(dataclasses.replace(line, data=strided)))
    assert np.array_equal(back.data, line.data)


@pytest.mark.parametrize(
    "make", [make_pose_frame, make_metrics, make_event, make_status, make_plane_request, make_follow_request]
)
def test_message_round_trip(make):
    msg = make()
    back = decode(encode(msg), type(msg))
    assert_same(msg, back)


@pytest.mark.parametrize("kind", ["anatomical", "pc"])
def test_image_round_trip(rng, kind):
    image = make_image(rng, kind)
    back = decode(encode(image), Image)
    assert_same(image, back)
    assert back.data.shape == (24, 32)  # (ny, nx) = (phase, read)


def test_pose_frame_without_devices_round_trips():
    msg = dataclasses.replace(make_pose_frame(), devices=())
    assert decode(encode(msg)) == msg


def test_pose_position_sd_is_optional_and_round_trips():
    msg = make_pose_frame()
    back = decode(encode(msg), PoseFrame)
    assert back.devices[0].position_sd_mm == (0.12, 40.0, 0.25)
    assert back.devices[1].position_sd_mm is None
    # A v1 sender that never heard of the field: the map has no key at all.
    d = _wire(msg)
    del d["devices"][0]["position_sd_mm"]
    assert from_dict(d, PoseFrame).devices[0].position_sd_mm is None


@pytest.mark.parametrize("flag", ["stale", "bridged"])
def test_pose_frame_flags_round_trip_and_default_to_false(flag):
    msg = dataclasses.replace(make_pose_frame(), **{flag: True})
    assert getattr(decode(encode(msg), PoseFrame), flag) is True
    d = _wire(make_pose_frame())
    del d[flag]  # a v1 sender before the field
    assert getattr(from_dict(d, PoseFrame), flag) is False
    _refused(_set(_wire(make_pose_frame()), flag, 1), flag, "boolean")


@pytest.mark.parametrize(
    "value, field, reason",
    [
        ([0.1, 0.2], "devices[0].position_sd_mm", "2 items"),
        ([0.1, -0.2, 0.3], "devices[0].position_sd_mm[1]", "below the minimum"),
        ([0.1, float("nan"), 0.3], "devices[0].position_sd_mm[1]", "finite"),
    ],
)
def test_pose_position_sd_is_validated(value, field, reason):
    _refused(_set(_wire(make_pose_frame()), "devices.0.position_sd_mm", value), field, reason)


def test_encode_is_a_msgpack_map_with_version_type_and_raw_array_bytes(rng):
    line = make_line(make_header(), 0, 0, 0, 0, rng, with_traj=True)
    obj = msgpack.unpackb(encode(line), raw=False)
    assert obj["v"] == 1 and obj["type"] == "line"
    assert obj["data"]["dtype"] == "<c8" and obj["data"]["shape"] == [2, 64]
    assert isinstance(obj["data"]["data"], bytes) and len(obj["data"]["data"]) == 2 * 64 * 8
    assert np.array_equal(np.frombuffer(obj["data"]["data"], "<c8").reshape(2, 64), line.data)
    assert obj["traj"]["dtype"] == "<f4" and obj["traj"]["shape"] == [64, 2]


def test_encode_refuses_wrong_dtypes(rng):
    line = make_line(make_header(), 0, 0, 0, 0, rng)
    with pytest.raises(TypeError, match="complex64"):
        encode(dataclasses.replace(line, data=line.data.astype(np.complex128)))
    with pytest.raises(TypeError, match="float32"):
        encode(dataclasses.replace(line, traj=np.zeros((64, 2))))
    with pytest.raises(TypeError, match="not a protocol message"):
        encode(object())


# --------------------------------------------------------------------------------------------- validation
def _wire(msg) -> dict:
    return to_dict(msg, arrays=True)


def _refused(d: dict, field: str, reason: str = "", expect=None) -> ProtocolError:
    payload = msgpack.packb(d, use_bin_type=True)
    with pytest.raises(ProtocolError) as info:
        decode(payload, expect)
    assert info.value.field == field, info.value
    assert reason.lower() in info.value.reason.lower(), info.value
    return info.value


def _set(d: dict, path: str, value) -> dict:
    d = copy.deepcopy(d)
    *head, last = path.split(".")
    node = d
    for k in head:
        node = node[int(k)] if isinstance(node, list) else node[k]
    if value is _DELETE:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return d


_DELETE = object()


@pytest.fixture
def line_dict(rng) -> dict:
    return _wire(make_line(make_header(), 1, 2, 1, 0, rng, with_traj=True))


@pytest.fixture
def header_dict() -> dict:
    return _wire(make_header(n_planes=2))


def _bytes(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


@pytest.mark.parametrize(
    "path, value, field, reason",
    [
        ("data.dtype", "<c16", "data.dtype", "expected '<c8'"),
        ("data.dtype", ">c8", "data.dtype", "expected '<c8'"),
        ("number_of_samples", 65, "data", "does not match"),
        ("active_channels", 3, "data", "does not match"),
        ("data.shape", [4, 32], "data", "does not match"),
        ("data.data", b"\0" * 10, "data.data", "10 bytes"),
        ("traj.shape", [32, 4], "traj", "expected [number_of_samples, 2]"),
        ("traj.dtype", "<f8", "traj.dtype", "expected '<f4'"),
        ("read_dir", [1.0, 0.1, 0.0], "read_dir", "unit vector"),
        ("phase_dir", [0.0, 0.0, 2.0], "phase_dir", "unit vector"),
        ("slice_dir", [0.0, 1.0], "slice_dir", "3 to 3"),
        ("position", [0.0, float("nan"), 0.0], "position[1]", "not finite"),
        ("center_sample", 64, "center_sample", "above the maximum"),
        ("scan_counter", -1, "scan_counter", "below the minimum"),
        ("scan_counter", "7", "scan_counter", "expected an integer"),
        ("flags", True, "flags", "expected an integer"),
        ("sent_ns", 1.5, "sent_ns", "expected an integer"),
        ("idx.contrast", 32, "idx.contrast", "above the maximum"),
        ("idx.slice", -1, "idx.slice", "below the minimum"),
        ("idx", [0, 1], "idx", "expected a map"),
        ("idx.repetition", _DELETE, "idx.repetition", "missing"),
        ("measurement_uid", "u" * 257, "measurement_uid", "exceeds 256"),
        ("measurement_uid", 12, "measurement_uid", "expected a string"),
        ("sample_time_us", -1.0, "sample_time_us", "below the minimum"),
        ("data", b"raw", "data", "expected a map"),
        ("data.data", [1, 2, 3], "data.data", "expected raw bytes"),
    ],
)
def test_line_validation_names_the_field(line_dict, path, value, field, reason):
    _refused(_set(line_dict, path, value), field, reason)


def test_line_with_nan_in_data_is_refused(line_dict):
    data = np.frombuffer(line_dict["data"]["data"], "<c8").copy()
    data[5] = complex(np.nan, 0.0)
    err = _refused(_set(line_dict, "data.data", _bytes(data)), "data", "non-finite")
    assert "1 non-finite" in err.reason


def test_line_with_inf_in_traj_is_refused(line_dict):
    traj = np.frombuffer(line_dict["traj"]["data"], "<f4").copy()
    traj[0] = np.inf
    _refused(_set(line_dict, "traj.data", _bytes(traj)), "traj", "non-finite")


def test_line_with_traj_out_of_range_is_refused(line_dict):
    traj = np.frombuffer(line_dict["traj"]["data"], "<f4").copy()
    traj[3] = 1.02
    _refused(_set(line_dict, "traj.data", _bytes(traj)), "traj", "beyond 1.0 cycles per pixel")


def test_line_with_traj_past_nyquist_decodes(line_dict):
    """An off-centre echo reaches |k| = 0.5026: within the 1.0 cycles/pixel a radial line may span."""
    traj = np.frombuffer(line_dict["traj"]["data"], "<f4").copy()
    traj[3] = 0.5026
    assert decode(msgpack.packb(_set(line_dict, "traj.data", _bytes(traj)), use_bin_type=True)).traj is not None


def test_line_without_traj_field_decodes(line_dict):
    line = decode(msgpack.packb(_set(line_dict, "traj", _DELETE)))
    assert line.traj is None


@pytest.mark.parametrize(
    "path, value, field, reason",
    [
        ("te_ms", [1.73, 3.18, 3.18, 6.07], "te_ms", "must increase"),
        ("te_ms", [4.0, 3.0], "te_ms", "must increase"),
        ("te_ms", [], "te_ms", "0 items"),
        ("te_ms", [1.0, -2.0], "te_ms[1]", "positive"),
        ("n_profiles", 30, "acceleration", "not a multiple"),
        ("acceleration", 5, "acceleration", "not a multiple"),
        ("acceleration", 0, "acceleration", "below the minimum"),
        ("n_samples", 63, "n_samples", "not a multiple of oversampling"),
        ("angles_rad", [0.0] * 31, "angles_rad", "31 items"),
        ("tr_ms", 5.0, "tr_ms", "must exceed the last TE"),
        ("fov_mm", [230.0, 0.0], "fov_mm[1]", "positive"),
        ("matrix", [32, 4096], "matrix[1]", "expected an integer in [1, 2048]"),
        ("n_coils", 129, "n_coils", "above the maximum"),
        ("field_strength_t", float("inf"), "field_strength_t", "not finite"),
        ("trajectory", "spiral", "trajectory", "not one of"),
        ("b0_dir", [0.0, 0.0, 0.5], "b0_dir", "unit vector"),
        ("planes", [], "planes", "0 items"),
        ("planes.0.read_dir", [0.0, 0.0, 1.0], "planes[0].read_dir", "orthogonal"),
        ("planes.1.slice_dir", [1.0, 1.0, 0.0], "planes[1].slice_dir", "unit vector"),
        ("white_marker_first_echo", 5, "white_marker_first_echo", "above the maximum"),
        ("center_sample", 64, "center_sample", "above the maximum"),
        ("tick_us", 0.0, "tick_us", "positive"),
        ("measurement_uid", _DELETE, "measurement_uid", "missing"),
    ],
)
def test_header_validation_names_the_field(header_dict, path, value, field, reason):
    _refused(_set(header_dict, path, value), field, reason)


@pytest.mark.parametrize(
    "make, path, value, field, reason",
    [
        (make_pose_frame, "devices.0.state", "gone", "devices[0].state", "not one of"),
        (make_pose_frame, "devices.1.position_mm", [0.0, 1.0], "devices[1].position_mm", "2 items"),
        (make_pose_frame, "latency.processing_ms", -1.0, "latency.processing_ms", "below the minimum"),
        (make_pose_frame, "plane", 8, "plane", "above the maximum"),
        (make_metrics, "stage_ms", {"nufft": -1.0}, "stage_ms.nufft", "non-negative"),
        (make_metrics, "stage_ms", {"nufft": "fast"}, "stage_ms.nufft", "non-negative"),
        (make_metrics, "lines_missing", -2, "lines_missing", "below the minimum"),
        (make_event, "level", "fatal", "level", "not one of"),
        (make_event, "context", {"nested": {"a": 1}}, "context.nested", "expected a scalar"),
        (make_status, "counters", {"lines": 1.5}, "counters.lines", "integer count"),
        (make_plane_request, "plane", 8, "plane", "above the maximum"),
        (make_plane_request, "geometry.phase_dir", [1.0, 0.0, 0.0], "geometry.read_dir", "orthogonal"),
        (make_plane_request, "geometry.position_mm", [0.0, float("nan"), 0.0], "geometry.position_mm[1]", "finite"),
        (make_follow_request, "frame", -2, "frame", "below the minimum"),
        (make_follow_request, "from_plane", 8, "from_plane", "above the maximum"),
        (make_follow_request, "reason", 3, "reason", "expected a string"),
        (
            make_status,
            "config",
            {"a": {"b": {"c": {"d": {"e": {"f": {"g": {"h": {"i": 1}}}}}}}}},
            "config.a.b.c.d.e.f.g.h.i",
            "nested deeper",
        ),
    ],
)
def test_small_message_validation_names_the_field(make, path, value, field, reason):
    _refused(_set(_wire(make()), path, value), field, reason)


def test_plane_request_of_an_older_sender_decodes_with_the_defaults():
    """reason, measurement_uid, frame and from_plane are additive: a request without them still decodes."""
    d = _wire(make_follow_request())
    for key in ("reason", "measurement_uid", "frame", "from_plane"):
        d = _set(d, key, _DELETE)
    back = from_dict(d)
    assert (back.reason, back.measurement_uid, back.frame, back.from_plane) == ("", "", -1, -1)
    assert back.geometry == make_follow_request().geometry


def test_image_validation_names_the_field(rng):
    d = _wire(make_image(rng))
    _refused(_set(d, "data.dtype", "<f8"), "data.dtype", "expected '<f4'")
    _refused(_set(d, "kind", "phase"), "kind", "not one of")
    _refused(_set(d, "geometry.read_dir", [2.0, 0.0, 0.0]), "geometry.read_dir", "unit vector")
    _refused(_set(d, "pixel_spacing_mm", [1.2, -1.0]), "pixel_spacing_mm[1]", "positive")
    _refused(_set(_set(d, "data.shape", [0, 32]), "data.data", b""), "data.shape", "empty")


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "not valid msgpack"),
        (b"\xc1", "not valid msgpack"),
        (msgpack.packb([1, 2, 3]), "expected a map"),
        (msgpack.packb({"v": 1, "type": "event"}) + b"\x00", "not valid msgpack"),
        (msgpack.packb({1: 2}), "not valid msgpack"),
        (b"\x92\xd7\xff" + b"\0" * 8, "not valid msgpack"),  # msgpack timestamp extension
    ],
)
def test_envelope_errors_name_the_message(payload, reason):
    with pytest.raises(ProtocolError) as info:
        decode(payload)
    assert info.value.field == "<message>" and reason in info.value.reason


def test_unknown_type_wrong_version_and_expect_mismatch_are_refused():
    d = _wire(make_event())
    _refused(_set(d, "type", "pose"), "type", "not one of")
    _refused(_set(d, "v", 2), "v", "unsupported protocol version 2")
    _refused(_set(d, "v", "1"), "v", "expected an integer")
    _refused(_set(d, "v", _DELETE), "v", "missing")
    _refused(d, "type", "expected 'line' on this key, got 'event'", expect=ReadoutLine)
    with pytest.raises(ProtocolError, match="expected bytes"):
        decode("not bytes")


def test_payload_over_the_size_limit_is_refused_before_parsing():
    with pytest.raises(ProtocolError) as info:
        decode(bytes(limits.MAX_PAYLOAD_BYTES + 1))
    assert info.value.field == "<message>" and "exceeds" in info.value.reason


@pytest.mark.parametrize(
    "path, shape, field",
    [
        ("data", [limits.MAX_CHANNELS, limits.MAX_SAMPLES * 1000], "data.shape[1]"),
        ("data", [2**31, 2**31], "data.shape[0]"),
        ("data", [limits.MAX_SAMPLES, limits.MAX_SAMPLES], "data.shape"),
        ("traj", [limits.MAX_SAMPLES, limits.MAX_SAMPLES], "traj.shape"),
        ("traj", [limits.MAX_SAMPLES, 2], "traj.data"),
    ],
)
def test_oversized_shape_claims_are_refused_before_allocating(line_dict, path, shape, field):
    d = _set(line_dict, f"{path}.shape", shape)  # the claim alone: the bytes stay those of a small line
    payload = msgpack.packb(d, use_bin_type=True)
    tracemalloc.start()
    try:
        with pytest.raises(ProtocolError) as info:
            decode(payload)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert info.value.field == field, info.value
    assert peak < 1_000_000, f"decoder allocated {peak} bytes for a refused message"


def test_oversized_image_shape_is_refused(rng):
    d = _set(_wire(make_image(rng)), "data.shape", [8192, 8192])
    _refused(d, "data.shape", "more than")


def test_from_dict_refuses_python_ints_too_large_for_a_float(header_dict):
    with pytest.raises(ProtocolError) as info:
        from_dict(_set(header_dict, "tr_ms", 10**400))
    assert info.value.field == "tr_ms" and "too large" in info.value.reason


def test_protocol_error_is_a_value_error_carrying_field_and_reason():
    err = ProtocolError("idx.contrast", "echo 5 >= 4 echoes")
    assert isinstance(err, ValueError)
    assert str(err) == "idx.contrast: echo 5 >= 4 echoes"


@pytest.mark.parametrize(
    "msg_type", [SequenceHeader, ReadoutLine, PoseFrame, Image, FrameMetrics, Event, Status, PlaneRequest]
)
def test_every_message_type_refuses_a_missing_field(rng, msg_type):
    msgs = {
        SequenceHeader: make_header(),
        ReadoutLine: make_line(make_header(), 0, 0, 0, 0, rng),
        PoseFrame: make_pose_frame(),
        Image: make_image(rng),
        FrameMetrics: make_metrics(),
        Event: make_event(),
        Status: make_status(),
        PlaneRequest: make_plane_request(),
    }
    d = _wire(msgs[msg_type])
    first_field = dataclasses.fields(msg_type)[0].name
    _refused(_set(d, first_field, _DELETE), first_field, "missing", expect=msg_type)


def test_encode_refuses_a_message_its_receivers_would_refuse():
    too_long = Event(level="warning", code="x", message="m" * (limits.MAX_STRING_CHARS + 1), time_ns=1)
    with pytest.raises(ProtocolError) as err:
        encode(too_long)
    assert err.value.field == "message"
    with pytest.raises(ProtocolError) as err:
        encode(Event(level="loud", code="x", message="m", time_ns=1))
    assert err.value.field == "level"
