"""Publishers of one scanner namespace, with the QoS that keeps one slow consumer from stalling the others.

Zenoh applies congestion control *per transport*: one put goes into the transmit queue of every
subscriber's transport in turn. With BLOCK, a subscriber that stops reading (a callback that blocks, a
FIFO never drained, a stopped process, a dead link) fills its queue, and the next put waits for it, up to
``congestion_control/block/wait_before_close`` (5 s), for *every* subscriber: measured with
``smart-client bench-fanout``, poses stopped for 5 s and frames were lost (server/README.md). With DROP the
put waits at most ``congestion_control/drop/wait_before_drop`` (1 ms) for that one full queue and drops the
message *for that transport only*; every healthy subscriber still gets it. So:

- poses: DROP, ``express`` (no batching delay), REAL_TIME priority, reliable: small, latency-critical; only
  a subscriber that does not read misses one, and that is detected and counted (:mod:`.consumers`).
- metrics: DROP, DATA, ``express``: one small message per frame, published on the worker after the pose.
- events: DROP, DATA, ``express``: published by the dispatcher, which must never wait for a client.
- images: DROP, DATA_LOW, previews. They are handed to their own thread through a latest-wins slot per
  kind, so an image put (fragmented, up to ``max_wait_before_drop_fragments`` = 50 ms per full transport)
  never delays the next frame's pose; an image replaced before it went out is counted.

- poses first: while a worker of the scanner processes a frame (its pose is on its way), the image and
  plane-request threads wait before their next put, at most :data:`POSE_FIRST_MAX_DEFER_S`: under a burst
  their encoding and fragmented puts would otherwise compete with the worker for the interpreter and the
  link. Every put that waited is counted (``output_deferred.<kind>``), and one that gave up waiting
  (``output_defer_timeouts.<kind>``).

- plane requests (``plane_request``, from a chain's ``plane_follow`` stage): RELIABLE, BLOCK, ``express``,
  INTERACTIVE_HIGH, as protocol/README.md documents for that key: a command must not be lost. They go out
  from a thread of their own with a latest-wins slot per plane (a consumer takes the latest per plane), so a
  subscriber that does not read can hold back requests, never a pose. A stale frame's requests are withheld
  (counted in ``plane_requests_withheld_stale``): moving a plane to where the device was is worse than not.

Every put is timed: one slower than :data:`SLOW_PUT_MS` met a full queue (DROP waits ``wait_before_drop``
for it), so some subscriber missed it; those puts are counted per output kind
(``output_puts_slow.<kind>``), and :class:`~smarttrack.server.consumers.ConsumerMonitor` names the
subscriber whose link is not draining.

Publishers are declared once per scanner, when its first header arrives (before the first frame). The
first large puts through a *new transport* pay for its set-up (measured on loopback: 5-10 ms for each of the
first two or three 24-256 KB puts, then < 1 ms); with images on their own thread that no longer touches
the pose path.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from smarttrack.pipelines.frame import Frame
from smarttrack.pipelines.result import STALE_AFTER_MS, is_stale, pose_frame
from smarttrack.protocol.codec import encode
from smarttrack.protocol.keys import ENCODING, ScannerKeys
from smarttrack.protocol.messages import Event, Image, PlaneRequest

from .metrics import Counters, frame_metrics
from .worker import Processed

log = logging.getLogger(__name__)

# A put into a full transport queue waits ``wait_before_drop`` (Zenoh default 1 ms) before it drops; an
# unhindered put of a pose takes ~0.05 ms on loopback. Between the two, and under the 1 ms so that the
# default wait is seen even when the clock rounds down.
SLOW_PUT_MS = 0.8
OUTPUT_KINDS = ("poses", "metrics", "events", "images")  # the DROP outputs a slow consumer misses
# How long an image or plane request waits for a pose on its way: one frame period of the paper protocol,
# so that under a sustained burst (a worker always busy) previews still go out, ten a second.
POSE_FIRST_MAX_DEFER_S = 0.1


class ScannerPublishers:
    """The declared publishers of ``<prefix>/<scanner>/{poses,images/*,metrics,events}``.

    Parameters
    ----------
    session : zenoh.Session
        The server's session.
    keys : ScannerKeys
        The scanner namespace.
    counters : Counters, optional
        Where puts are counted: ``output_puts.<kind>``, ``output_puts_slow.<kind>`` (met a full queue: some
        subscriber missed it), ``images_superseded`` (replaced by a newer image before it went out).
    """

    def __init__(self, session: zenoh.Session, keys: ScannerKeys, counters: Counters | None = None):
        self.keys = keys
        self._session = session
        self.counters = counters if counters is not None else Counters()
        drop = zenoh.CongestionControl.DROP
        self.poses = session.declare_publisher(
            keys.poses,
            encoding=ENCODING,
            congestion_control=drop,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.metrics = session.declare_publisher(
            keys.metrics, encoding=ENCODING, congestion_control=drop, priority=zenoh.Priority.DATA, express=True
        )
        self.events = session.declare_publisher(
            keys.events, encoding=ENCODING, congestion_control=drop, priority=zenoh.Priority.DATA, express=True
        )
        self.plane_requests = session.declare_publisher(
            keys.plane_request,
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            express=True,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._images: dict[str, zenoh.Publisher] = {}
        self._images_lock = threading.Lock()
        self._image_thread = ImageThread(self, f"images-{keys.scanner}")
        self._request_thread = RequestThread(self, f"plane-requests-{keys.scanner}")
        self.last_publish_ms = 0.0  # the worker's time in publish_frame for the last frame
        self._busy_cond = threading.Condition()
        self._busy_workers = 0  # workers of this scanner processing a frame (two while a header is bridged)
        self.max_defer_s = POSE_FIRST_MAX_DEFER_S  # how long an image or request waits for a pose

    def pose_pending(self, busy: bool) -> None:
        """A worker of this scanner starts (True) or ends (False) processing a frame (Worker ``on_busy``)."""
        with self._busy_cond:
            self._busy_workers = max(0, self._busy_workers + (1 if busy else -1))
            if not self._busy_workers:
                self._busy_cond.notify_all()

    def wait_for_poses(self, kind: str) -> None:
        """Before a put of ``kind`` off the pose path: wait while a pose is on its way, at most
        ``max_defer_s``."""
        with self._busy_cond:
            if not self._busy_workers:
                return
            self.counters.add(f"output_deferred.{kind}")
            if not self._busy_cond.wait_for(lambda: not self._busy_workers, timeout=self.max_defer_s):
                self.counters.add(f"output_defer_timeouts.{kind}")

    def image_publisher(self, kind: str) -> zenoh.Publisher:
        with self._images_lock:
            pub = self._images.get(kind)
            if pub is None:
                pub = self._session.declare_publisher(
                    self.keys.images(kind),
                    encoding=ENCODING,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.DATA_LOW,
                )
                self._images[kind] = pub
            return pub

    def _put(self, kind: str, pub: zenoh.Publisher, payload: bytes) -> float:
        """Put and count; return the put's duration in ms."""
        t0 = time.perf_counter_ns()
        pub.put(payload)
        put_ms = (time.perf_counter_ns() - t0) / 1e6
        self.counters.add(f"output_puts.{kind}")
        if put_ms >= SLOW_PUT_MS:
            self.counters.add(f"output_puts_slow.{kind}")
        return put_ms

    def publish_frame(self, p: Processed[Frame]) -> int:
        """Publish the poses of one processed frame and hand its plane requests on, then complete the frame
        (``p.complete()``: its images, made after the poses) and publish its metrics and hand its images to
        the image thread; return the pose's published_ns."""
        t0 = time.perf_counter_ns()
        frame: Frame = p.item
        result: Any = p.result
        published_ns = time.time_ns()
        self._put(
            "poses",
            self.poses,
            encode(
                pose_frame(frame, result, published_ns, processing_ms=p.processing_ms, stale_after_ms=STALE_AFTER_MS)
            ),
        )
        requests = getattr(result, "plane_requests", ())
        if requests and is_stale(frame.last_line_ns, published_ns, STALE_AFTER_MS):
            self.counters.add("plane_requests_withheld_stale", len(requests))
        else:
            for request in requests:
                self._request_thread.offer(request)
        result = p.complete()
        stage_ms = dict(result.stage_ms)
        stage_ms["queue_wait"] = p.queue_wait_ms
        self._put(
            "metrics", self.metrics, encode(frame_metrics(frame, stage_ms, published_ns, p.depth_behind, p.n_dropped))
        )
        for image in result.images:
            self._image_thread.offer(image)
        self.last_publish_ms = (time.perf_counter_ns() - t0) / 1e6
        return published_ns

    def publish_image(self, image: Image) -> None:
        """Encode and put one image now (on the calling thread)."""
        self._put("images", self.image_publisher(image.kind), encode(image))

    def publish_plane_request(self, request: PlaneRequest) -> None:
        """Encode and put one plane request now (on the calling thread)."""
        self._put("plane_request", self.plane_requests, encode(request))

    def flush_plane_requests(self, timeout_s: float = 2.0) -> bool:
        """Wait until the request thread has put every request offered so far; False on timeout."""
        return self._request_thread.flush(timeout_s)

    def publish_event(self, event: Event) -> None:
        self._put("events", self.events, encode(event))

    def flush_images(self, timeout_s: float = 2.0) -> bool:
        """Wait until the image thread has put every image offered so far; False on timeout."""
        return self._image_thread.flush(timeout_s)

    def undeclare(self) -> None:
        self._image_thread.close()
        self._request_thread.close()
        with self._images_lock:
            images = list(self._images.values())
            self._images.clear()
        for pub in [self.poses, self.metrics, self.events, self.plane_requests, *images]:
            pub.undeclare()


class ImageThread:
    """Puts images of one scanner from its own thread; one waiting slot per image kind, latest wins.

    The worker only drops an image into its kind's slot and goes on to the next frame. If the slot still
    holds an image that has not gone out (the image puts are slower than the frames: a full queue), the old
    one is replaced and counted in ``images_superseded``: a preview is only worth its latest frame.
    """

    superseded_counter = "images_superseded"
    failed_counter = "images_failed"
    kind = "images"

    def __init__(self, publishers: ScannerPublishers, name: str):
        self._pubs = publishers
        self._cond = threading.Condition()
        self._slots: dict[Any, Any] = {}
        self._busy = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _slot(self, item: Image) -> str:
        return item.kind

    def _deliver(self, item: Image) -> None:
        self._pubs.publish_image(item)

    def offer(self, image: Image) -> None:
        with self._cond:
            if self._closed:
                return
            slot = self._slot(image)
            if slot in self._slots:
                self._pubs.counters.add(self.superseded_counter)
            self._slots[slot] = image
            self._cond.notify_all()

    def flush(self, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: not self._slots and not self._busy, timeout=timeout_s)

    def close(self, timeout_s: float = 2.0) -> None:
        """Put what is waiting (bounded by ``timeout_s``), then end the thread."""
        self.flush(timeout_s)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._slots or self._closed)
                if not self._slots:
                    return
            # Poses first; the slot is taken after the wait, so that what goes out is the latest.
            self._pubs.wait_for_poses(self.kind)
            with self._cond:
                if not self._slots:
                    continue
                kind = next(iter(self._slots))
                image = self._slots.pop(kind)
                self._busy = True
            try:
                self._deliver(image)
            except Exception:  # a failed put must not end the thread; it is counted
                self._pubs.counters.add(self.failed_counter)
                log.exception("publishing %s %s failed", type(image).__name__, kind)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()


class RequestThread(ImageThread):
    """Puts the plane requests of one scanner from its own thread, one waiting slot per plane, latest wins:
    a request replaced before it went out is counted in ``plane_requests_superseded`` (the newer one holds
    the newer tip position)."""

    superseded_counter = "plane_requests_superseded"
    failed_counter = "plane_requests_failed"
    kind = "plane_request"

    def _slot(self, item: PlaneRequest) -> int:  # type: ignore[override]
        return item.plane

    def _deliver(self, item: PlaneRequest) -> None:  # type: ignore[override]
        self._pubs.publish_plane_request(item)
