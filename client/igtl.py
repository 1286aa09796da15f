"""An OpenIGTLink server fed by Zenoh: tracked devices, images and events for 3D Slicer and other navigation tools.

The message classes are pyigtl's (header, CRC-64, TRANSFORM and IMAGE bodies). pyigtl has no STATUS class;
:class:`StatusMessage` adds it on pyigtl's ``MessageBase`` (only the STATUS body is packed here). pyigtl's own
``OpenIGTLinkServer`` serves one client from one shared queue, so the sockets and threads are ours: one accept
thread, one dispatcher thread that turns Zenoh samples into packed messages once, and per client a writer
thread with a bounded queue (oldest dropped, counted) and a reader thread for plane requests.

Coordinates: smarttrack's scanner coordinates are MRD/DICOM patient coordinates, **LPS** (x to the patient's
left, y posterior, z superior); Slicer's world is **RAS**. :func:`lps_to_ras` is the one conversion (x and y
change sign; it is its own inverse), used for positions, directions and plane requests alike.

The functional core (:func:`device_transform`, :func:`image_ijk_to_ras`, :func:`pose_messages`,
:func:`event_status`, :func:`plane_request_from_transform`, :class:`ScannerClock`) has no sockets and no Zenoh.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pyigtl
import pyigtl.messages as igtl_messages
import zenoh

from smarttrack.protocol import keys, limits
from smarttrack.protocol.codec import decode, encode
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import (
    DeviceState,
    Event,
    FrameMetrics,
    Image,
    Level,
    PlaneGeometry,
    PlaneRequest,
    PoseFrame,
)

__all__ = [
    "IgtlBridge",
    "ScannerClock",
    "StatusMessage",
    "device_name",
    "device_transform",
    "event_status",
    "image_ijk_to_ras",
    "image_message",
    "image_name",
    "lps_to_ras",
    "plane_request_from_transform",
    "pose_messages",
]

log = logging.getLogger(__name__)

DEFAULT_PORT = 18944  # OpenIGTLink's registered port, Slicer's default
EVENTS_DEVICE = "SmartTrack"  # device name of the STATUS messages that carry server events
IMAGE_NAMES = {"anatomical": "Anatomical", "pc": "PC"}
PLANE_PREFIX = "PLANE_"
HEADER_SIZE = igtl_messages.MessageBase.IGTL_HEADER_SIZE  # 58 bytes
MAX_INCOMING_BODY_BYTES = 16 << 20  # we take TRANSFORMs (48 bytes); more than a 2048^2 float image is garbage
ORTHONORMAL_TOLERANCE = 1e-3  # as the protocol's unit and orthogonal vectors
_FLIP = np.array([-1.0, -1.0, 1.0])


# ------------------------------------------------------------------------------------------ coordinates
def lps_to_ras(v: np.ndarray | tuple | list) -> np.ndarray:
    """LPS (MRD/DICOM patient, smarttrack's scanner xyz) to RAS (Slicer), or back: x and y change sign.

    Works on points and directions, shape ``(..., 3)``; applying it twice gives the input.
    """
    return np.asarray(v, dtype=np.float64) * _FLIP


def device_name(device_id: int) -> str:
    """The TRANSFORM name of a tracked device, ``Device<id>ToRAS`` (PLUS's ``<Tool>To<Reference>``)."""
    return f"Device{int(device_id)}ToRAS"


def image_name(kind: str, plane: int) -> str:
    """``Anatomical`` / ``PC`` for plane 0, ``Anatomical1`` / ``PC1`` ... for the other planes."""
    base = IMAGE_NAMES[kind]
    return base if plane == 0 else f"{base}{plane}"


def device_transform(position_mm: tuple | np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """The 4 x 4 DeviceToRAS matrix of a device at scanner (LPS) ``position_mm``.

    ``rotation`` is the device orientation in LPS (3 x 3, columns the device axes) when known; it becomes
    ``F R F`` in RAS (``F = diag(-1, -1, 1)``). Unknown: identity.
    """
    m = np.eye(4)
    m[:3, 3] = lps_to_ras(position_mm)
    if rotation is not None:
        f = np.diag(_FLIP)
        m[:3, :3] = f @ np.asarray(rotation, dtype=np.float64) @ f
    return m


def image_ijk_to_ras(image: Image, k_spacing_mm: float = 1.0) -> np.ndarray:
    """IJK -> RAS of an image: i along columns (read_dir), j along rows (phase_dir), k along slice_dir.

    Pixel ``(row, col)`` sits at ``position_mm + (col - nx // 2) * du * read_dir + (row - ny // 2) * dv *
    phase_dir``, the convention of the tracker's peak positions (``plane_mm``), so a device's TRANSFORM lands on
    its pixel. ``k_spacing_mm`` is the (display) thickness of the single slice; the Image carries none.
    """
    g = image.geometry
    ny, nx = image.data.shape
    du, dv = image.pixel_spacing_mm
    read, phase, slc = (lps_to_ras(d) for d in (g.read_dir, g.phase_dir, g.slice_dir))
    m = np.eye(4)
    m[:3, 0] = read * du
    m[:3, 1] = phase * dv
    m[:3, 2] = slc * k_spacing_mm
    m[:3, 3] = lps_to_ras(g.position_mm) - (nx // 2) * du * read - (ny // 2) * dv * phase
    return m


# ------------------------------------------------------------------------------------------ STATUS
class StatusCode:
    """OpenIGTLink STATUS codes (igtl_status.h) used here."""

    OK = 1
    UNKNOWN_ERROR = 2
    NOT_FOUND = 4
    OVERFLOW = 8
    CONFIG_ERROR = 10
    NOT_READY = 13


# Event code -> STATUS code; every other warning or error is UNKNOWN_ERROR.
EVENT_STATUS_CODES = {
    "track_lost": StatusCode.NOT_FOUND,
    "frame_dropped": StatusCode.OVERFLOW,
    "inbound_overflow": StatusCode.OVERFLOW,
    "configure_buffer_full": StatusCode.OVERFLOW,
    "configure_failed": StatusCode.CONFIG_ERROR,
    "session_failed": StatusCode.CONFIG_ERROR,
    "init_incomplete": StatusCode.NOT_READY,
    "waiting_for_header": StatusCode.NOT_READY,
}
SUBCODE_WARNING, SUBCODE_ERROR = 1, 2  # STATUS sub-code: the event's level


class StatusMessage(igtl_messages.MessageBase):
    """OpenIGTLink v2 STATUS: code (uint16), sub-code (int64), error name (20 bytes), NUL-terminated text.

    pyigtl packs the header and CRC; this class packs only the body, on pyigtl's MessageBase.
    """

    def __init__(
        self,
        code: int = StatusCode.OK,
        subcode: int = 0,
        error_name: str = "",
        status_string: str = "",
        timestamp: float | None = None,
        device_name: str | None = None,
    ):
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.code = int(code)
        self.subcode = int(subcode)
        self.error_name = error_name
        self.status_string = status_string
        self._valid_message = True

    def content_asstring(self) -> str:
        return f"Code: {self.code} Sub-code: {self.subcode} Error name: {self.error_name} Status: {self.status_string}"

    def _pack_content(self) -> bytes:
        name = self.error_name.encode("ascii", "replace")[:20]
        return (
            struct.pack("> H q 20s", self.code, self.subcode, name)
            + self.status_string.encode("utf-8", "replace")
            + b"\0"
        )

    def _unpack_content(self, content: bytes) -> None:
        self.code, self.subcode, name = struct.unpack("> H q 20s", content[:30])
        self.error_name = name.rstrip(b"\0").decode("ascii", "replace")
        self.status_string = content[30:].split(b"\0", 1)[0].decode("utf-8", "replace")


# pyigtl's receivers create messages from this table: with STATUS in it, pyigtl's client decodes our STATUS.
igtl_messages.message_type_to_class_constructor.setdefault("STATUS", StatusMessage)


def event_status(event: Event, timestamp_s: float) -> StatusMessage | None:
    """The STATUS of a server event of level warning or error (None for info events).

    Device name ``SmartTrack``; error name the event code (20 characters at most); sub-code 1 for a warning, 2
    for an error; the text ``"<level> <code>: <message>"`` with the context's device, frame and plane.
    """
    if event.level not in (Level.WARNING, Level.ERROR):
        return None
    where = ", ".join(f"{k} {event.context[k]}" for k in ("device", "frame", "plane") if k in event.context)
    text = f"{event.level} {event.code}: {event.message}" + (f" ({where})" if where else "")
    return StatusMessage(
        code=EVENT_STATUS_CODES.get(event.code, StatusCode.UNKNOWN_ERROR),
        subcode=SUBCODE_ERROR if event.level == Level.ERROR else SUBCODE_WARNING,
        error_name=event.code[:20],
        status_string=text,
        timestamp=timestamp_s,
        device_name=EVENTS_DEVICE,
    )


# ------------------------------------------------------------------------------------------ poses and images
class ScannerClock:
    """Unix time of a frame's acquisition from ``PoseFrame.acquisition_time_s`` (scanner clock).

    The scanner clock's offset to Unix time is estimated per measurement as the minimum over frames of
    (Unix time the frame's lines arrived - the frame's acquisition time): the arrival carries transport
    latency, never less, so the minimum is the best estimate. A frame's FrameMetrics gives the arrival of
    its mid-frame (the mean of its first and last line), which matches the PoseFrame's mid-frame acquisition
    time; until a frame's metrics arrived the PoseFrame's own last line is used, which runs late by up to half
    a frame duration (the estimate then improves, so the first timestamps may be up to half a frame late).
    Error: the smallest line transport latency seen (well under a millisecond on one host) plus the
    difference between the scanner's and this host's clock rates over the measurement.
    """

    def __init__(self, max_frames: int = 256):
        self._offset_s: dict[str, float] = {}
        self._acq_s: collections.OrderedDict[tuple, float] = collections.OrderedDict()
        self._max_frames = max_frames

    def _observe(self, uid: str, estimate_s: float) -> None:
        best = self._offset_s.get(uid)
        if best is None or estimate_s < best:
            if best is None and len(self._offset_s) >= 16:  # one entry per measurement; keep a few
                self._offset_s.pop(next(iter(self._offset_s)))
            self._offset_s[uid] = estimate_s

    def pose_time_s(self, pose: PoseFrame) -> float:
        """Unix time (s) of ``pose``'s acquisition, updating the offset estimate."""
        self._observe(pose.measurement_uid, pose.latency.last_line_received_ns * 1e-9 - pose.acquisition_time_s)
        self._acq_s[(pose.measurement_uid, pose.plane, pose.frame)] = pose.acquisition_time_s
        while len(self._acq_s) > self._max_frames:
            self._acq_s.popitem(last=False)
        return pose.acquisition_time_s + self._offset_s[pose.measurement_uid]

    def observe_metrics(self, metrics: FrameMetrics) -> None:
        acq = self._acq_s.get((metrics.measurement_uid, metrics.plane, metrics.frame))
        if acq is not None and metrics.first_line_ns > 0:
            self._observe(metrics.measurement_uid, (metrics.first_line_ns + metrics.last_line_ns) * 0.5e-9 - acq)

    def frame_time_s(self, uid: str, plane: int, frame: int) -> float | None:
        """Unix time of a frame whose pose was seen (for its images), else None."""
        acq = self._acq_s.get((uid, plane, frame))
        off = self._offset_s.get(uid)
        return None if acq is None or off is None else acq + off


def pose_messages(pose: PoseFrame, timestamp_s: float, lost: set[int]) -> list[igtl_messages.MessageBase]:
    """The messages of one PoseFrame: a TRANSFORM per device that is not lost, a STATUS per state change.

    A ``lost`` device gets no TRANSFORM (Slicer keeps showing its last position; the STATUS says it is stale):
    on the frame it becomes lost a STATUS ``Device<id>ToRAS`` with code NOT_FOUND, and when it is seen again
    a STATUS with code OK before its TRANSFORM resumes. ``coasting`` (predicted, not seen this frame) and
    ``reacquired`` devices are sent as tracked. ``lost`` holds the ids lost so far and is updated in place.
    """
    out: list[igtl_messages.MessageBase] = []
    for d in pose.devices:
        name = device_name(d.id)
        if d.state == DeviceState.LOST:
            if d.id not in lost:
                lost.add(d.id)
                out.append(
                    StatusMessage(
                        StatusCode.NOT_FOUND,
                        0,
                        "track_lost",
                        f"device {d.id} lost at frame {pose.frame} (plane {pose.plane}); its last TRANSFORM is stale",
                        timestamp_s,
                        name,
                    )
                )
            continue
        if d.id in lost:
            lost.discard(d.id)
            out.append(
                StatusMessage(
                    StatusCode.OK, 0, "", f"device {d.id} tracked again at frame {pose.frame}", timestamp_s, name
                )
            )
        out.append(pyigtl.TransformMessage(device_transform(d.position_mm), timestamp=timestamp_s, device_name=name))
    return out


def image_message(image: Image, timestamp_s: float, k_spacing_mm: float = 1.0) -> pyigtl.ImageMessage:
    """IMAGE ``Anatomical`` / ``PC`` (:func:`image_name`), float32, its IJK -> RAS from the plane geometry."""
    # pyigtl's image axes are (k, j, i): one slice of (rows, columns).
    return pyigtl.ImageMessage(
        np.ascontiguousarray(image.data[None], dtype=np.float32),
        ijk_to_world_matrix=image_ijk_to_ras(image, k_spacing_mm),
        world_coordinate_system="ras",
        timestamp=timestamp_s,
        device_name=image_name(image.kind, image.plane),
    )


# ------------------------------------------------------------------------------------------ plane requests
def plane_index(name: str) -> int | None:
    """The plane of a ``PLANE_<n>`` TRANSFORM name, or None for any other name."""
    if not name.startswith(PLANE_PREFIX) or not name[len(PLANE_PREFIX) :].isdigit():
        return None
    return int(name[len(PLANE_PREFIX) :])


def plane_request_from_transform(name: str, matrix: np.ndarray, source: str, time_ns: int) -> PlaneRequest:
    """A PlaneRequest from a ``PLANE_<n>`` TRANSFORM: columns read / phase / slice, translation the centre, RAS.

    Raises
    ------
    ValueError
        Naming what is wrong: not a plane name, a plane index beyond the protocol's planes, a non-finite
        matrix, columns that are not orthonormal (within 1e-3).
    """
    plane = plane_index(name)
    if plane is None:
        raise ValueError(f"{name!r} is not a plane request (PLANE_<n>)")
    if plane >= limits.MAX_PLANES:
        raise ValueError(f"{name}: plane index {plane} beyond the {limits.MAX_PLANES} planes of the protocol")
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: the matrix must be 4 x 4 and finite")
    r = m[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > ORTHONORMAL_TOLERANCE:
        raise ValueError(
            f"{name}: the rotation columns (read, phase, slice) are not orthonormal "
            f"(|R^T R - I| = {err:.3g} > {ORTHONORMAL_TOLERANCE})"
        )
    cols = [lps_to_ras(r[:, i]) for i in range(3)]
    cols = [c / np.linalg.norm(c) for c in cols]  # exactly unit after float32 transport
    geometry = PlaneGeometry(tuple(lps_to_ras(m[:3, 3]).tolist()), *(tuple(c.tolist()) for c in cols))
    return PlaneRequest(plane=plane, geometry=geometry, source=source[:256], time_ns=int(time_ns))


# ------------------------------------------------------------------------------------------ sockets
@dataclass
class BridgeCounters:
    """Everything the bridge counted; each fault has its own counter (and a log line)."""

    clients_connected: int = 0
    clients_disconnected: int = 0
    frames: int = 0
    transforms: int = 0
    statuses: int = 0
    images_sent: int = 0
    images_skipped_rate: int = 0
    messages_dropped_slow_client: int = 0
    undecodable_samples: int = 0
    garbage_connections: int = 0
    incoming_ignored: int = 0
    plane_requests: int = 0
    plane_requests_rejected: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


class GarbageError(ValueError):
    """What a client sent is not OpenIGTLink: the connection is closed."""


def _recv_exactly(sock: socket.socket, n: int) -> bytes | None:
    """``n`` bytes, or None when the peer closed the connection first."""
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 16))
        if not chunk:
            return None
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def read_message(sock: socket.socket) -> igtl_messages.MessageBase | tuple[str, str] | None:
    """One incoming message: a pyigtl message of a type pyigtl knows, ``(type, device_name)`` of another
    valid one, None at a clean end of stream; GarbageError for anything that is not OpenIGTLink."""
    header = _recv_exactly(sock, HEADER_SIZE)
    if header is None:
        return None
    (version,) = struct.unpack_from("> H", header, 0)
    if version not in (1, 2):
        raise GarbageError(f"header version {version} (OpenIGTLink has 1 and 2)")
    try:
        fields = igtl_messages.MessageBase.parse_header(header)
    except UnicodeDecodeError:
        raise GarbageError("message type or device name is not text") from None
    mtype = fields["message_type"]
    if not mtype or not all(33 <= ord(c) < 127 for c in mtype):
        raise GarbageError(f"message type {mtype!r} is not an OpenIGTLink type name")
    if fields["body_size"] > MAX_INCOMING_BODY_BYTES:
        raise GarbageError(f"{mtype} body of {fields['body_size']} bytes (at most {MAX_INCOMING_BODY_BYTES})")
    body = _recv_exactly(sock, fields["body_size"])
    if body is None:
        raise GarbageError(f"connection closed inside a {mtype} body")
    (crc,) = struct.unpack_from("> Q", header, 50)
    if igtl_messages.CRC64(body) != crc:
        raise GarbageError(f"{mtype} {fields['device_name']!r}: CRC-64 mismatch")
    msg = igtl_messages.MessageBase.create_message(mtype)
    if msg is None:
        return mtype, fields["device_name"]
    try:
        msg.unpack(fields, body)
    except (struct.error, ValueError, IndexError, NotImplementedError) as exc:
        raise GarbageError(f"{mtype} {fields['device_name']!r}: body does not unpack ({exc})") from None
    return msg


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    peer: str
    queue_size: int
    items: collections.deque = field(default_factory=collections.deque)
    cond: threading.Condition = field(default_factory=threading.Condition)
    closed: bool = False
    sending: bool = False  # the writer is inside sendall (outside the lock): a direct send would interleave
    n_dropped: int = 0


class IgtlBridge:
    """OpenIGTLink server on ``host:port`` fed by ``<prefix>/<scanner>/{poses,images/*,events,metrics}``.

    Parameters
    ----------
    session : zenoh.Session
    prefix, scanner : str
        The one scanner namespace served (plane requests go to ``<prefix>/<scanner>/plane_request``).
    host, port : str, int
        Where to listen (port 0: any free port, see :attr:`port`).
    image_rate_hz : float
        At most this many IMAGE messages per second per image name; 0 sends none.
    send_pc : bool
        Also send the phase-correlation image as ``PC``.
    queue_size : int
        Per-client queue of packed messages (a frame's TRANSFORMs travel as one); when full the oldest goes.
    k_spacing_mm : float
        Slice spacing given to the single-slice IMAGE (display thickness in Slicer).
    """

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str = keys.DEFAULT_PREFIX,
        scanner: str = keys.DEFAULT_SCANNER,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        image_rate_hz: float = 5.0,
        send_pc: bool = False,
        queue_size: int = 64,
        k_spacing_mm: float = 1.0,
    ):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if not image_rate_hz >= 0:
            raise ValueError(f"image_rate_hz must be >= 0, got {image_rate_hz}")
        self.keys = keys.ScannerKeys(prefix, scanner)
        self.image_rate_hz = image_rate_hz
        self.send_pc = send_pc
        self.queue_size = queue_size
        self.k_spacing_mm = k_spacing_mm
        self.counters = BridgeCounters()
        self.clock = ScannerClock()
        # Bridge latency, Zenoh pose received -> its TRANSFORMs written to a client socket (ns), per write.
        self.latencies_ns: collections.deque[int] = collections.deque(maxlen=100_000)
        self._lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._clients: list[_Client] = []
        self._lost: dict[str, set[int]] = {}
        self._image_sent_s: dict[str, float] = {}
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.settimeout(0.2)
        self.host, self.port = self._listener.getsockname()[:2]
        self._plane_pub = session.declare_publisher(
            self.keys.plane_request,
            encoding=keys.ENCODING,
            reliability=zenoh.Reliability.RELIABLE,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            express=True,
        )
        topics = {
            "poses": (self.keys.poses, PoseFrame),
            "events": (self.keys.events, Event),
            "metrics": (self.keys.metrics, FrameMetrics),
            "images": (f"{self.keys.prefix}/{scanner}/images/*", Image),
        }
        self._subs = [
            session.declare_subscriber(key, self._on_sample(topic, expect)) for topic, (key, expect) in topics.items()
        ]
        self._threads = [
            threading.Thread(target=self._accept_loop, name="igtl-accept", daemon=True),
            threading.Thread(target=self._dispatch_loop, name="igtl-dispatch", daemon=True),
        ]
        for t in self._threads:
            t.start()

    # ---- Zenoh side: the callback only stamps and queues
    def _on_sample(self, topic: str, expect: type):
        if topic == "poses":
            # Poses are handled in the callback: decode, pack and non-blocking writes (nothing here waits on a
            # client), because a hand-over to another thread costs milliseconds on a loaded host.
            def on_pose(sample: zenoh.Sample) -> None:
                self._handle(time.perf_counter_ns(), topic, expect, sample.payload.to_bytes())

            return on_pose

        def on_sample(sample: zenoh.Sample) -> None:
            self._inbox.put((time.perf_counter_ns(), topic, expect, sample.payload.to_bytes()))

        return on_sample

    def _handle(self, received_ns: int, topic: str, expect: type, payload: bytes) -> None:
        try:
            message = decode(payload, expect)
        except ProtocolError as exc:
            self.counters.undecodable_samples += 1
            log.warning("igtl: a %s sample does not decode, skipped: %s", topic, exc)
            return
        try:
            if isinstance(message, Image):
                self._dispatch_image(message)  # packing an image must not hold up a pose: outside the lock
            else:
                with self._state_lock:  # the pose callback and the dispatcher share the clock and the lost sets
                    self._dispatch(message, received_ns)
        except Exception:  # a bug must not end the bridge: say so and go on with the next sample
            log.exception("igtl: handling a %s message failed", topic)

    def _dispatch_loop(self) -> None:
        while not self._stop.is_set():
            try:
                item = self._inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            self._handle(*item)

    def _dispatch(self, message, received_ns: int) -> None:
        if isinstance(message, PoseFrame):
            ts = self.clock.pose_time_s(message)
            lost = self._lost.setdefault(message.measurement_uid, set())
            if len(self._lost) > 16:
                self._lost.pop(next(iter(self._lost)))
            msgs = pose_messages(message, ts, lost)
            self.counters.frames += 1
            for m in msgs:
                if isinstance(m, StatusMessage):
                    self.counters.statuses += 1
                else:
                    self.counters.transforms += 1
            if msgs:
                self._broadcast(b"".join(m.pack() for m in msgs), received_ns)
        elif isinstance(message, FrameMetrics):
            self.clock.observe_metrics(message)
        elif isinstance(message, Event):
            status = event_status(message, message.time_ns * 1e-9)
            if status is not None:
                self.counters.statuses += 1
                self._broadcast(status.pack(), None)

    def _dispatch_image(self, image: Image) -> None:
        if self.image_rate_hz == 0 or (image.kind == "pc" and not self.send_pc):
            return
        name = image_name(image.kind, image.plane)
        now = time.monotonic()
        if now - self._image_sent_s.get(name, -math.inf) < 1.0 / self.image_rate_hz:
            self.counters.images_skipped_rate += 1
            return
        self._image_sent_s[name] = now
        with self._state_lock:
            ts = self.clock.frame_time_s(image.measurement_uid, image.plane, image.frame) or time.time()
        self.counters.images_sent += 1
        self._broadcast(image_message(image, ts, self.k_spacing_mm).pack(), None)

    def _broadcast(self, data: bytes, received_ns: int | None) -> None:
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            with c.cond:
                # Full: the oldest whole message goes (one whose start is on the wire already must finish).
                oldest = 1 if c.items and c.items[0][2] else 0
                if len(c.items) >= c.queue_size and oldest < len(c.items):
                    del c.items[oldest]
                    c.n_dropped += 1
                    self.counters.messages_dropped_slow_client += 1
                    if c.n_dropped in (1, 10, 100, 1000) or c.n_dropped % 10000 == 0:
                        log.warning("igtl client %s is not reading: %d messages dropped so far", c.peer, c.n_dropped)
                if not c.items and not c.sending and not c.closed:
                    # Nothing queued: write now without blocking (the common case; saves the writer's wake-up).
                    try:
                        n = c.sock.send(data, socket.MSG_DONTWAIT)
                    except BlockingIOError:
                        n = 0
                    except OSError:
                        n = 0  # the writer meets the same error on its next send and disconnects the client
                    if n == len(data):
                        if received_ns is not None:
                            self.latencies_ns.append(time.perf_counter_ns() - received_ns)
                        continue
                    if n:
                        c.items.append((memoryview(data)[n:], received_ns, True))  # the writer sends the rest
                        c.cond.notify()
                        continue
                c.items.append((data, received_ns, False))
                c.cond.notify()

    # ---- socket side
    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # the listener was closed
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a TRANSFORM must not wait for Nagle
            client = _Client(sock, f"{addr[0]}:{addr[1]}", self.queue_size)
            with self._lock:
                self._clients.append(client)
            self.counters.clients_connected += 1
            log.info("igtl client %s connected (%d now)", client.peer, self.n_clients)
            threading.Thread(
                target=self._write_loop, args=(client,), name=f"igtl-write-{client.peer}", daemon=True
            ).start()
            threading.Thread(
                target=self._read_loop, args=(client,), name=f"igtl-read-{client.peer}", daemon=True
            ).start()

    def _write_loop(self, c: _Client) -> None:
        while True:
            with c.cond:
                while not c.items and not c.closed:
                    c.cond.wait()
                if c.closed:
                    return
                data, received_ns, _ = c.items.popleft()
                c.sending = True
            try:
                c.sock.sendall(data)
            except OSError as exc:
                if not c.closed:
                    self.counters.send_errors += 1
                    log.info("igtl client %s: send failed (%s), disconnecting", c.peer, exc)
                self._drop(c)
                return
            finally:
                with c.cond:
                    c.sending = False
            if received_ns is not None:
                self.latencies_ns.append(time.perf_counter_ns() - received_ns)

    def _read_loop(self, c: _Client) -> None:
        try:
            while not c.closed:
                msg = read_message(c.sock)
                if msg is None:
                    break
                self._handle_incoming(c, msg)
        except GarbageError as exc:
            self.counters.garbage_connections += 1
            log.warning("igtl client %s sent something that is not OpenIGTLink, closing it: %s", c.peer, exc)
        except OSError as exc:
            if not c.closed:
                log.info("igtl client %s: receive failed (%s)", c.peer, exc)
        self._drop(c)

    def _handle_incoming(self, c: _Client, msg) -> None:
        if isinstance(msg, pyigtl.TransformMessage) and plane_index(msg.device_name) is not None:
            source = f"igtl {c.peer} {msg.device_name}"
            try:
                request = plane_request_from_transform(msg.device_name, msg.matrix, source, time.time_ns())
                payload = encode(request)
            except (ValueError, ProtocolError) as exc:
                self.counters.plane_requests_rejected += 1
                log.warning("igtl client %s: plane request refused: %s", c.peer, exc)
                reply = StatusMessage(
                    StatusCode.CONFIG_ERROR, 0, "plane_request", f"refused: {exc}", device_name=msg.device_name[:20]
                )
                with c.cond:
                    c.items.append((reply.pack(), None, False))
                    c.cond.notify()
                return
            self._plane_pub.put(payload)
            self.counters.plane_requests += 1
            log.info("igtl client %s: plane request for plane %d published", c.peer, request.plane)
            return
        name = msg.device_name if isinstance(msg, igtl_messages.MessageBase) else msg[1]
        mtype = msg.message_type if isinstance(msg, igtl_messages.MessageBase) else msg[0]
        self.counters.incoming_ignored += 1
        log.debug("igtl client %s: %s %r ignored", c.peer, mtype, name)

    def _drop(self, c: _Client) -> None:
        with self._lock:
            if c not in self._clients:
                return
            self._clients.remove(c)
        with c.cond:
            c.closed = True
            c.items.clear()
            c.cond.notify_all()
        try:
            c.sock.shutdown(socket.SHUT_RDWR)  # unblocks a writer stuck in sendall and the reader's recv
        except OSError:
            pass
        c.sock.close()
        self.counters.clients_disconnected += 1
        log.info("igtl client %s disconnected (%d messages dropped while it was slow)", c.peer, c.n_dropped)

    def close(self) -> None:
        """Stop listening, disconnect every client, undeclare the Zenoh side."""
        self._stop.set()
        self._listener.close()
        for sub in self._subs:
            sub.undeclare()
        self._plane_pub.undeclare()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            self._drop(c)
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self) -> IgtlBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
