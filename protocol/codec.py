"""Protocol v1 wire codec: msgpack maps with string keys, arrays as raw little-endian bytes.

Every message is ``{"v": 1, "type": <kind>, ...fields}``. :func:`encode` turns a message dataclass into
bytes; :func:`decode` turns bytes into a fully validated message and raises nothing but
:class:`~smarttrack.protocol.errors.ProtocolError`. :func:`to_dict` / :func:`from_dict` are the same
mapping without msgpack, for JSON files (headers, pose logs).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, TypeGuard, TypeVar, overload

import msgpack
import numpy as np

from . import limits
from .errors import ProtocolError
from .fields import Fields
from .messages import (
    PROTOCOL_VERSION,
    DevicePose,
    DeviceState,
    EncodingIdx,
    Event,
    FrameMetrics,
    Image,
    Latency,
    Level,
    PlaneGeometry,
    PlaneRequest,
    PoseFrame,
    ReadoutLine,
    SequenceHeader,
    Status,
)

Message = SequenceHeader | ReadoutLine | PoseFrame | Image | FrameMetrics | Event | Status | PlaneRequest
M = TypeVar("M")

TYPE_NAMES: dict[type, str] = {
    SequenceHeader: "header",
    ReadoutLine: "line",
    PoseFrame: "poses",
    Image: "image",
    FrameMetrics: "metrics",
    Event: "event",
    Status: "status",
    PlaneRequest: "plane_request",
}
TRAJECTORIES = ("radial",)
IMAGE_KINDS = ("anatomical", "pc")
_U32 = 2**32 - 1
_U64 = 2**64 - 1
_I64 = 2**63 - 1


# --------------------------------------------------------------------------------------------- encode
def _wire_value(v: Any, arrays: bool) -> Any:
    if isinstance(v, np.ndarray):
        if not arrays:
            raise TypeError("arrays have no JSON form; use encode() for messages that carry arrays")
        le = v.astype(v.dtype.newbyteorder("<"), copy=False)
        return {"dtype": le.dtype.str, "shape": list(v.shape), "data": np.ascontiguousarray(le).tobytes()}
    if dataclasses.is_dataclass(v):
        return {f.name: _wire_value(getattr(v, f.name), arrays) for f in dataclasses.fields(v)}
    if isinstance(v, tuple | list):
        return [_wire_value(x, arrays) for x in v]
    if isinstance(v, dict):
        return {str(k): _wire_value(x, arrays) for k, x in v.items()}
    if isinstance(v, np.generic):
        return v.item()
    return v


def _scalar(v: Any) -> Any:
    return v.item() if isinstance(v, np.generic) else v


def _vector(v: Any) -> Any:
    return [_scalar(x) for x in v] if isinstance(v, tuple | list) else _wire_value(v, False)


def _line_value(line: ReadoutLine, arrays: bool) -> dict[str, Any]:
    """``_wire_value(line)`` spelled out (no dataclass walk): the per-line hot path of adapters and MRD reading."""
    idx = line.idx
    if not isinstance(idx, EncodingIdx):
        return _wire_value(line, arrays)
    return {
        "measurement_uid": line.measurement_uid,
        "scan_counter": _scalar(line.scan_counter),
        "acquisition_time_stamp": _scalar(line.acquisition_time_stamp),
        "sent_ns": _scalar(line.sent_ns),
        "flags": _scalar(line.flags),
        "idx": {
            "kspace_encode_step_1": _scalar(idx.kspace_encode_step_1),
            "contrast": _scalar(idx.contrast),
            "repetition": _scalar(idx.repetition),
            "slice": _scalar(idx.slice),
        },
        "data": _wire_value(line.data, arrays),
        "center_sample": _scalar(line.center_sample),
        "position": _vector(line.position),
        "read_dir": _vector(line.read_dir),
        "phase_dir": _vector(line.phase_dir),
        "slice_dir": _vector(line.slice_dir),
        "sample_time_us": _scalar(line.sample_time_us),
        "traj": _wire_value(line.traj, arrays),
    }


def to_dict(msg: Message, arrays: bool = False) -> dict[str, Any]:
    """The protocol map of ``msg`` (with ``v`` and ``type``); with ``arrays`` numpy arrays become byte maps."""
    try:
        kind = TYPE_NAMES[type(msg)]
    except KeyError:
        raise TypeError(f"not a protocol message: {type(msg).__name__}") from None
    d = {"v": PROTOCOL_VERSION, "type": kind}
    d.update(_line_value(msg, arrays) if isinstance(msg, ReadoutLine) else _wire_value(msg, arrays))
    if isinstance(msg, ReadoutLine):
        d["number_of_samples"] = msg.number_of_samples
        d["active_channels"] = msg.active_channels
        if msg.data.dtype != np.complex64:
            raise TypeError(f"ReadoutLine.data must be complex64, got {msg.data.dtype}")
        if msg.traj is not None and msg.traj.dtype != np.float32:
            raise TypeError(f"ReadoutLine.traj must be float32, got {msg.traj.dtype}")
    if isinstance(msg, Image) and msg.data.dtype != np.float32:
        raise TypeError(f"Image.data must be float32, got {msg.data.dtype}")
    return d


def encode(msg: Message) -> bytes:
    """Serialize a protocol message to msgpack bytes.

    Every message but a ReadoutLine is validated on the way out as a receiver would validate it, so a bad
    message fails loudly at its sender (ProtocolError) instead of being refused by every subscriber. Lines
    are the per-sample hot path of an adapter; they are checked by their receivers.
    """
    d = to_dict(msg, arrays=True)
    if not isinstance(msg, ReadoutLine):
        from_dict(d)
    return msgpack.packb(d, use_bin_type=True)


# --------------------------------------------------------------------------------------------- decode
# With `expect` the result is that class (checked at run time); without, any message.
@overload
def decode(payload: bytes | bytearray | memoryview, expect: type[M]) -> M: ...


@overload
def decode(payload: bytes | bytearray | memoryview, expect: None = None) -> Message: ...


def decode(payload: bytes | bytearray | memoryview, expect: type[Any] | None = None) -> Any:
    """Parse and fully validate one message.

    Parameters
    ----------
    payload : bytes
        One msgpack-encoded protocol message.
    expect : type, optional
        The message class required on this key; anything else is a ProtocolError.

    Raises
    ------
    ProtocolError
        For anything that is not a valid v1 message, naming the field and what was wrong.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise ProtocolError("<message>", f"expected bytes, got {type(payload).__name__}")
    if len(payload) > limits.MAX_PAYLOAD_BYTES:
        raise ProtocolError("<message>", f"{len(payload)} bytes exceeds the limit of {limits.MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=limits.MAX_PAYLOAD_BYTES,
            max_bin_len=limits.MAX_PAYLOAD_BYTES,
            max_array_len=limits.MAX_LIST_ITEMS,
            max_map_len=limits.MAX_MAP_ITEMS,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises many types for broken input; all mean the same here
        raise ProtocolError("<message>", f"not valid msgpack: {type(exc).__name__}: {exc}") from None
    return from_dict(obj, expect)


@overload
def from_dict(obj: Any, expect: type[M]) -> M: ...


@overload
def from_dict(obj: Any, expect: None = None) -> Message: ...


def from_dict(obj: Any, expect: type[Any] | None = None) -> Any:
    """Validate a protocol map (from msgpack or JSON) into its message dataclass."""
    f = Fields(obj, "")
    v = f.integer("v")
    if v != PROTOCOL_VERSION:
        raise ProtocolError("v", f"unsupported protocol version {v}, this is v{PROTOCOL_VERSION}")
    kind = f.string("type", choices=_DECODERS)
    if expect is not None and TYPE_NAMES.get(expect) != kind:
        raise ProtocolError("type", f"expected {TYPE_NAMES.get(expect)!r} on this key, got {kind!r}")
    try:
        return _DECODERS[kind](f)
    except ProtocolError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:  # a check we did not foresee: still name it
        raise ProtocolError(kind, f"invalid: {exc}") from None


def header_to_dict(header: SequenceHeader) -> dict[str, Any]:
    return to_dict(header)


def header_from_dict(d: dict[str, Any]) -> SequenceHeader:
    return from_dict(d, SequenceHeader)


def _geometry(f: Fields) -> PlaneGeometry:
    g = PlaneGeometry(
        position_mm=f.floats("position_mm", n=3),
        read_dir=f.unit_vector("read_dir"),
        phase_dir=f.unit_vector("phase_dir"),
        slice_dir=f.unit_vector("slice_dir"),
    )
    r, p, s = (np.asarray(x) for x in (g.read_dir, g.phase_dir, g.slice_dir))
    if max(abs(r @ p), abs(r @ s), abs(p @ s)) > 1e-3:
        raise ProtocolError(f.name("read_dir"), "read_dir, phase_dir and slice_dir must be orthogonal")
    return g


def _header(f: Fields) -> SequenceHeader:
    n_samples = f.integer("n_samples", lo=2, hi=limits.MAX_SAMPLES)
    oversampling = f.integer("oversampling", lo=1, hi=8)
    if n_samples % oversampling:
        raise ProtocolError("n_samples", f"{n_samples} is not a multiple of oversampling {oversampling}")
    n_profiles = f.integer("n_profiles", lo=1, hi=limits.MAX_PROFILES)
    acceleration = f.integer("acceleration", lo=1, hi=n_profiles)
    if n_profiles % acceleration:
        raise ProtocolError("acceleration", f"n_profiles {n_profiles} is not a multiple of {acceleration}")
    te_ms = f.floats("te_ms", max_items=limits.MAX_ECHOES, positive=True)
    if any(b <= a for a, b in zip(te_ms, te_ms[1:], strict=False)):
        raise ProtocolError("te_ms", f"echo times must increase, got {list(te_ms)}")
    planes = tuple(_geometry(g) for g in f.subs("planes", min_items=1, max_items=limits.MAX_PLANES))
    header = SequenceHeader(
        measurement_uid=f.string("measurement_uid", max_chars=256),
        matrix=f.ints("matrix", n=2, lo=1, hi=limits.MAX_MATRIX),
        fov_mm=f.floats("fov_mm", n=2, positive=True),
        slice_thickness_mm=f.number("slice_thickness_mm", positive=True),
        field_strength_t=f.number("field_strength_t", positive=True, hi=20.0),
        te_ms=te_ms,
        tr_ms=f.number("tr_ms", positive=True),
        n_samples=n_samples,
        oversampling=oversampling,
        sample_time_us=f.number("sample_time_us", positive=True),
        n_profiles=n_profiles,
        acceleration=acceleration,
        n_coils=f.integer("n_coils", lo=1, hi=limits.MAX_CHANNELS),
        angles_rad=f.floats("angles_rad", n=n_profiles),
        white_marker_first_echo=f.integer("white_marker_first_echo", lo=0, hi=len(te_ms)),
        white_marker_cycles=f.number("white_marker_cycles", lo=0.0, hi=100.0),
        trajectory=f.string("trajectory", choices=TRAJECTORIES),
        center_sample=f.integer("center_sample", lo=-1, hi=n_samples - 1),
        b0_dir=f.unit_vector("b0_dir"),
        planes=planes,
        flip_angle_deg=f.number("flip_angle_deg", lo=0.0, hi=180.0),
        tick_us=f.number("tick_us", positive=True) if f.has("tick_us") else None,
        echo_center_samples=(
            f.floats("echo_center_samples", n=len(te_ms), lo=0.0, hi=n_samples - 1.0)
            if f.has("echo_center_samples") and f.raw("echo_center_samples")
            else ()
        ),
        echo_reversed=(
            tuple(f.bools("echo_reversed", n=len(te_ms))) if f.has("echo_reversed") and f.raw("echo_reversed") else ()
        ),
    )
    if header.tr_ms <= header.te_ms[-1]:
        raise ProtocolError("tr_ms", f"TR {header.tr_ms} ms must exceed the last TE {header.te_ms[-1]} ms")
    return header


def _line(f: Fields) -> ReadoutLine:
    fast = _line_fast(f.mapping)
    return fast if fast is not None else _line_by_field(f)


def _line_by_field(f: Fields) -> ReadoutLine:
    n_samples = f.integer("number_of_samples", lo=1, hi=limits.MAX_SAMPLES)
    n_channels = f.integer("active_channels", lo=1, hi=limits.MAX_CHANNELS)
    data = f.array("data", "<c8", ndim=2, max_elements=limits.MAX_CHANNELS * limits.MAX_SAMPLES)
    if data.shape != (n_channels, n_samples):
        raise ProtocolError(
            "data",
            f"shape {list(data.shape)} does not match [active_channels, "
            f"number_of_samples] = [{n_channels}, {n_samples}]",
        )
    traj = f.array("traj", "<f4", ndim=2, max_elements=limits.MAX_SAMPLES * 2, optional=True)
    if traj is not None:
        if traj.shape != (n_samples, 2):
            raise ProtocolError("traj", f"shape {list(traj.shape)}, expected [number_of_samples, 2] = [{n_samples}, 2]")
        if np.abs(traj).max(initial=0.0) > limits.MAX_TRAJ_K:
            raise ProtocolError("traj", f"|k| {np.abs(traj).max():.4g} beyond {limits.MAX_TRAJ_K} cycles per pixel")
    idx = f.sub("idx")
    return ReadoutLine(
        measurement_uid=f.string("measurement_uid", max_chars=256),
        scan_counter=f.integer("scan_counter", lo=0, hi=_U32),
        acquisition_time_stamp=f.integer("acquisition_time_stamp", lo=0, hi=_U32),
        sent_ns=f.integer("sent_ns", lo=0, hi=_I64),
        flags=f.integer("flags", lo=0, hi=_U64),
        idx=EncodingIdx(
            kspace_encode_step_1=idx.integer("kspace_encode_step_1", lo=0, hi=limits.MAX_PROFILES - 1),
            contrast=idx.integer("contrast", lo=0, hi=limits.MAX_ECHOES - 1),
            repetition=idx.integer("repetition", lo=0, hi=_U32),
            slice=idx.integer("slice", lo=0, hi=limits.MAX_PLANES - 1),
        ),
        data=data,
        center_sample=f.integer("center_sample", lo=0, hi=n_samples - 1),
        position=f.floats("position", n=3),
        read_dir=f.unit_vector("read_dir"),
        phase_dir=f.unit_vector("phase_dir"),
        slice_dir=f.unit_vector("slice_dir"),
        sample_time_us=f.number("sample_time_us", lo=0.0),
        traj=traj,
    )


# -- the line's fast path ---------------------------------------------------------------------------------------
#
# A line is the per-sample hot path of the server (48 a frame at the paper protocol, several thousand a second
# from a fast stream): the field-by-field reads above cost about 35 us a line, most of it in calls. A line as
# senders write it (exact ints, floats, unit vectors, finite arrays) is checked here in one pass with the same
# limits; anything else (an int where a float goes, a missing key, a bad value) returns None and is read, and
# named, by `_line`. A differential fuzz test holds the two to the same answer.

_LINE_IDX = (
    ("kspace_encode_step_1", limits.MAX_PROFILES - 1),
    ("contrast", limits.MAX_ECHOES - 1),
    ("repetition", _U32),
    ("slice", limits.MAX_PLANES - 1),
)
_C8 = np.dtype("<c8")
_F4 = np.dtype("<f4")


def _fast_int(v: Any, hi: int) -> TypeGuard[int]:
    return type(v) is int and 0 <= v <= hi


def _fast_vector(v: Any, unit: bool) -> tuple[float, float, float] | None:
    if type(v) is not list or len(v) != 3:
        return None
    x, y, z = v
    if type(x) is not float or type(y) is not float or type(z) is not float:
        return None
    n2 = x * x + y * y + z * z
    if not math.isfinite(n2) or (unit and abs(math.sqrt(n2) - 1.0) > 1e-3):
        return None
    return (x, y, z)


def _fast_array(a: Any, dtype: np.dtype, dtype_str: str, shape: tuple[int, int]) -> np.ndarray | None:
    if type(a) is not dict or a.get("dtype") != dtype_str:
        return None
    got = a.get("shape")  # compared item by item: a list equality would take True for 1
    if type(got) is not list or len(got) != 2 or any(type(n) is not int for n in got) or tuple(got) != shape:
        return None
    blob = a.get("data")
    if type(blob) is not bytes or len(blob) != shape[0] * shape[1] * dtype.itemsize:
        return None
    arr = np.frombuffer(blob, dtype=dtype).reshape(shape)
    return arr if np.isfinite(arr).all() else None


def _line_fast(m: dict[str, Any]) -> ReadoutLine | None:
    """The line of a protocol map written the common way, checked as `_line` checks it; None: read it there."""
    n_samples = m.get("number_of_samples")
    n_channels = m.get("active_channels")
    idx = m.get("idx")
    uid = m.get("measurement_uid")
    if not (
        _fast_int(n_samples, limits.MAX_SAMPLES)
        and n_samples >= 1
        and _fast_int(n_channels, limits.MAX_CHANNELS)
        and n_channels >= 1
        and type(idx) is dict
        and all(_fast_int(idx.get(k), hi) for k, hi in _LINE_IDX)
        and type(uid) is str
        and len(uid) <= 256
        and _fast_int(m.get("scan_counter"), _U32)
        and _fast_int(m.get("acquisition_time_stamp"), _U32)
        and _fast_int(m.get("sent_ns"), _I64)
        and _fast_int(m.get("flags"), _U64)
        and _fast_int(m.get("center_sample"), n_samples - 1)
    ):
        return None
    sample_time_us = m.get("sample_time_us")
    if type(sample_time_us) is not float or not 0.0 <= sample_time_us < math.inf:
        return None
    position = _fast_vector(m.get("position"), unit=False)
    read_dir = _fast_vector(m.get("read_dir"), unit=True)
    phase_dir = _fast_vector(m.get("phase_dir"), unit=True)
    slice_dir = _fast_vector(m.get("slice_dir"), unit=True)
    if position is None or read_dir is None or phase_dir is None or slice_dir is None:
        return None
    data = _fast_array(m.get("data"), _C8, "<c8", (n_channels, n_samples))
    if data is None:
        return None
    traj = m.get("traj")
    if traj is not None:
        traj = _fast_array(traj, _F4, "<f4", (n_samples, 2))
        if traj is None or np.abs(traj).max(initial=0.0) > limits.MAX_TRAJ_K:
            return None
    return ReadoutLine(
        measurement_uid=uid,
        scan_counter=m["scan_counter"],
        acquisition_time_stamp=m["acquisition_time_stamp"],
        sent_ns=m["sent_ns"],
        flags=m["flags"],
        idx=EncodingIdx(
            kspace_encode_step_1=idx["kspace_encode_step_1"],
            contrast=idx["contrast"],
            repetition=idx["repetition"],
            slice=idx["slice"],
        ),
        data=data,
        center_sample=m["center_sample"],
        position=position,
        read_dir=read_dir,
        phase_dir=phase_dir,
        slice_dir=slice_dir,
        sample_time_us=sample_time_us,
        traj=traj,
    )


def _pose_frame(f: Fields) -> PoseFrame:
    lat = f.sub("latency")
    devices = tuple(
        DevicePose(
            id=d.integer("id", lo=0, hi=_U32),
            position_mm=d.floats("position_mm", n=3),
            plane_mm=d.floats("plane_mm", n=2),
            velocity_mm_s=d.floats("velocity_mm_s", n=3),
            score=d.number("score"),
            state=d.string("state", choices=DeviceState.ALL),
            position_sd_mm=d.floats("position_sd_mm", n=3, lo=0.0) if d.has("position_sd_mm") else None,
        )
        for d in f.subs("devices", max_items=limits.MAX_DEVICES)
    )
    return PoseFrame(
        measurement_uid=f.string("measurement_uid", max_chars=256),
        frame=f.integer("frame", lo=0, hi=_U32),
        plane=f.integer("plane", lo=0, hi=limits.MAX_PLANES - 1),
        acquisition_time_s=f.number("acquisition_time_s"),
        devices=devices,
        latency=Latency(
            last_line_received_ns=lat.integer("last_line_received_ns", lo=0, hi=_I64),
            published_ns=lat.integer("published_ns", lo=0, hi=_I64),
            processing_ms=lat.number("processing_ms", lo=0.0),
        ),
        stale=f.boolean("stale", default=False),
        bridged=f.boolean("bridged", default=False),
    )


def _image(f: Fields) -> Image:
    data = f.array("data", "<f4", ndim=2, max_elements=limits.MAX_IMAGE_PIXELS)
    if data.size == 0:
        raise ProtocolError("data.shape", f"empty image of shape {list(data.shape)}")
    return Image(
        measurement_uid=f.string("measurement_uid", max_chars=256),
        frame=f.integer("frame", lo=0, hi=_U32),
        plane=f.integer("plane", lo=0, hi=limits.MAX_PLANES - 1),
        kind=f.string("kind", choices=IMAGE_KINDS),
        data=data,
        pixel_spacing_mm=f.floats("pixel_spacing_mm", n=2, positive=True),
        geometry=_geometry(f.sub("geometry")),
    )


def _metrics(f: Fields) -> FrameMetrics:
    stage_ms = f.scalar_map("stage_ms")
    for k, x in stage_ms.items():
        if isinstance(x, bool) or not isinstance(x, int | float) or x < 0:
            raise ProtocolError(f"stage_ms.{k}", f"expected a non-negative number of ms, got {x!r}")
    return FrameMetrics(
        measurement_uid=f.string("measurement_uid", max_chars=256),
        frame=f.integer("frame", lo=0, hi=_U32),
        plane=f.integer("plane", lo=0, hi=limits.MAX_PLANES - 1),
        lines_expected=f.integer("lines_expected", lo=0, hi=_U32),
        lines_received=f.integer("lines_received", lo=0, hi=_U32),
        lines_missing=f.integer("lines_missing", lo=0, hi=_U32),
        lines_duplicate=f.integer("lines_duplicate", lo=0, hi=_U32),
        first_line_ns=f.integer("first_line_ns", lo=0, hi=_I64),
        last_line_ns=f.integer("last_line_ns", lo=0, hi=_I64),
        published_ns=f.integer("published_ns", lo=0, hi=_I64),
        stage_ms={k: float(x) for k, x in stage_ms.items()},
        queue_depth=f.integer("queue_depth", lo=0, hi=_U32),
        frames_dropped=f.integer("frames_dropped", lo=0, hi=_U64),
    )


def _event(f: Fields) -> Event:
    return Event(
        level=f.string("level", choices=Level.ALL),
        code=f.string("code", max_chars=64),
        message=f.string("message"),
        time_ns=f.integer("time_ns", lo=0, hi=_I64),
        context=f.scalar_map("context"),
    )


def _status(f: Fields) -> Status:
    counters = f.scalar_map("counters")
    for k, x in counters.items():
        if isinstance(x, bool) or not isinstance(x, int):
            raise ProtocolError(f"counters.{k}", f"expected an integer count, got {x!r}")
    return Status(
        server_version=f.string("server_version", max_chars=64),
        uptime_s=f.number("uptime_s", lo=0.0),
        config=f.tree("config"),
        counters=counters,
        sessions=tuple(s.as_tree() for s in f.subs("sessions", max_items=limits.MAX_MAP_ITEMS)),
    )


def _plane_request(f: Fields) -> PlaneRequest:
    return PlaneRequest(
        plane=f.integer("plane", lo=0, hi=limits.MAX_PLANES - 1),
        geometry=_geometry(f.sub("geometry")),
        source=f.string("source", max_chars=256),
        time_ns=f.integer("time_ns", lo=0, hi=_I64),
        reason=f.string("reason", max_chars=64, default=""),
        measurement_uid=f.string("measurement_uid", max_chars=256, default=""),
        frame=f.integer("frame", lo=-1, hi=_I64, default=-1),
        from_plane=f.integer("from_plane", lo=-1, hi=limits.MAX_PLANES - 1, default=-1),
    )


_DECODERS: dict[str, Callable[[Fields], Message]] = {
    "header": _header,
    "line": _line,
    "poses": _pose_frame,
    "image": _image,
    "metrics": _metrics,
    "event": _event,
    "status": _status,
    "plane_request": _plane_request,
}
