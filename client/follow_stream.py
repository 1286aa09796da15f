"""``smart-client stream --follow``: a simulated scanner that honours the plane requests it receives.

The scenario is simulated as it streams (the plane of a frame is known only when the frame starts), and a
subscriber on ``<prefix>/<scanner>/plane_request`` hands every request to the simulator, which applies it from
the next frame on after ``latency_frames`` more, as a scanner applies a new slice position (a frame is never
acquired in two places). A request for another measurement, a malformed one, or one the simulator refuses (a
rotation, a plane it does not have) is counted and logged, never applied. The truth records the plane every
frame was acquired in (``--truth``).

The Zenoh callback only decodes and queues (it must not block); the streaming thread applies the queue
between lines.
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Iterator
from dataclasses import dataclass

from smarttrack.protocol.codec import decode
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import PlaneRequest, ReadoutLine

log = logging.getLogger(__name__)

__all__ = ["PlaneRequestInbox", "following_lines"]


@dataclass
class InboxCounts:
    received: int = 0
    applied: int = 0
    refused: int = 0  # the simulator (the scanner) does not honour it: a rotation, an unknown plane
    foreign: int = 0  # computed from another measurement's frames
    malformed: int = 0


class PlaneRequestInbox:
    """Plane requests from the Zenoh callback thread, waiting for the streaming thread.

    Parameters
    ----------
    measurement_uid : str
        The measurement being streamed; a request that names another one is not applied (a request that
        names none, as the OpenIGTLink bridge sends, is).
    """

    def __init__(self, measurement_uid: str):
        self.measurement_uid = measurement_uid
        self.counts = InboxCounts()
        self._queue: queue.SimpleQueue[PlaneRequest] = queue.SimpleQueue()

    def on_sample(self, sample) -> None:
        """Zenoh subscriber callback: decode and queue, nothing else."""
        self.on_payload(sample.payload.to_bytes())

    def on_payload(self, payload: bytes) -> None:
        """Decode one encoded PlaneRequest and queue it (a malformed one is counted and logged)."""
        try:
            request = decode(payload, PlaneRequest)
        except ProtocolError as exc:
            self.counts.malformed += 1
            log.warning("malformed plane request: %s", exc)
            return
        self.put(request)

    def put(self, request: PlaneRequest) -> None:
        self.counts.received += 1
        self._queue.put(request)

    def apply(self, simulator, latency_frames: int) -> None:
        """Hand every queued request to ``simulator`` (:meth:`StreamSimulator.request_plane`)."""
        while True:
            try:
                q = self._queue.get_nowait()
            except queue.Empty:
                return
            if q.measurement_uid and q.measurement_uid != self.measurement_uid:
                self.counts.foreign += 1
                log.warning(
                    "plane request for measurement %s ignored (streaming %s)", q.measurement_uid, self.measurement_uid
                )
                continue
            if simulator.request_plane(q.plane, q.geometry, latency_frames):
                self.counts.applied += 1
                log.info("plane %d to %s (%s, %s)", q.plane, q.geometry.position_mm, q.reason or "-", q.source)
            else:
                self.counts.refused += 1
                log.warning(
                    "plane request refused (a rotation or an unknown plane): plane %d from %s", q.plane, q.source
                )


def following_lines(scenario, inbox: PlaneRequestInbox, latency_frames: int) -> Iterator[tuple[float, ReadoutLine]]:
    """The scenario's lines, simulated as they go, applying the inbox's requests between lines."""
    sim = scenario.simulator
    for t_s, line in scenario.lines():
        inbox.apply(sim, latency_frames)
        yield t_s, line
