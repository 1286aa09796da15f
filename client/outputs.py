"""Receiving the server's outputs: poses, metrics, events and images of one or all scanners.

The Zenoh callbacks only stamp the receive time, decode and append to a lock-protected list; readers
(the watch table, the recorder, the soak report) take what has arrived with :meth:`OutputCollector.take`.
Nothing here calls Zenoh from inside a callback.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import zenoh

from smarttrack.protocol import keys
from smarttrack.protocol.codec import decode
from smarttrack.protocol.messages import Event, FrameMetrics, Image, PoseFrame

TOPIC_TYPES = {"poses": PoseFrame, "metrics": FrameMetrics, "events": Event, "images": Image}


@dataclass(frozen=True, eq=False)
class Received:
    """One decoded output message and when it arrived (``time.time_ns()`` of this host)."""

    scanner: str
    topic: str
    message: Any
    received_ns: int


class OutputCollector:
    """Subscribes to the given topics of ``<prefix>/<scanner>/...`` and keeps what arrives.

    Parameters
    ----------
    session : zenoh.Session
    prefix, scanner : str
        Namespace; ``scanner="*"`` for every scanner.
    topics : tuple of str
        Any of ``poses``, ``metrics``, ``events``, ``images``.
    keep_images : bool
        Images are large; without this they are counted but not kept.
    """

    def __init__(
        self,
        session: zenoh.Session,
        prefix: str = keys.DEFAULT_PREFIX,
        scanner: str = "*",
        topics: tuple[str, ...] = ("poses", "metrics", "events"),
        keep_images: bool = True,
    ):
        unknown = set(topics) - set(TOPIC_TYPES)
        if unknown:
            raise ValueError(f"unknown output topics {sorted(unknown)}; choose from {sorted(TOPIC_TYPES)}")
        self.prefix = prefix
        self.keep_images = keep_images
        self._lock = threading.Lock()
        self._new: list[Received] = []
        self.counts: dict[str, int] = {t: 0 for t in topics}
        self.n_undecodable = 0
        self._subs = [session.declare_subscriber(keys.selector(t, prefix, scanner), self._callback(t)) for t in topics]

    def _callback(self, topic: str):
        expect = TOPIC_TYPES[topic]

        def on_sample(sample: zenoh.Sample) -> None:
            received_ns = time.time_ns()
            try:
                scanner = keys.parse(str(sample.key_expr), self.prefix)[0]
                message = decode(sample.payload.to_bytes(), expect)
            except ValueError:  # ProtocolError is a ValueError
                with self._lock:
                    self.n_undecodable += 1
                return
            with self._lock:
                self.counts[topic] += 1
                if topic != "images" or self.keep_images:
                    self._new.append(Received(scanner, topic, message, received_ns))

        return on_sample

    def take(self) -> list[Received]:
        """Everything received since the last call, in arrival order."""
        with self._lock:
            out, self._new = self._new, []
        return out

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs.clear()
