"""Publishers of one scanner namespace, with the QoS each kind of output needs.

- poses: ``express`` (no batching delay), REAL_TIME priority, BLOCK: small and latency-critical, and a
  navigation client must not silently miss one.
- metrics and events: DATA priority, BLOCK, ``express``: small, one per frame.
- images: BLOCK at DATA_LOW priority: 100+ KB messages are fragmented, and with DROP a fragment that meets
  a full queue makes the whole image vanish without a trace. They go out *after* the pose of their frame,
  so a slow image never delays a pose.

BLOCK means a subscriber that stops reading stalls this publisher until Zenoh closes that subscriber's
transport (5 s by default); the scanner-facing side is unaffected.

Publishers are declared once per scanner, when its first header arrives (before the first frame). The
first large puts through a *new transport* pay for its set-up (measured on loopback: 5-10 ms for each of the
first two or three 24-256 KB puts, then < 1 ms); that cost is per subscriber connection, not per publisher,
so the server cannot pre-pay it for clients that have not connected yet. Images go after the pose, so only
a new subscriber's first images see it.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import zenoh

from smarttrack.pipelines.frame import Frame
from smarttrack.pipelines.result import STALE_AFTER_MS, pose_frame
from smarttrack.protocol.codec import encode
from smarttrack.protocol.keys import ENCODING, ScannerKeys
from smarttrack.protocol.messages import Event, Image

from .metrics import frame_metrics
from .worker import Processed

log = logging.getLogger(__name__)


class ScannerPublishers:
    """The declared publishers of ``<prefix>/<scanner>/{poses,images/*,metrics,events}``.

    Parameters
    ----------
    session : zenoh.Session
        The server's session.
    keys : ScannerKeys
        The scanner namespace.
    """

    def __init__(self, session: zenoh.Session, keys: ScannerKeys):
        self.keys = keys
        self._session = session
        cc = zenoh.CongestionControl.BLOCK
        self.poses = session.declare_publisher(keys.poses, encoding=ENCODING, congestion_control=cc,
                                               priority=zenoh.Priority.REAL_TIME, express=True,
                                               reliability=zenoh.Reliability.RELIABLE)
        self.metrics = session.declare_publisher(keys.metrics, encoding=ENCODING, congestion_control=cc,
                                                 priority=zenoh.Priority.DATA, express=True)
        self.events = session.declare_publisher(keys.events, encoding=ENCODING, congestion_control=cc,
                                                priority=zenoh.Priority.DATA, express=True)
        self._images: dict[str, zenoh.Publisher] = {}

    def image_publisher(self, kind: str) -> zenoh.Publisher:
        pub = self._images.get(kind)
        if pub is None:
            pub = self._session.declare_publisher(self.keys.images(kind), encoding=ENCODING,
                                                  congestion_control=zenoh.CongestionControl.BLOCK,
                                                  priority=zenoh.Priority.DATA_LOW)
            self._images[kind] = pub
        return pub

    def publish_frame(self, p: Processed[Frame]) -> int:
        """Publish pose, metrics and images of one processed frame; return the pose's published_ns."""
        frame: Frame = p.item
        result: Any = p.result
        published_ns = time.time_ns()
        self.poses.put(encode(pose_frame(frame, result, published_ns, processing_ms=p.processing_ms,
                                          stale_after_ms=STALE_AFTER_MS)))
        stage_ms = dict(result.stage_ms)
        stage_ms["queue_wait"] = p.queue_wait_ms
        self.metrics.put(encode(frame_metrics(frame, stage_ms, published_ns, p.depth_behind, p.n_dropped)))
        for image in result.images:
            self.publish_image(image)
        return published_ns

    def publish_image(self, image: Image) -> None:
        self.image_publisher(image.kind).put(encode(image))

    def publish_event(self, event: Event) -> None:
        self.events.put(encode(event))

    def undeclare(self) -> None:
        for pub in [self.poses, self.metrics, self.events, *self._images.values()]:
            pub.undeclare()
        self._images.clear()
