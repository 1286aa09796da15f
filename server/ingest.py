"""Ingest: what the Zenoh callbacks do with a sample on ``<prefix>/<scanner>/lines`` or ``.../header``.

The callback runs on a Zenoh-owned thread, so it only decodes, validates and hands over: the message goes
into a FIFO that the dispatcher thread drains, bounded in messages and in MiB of payload (a hundred valid
16 MiB lines would fit a bound in messages only). It never blocks (a full FIFO counts the sample as
``inbound_overflow`` and raises an Event naming the bound instead of stalling Zenoh) and never calls the
Zenoh API.
Undecodable samples are counted per scanner and reported as rate-limited Events.
"""

from __future__ import annotations

import logging
import queue
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from smarttrack.protocol import keys
from smarttrack.protocol.codec import decode
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import Level, ReadoutLine, SequenceHeader

from .events import EventLog
from .metrics import Counters

if TYPE_CHECKING:
    from .prometheus import ServerMetrics

log = logging.getLogger(__name__)

UNKNOWN_SCANNER = "_unknown"  # events of samples whose key names no scanner of ours
# The paper protocol sends 2.8 MiB of lines a second: 128 MiB is 45 s of them, a dispatcher stall far longer
# than any real one, and a bound that keeps a flood of valid 16 MiB lines from taking gigabytes.
DEFAULT_CAPACITY_MIB = 128.0


@dataclass(frozen=True, eq=False)
class Inbound:
    """One decoded message handed from a Zenoh callback to the dispatcher."""

    scanner: str
    message: ReadoutLine | SequenceHeader
    received_ns: int
    nbytes: int = 0  # payload bytes, for the FIFO's byte bound


class InboundQueue(queue.Queue):
    """The FIFO to the dispatcher: ``queue.Queue`` bounded in items (``maxsize``) and in payload bytes.

    Producers call :meth:`offer` (never blocks); the dispatcher uses the ordinary ``get`` / ``get_nowait``.
    The byte count is kept under the queue's own lock, by the ``_put`` / ``_get`` hooks ``queue.Queue``
    calls with it held.
    """

    def __init__(self, maxsize: int, max_bytes: int):
        super().__init__(maxsize=maxsize)
        self.max_bytes = max_bytes
        self.nbytes = 0

    def offer(self, item: Inbound) -> str | None:
        """Queue ``item`` unless a bound is reached; return the bound (``"messages"``, ``"bytes"``) if not."""
        with self.not_full:
            if self._qsize() >= self.maxsize:
                return "messages"
            # One item is always let in, however large: a valid message is at most the protocol's payload limit.
            if self._qsize() and self.nbytes + item.nbytes > self.max_bytes:
                return "bytes"
            self._put(item)
            self.unfinished_tasks += 1
            self.not_empty.notify()
            return None

    def _put(self, item: Inbound) -> None:
        self.queue.append(item)
        self.nbytes += item.nbytes

    def _get(self) -> Inbound:
        item = self.queue.popleft()
        self.nbytes -= item.nbytes
        return item

    @property
    def mib(self) -> float:
        return self.nbytes / 2**20


def decode_sample(key: str, payload: bytes, prefix: str, topic: str) -> tuple[str, ReadoutLine | SequenceHeader]:
    """Scanner id and validated message of one sample.

    Parameters
    ----------
    key : str
        The sample's concrete key, ``<prefix>/<scanner>/<topic>``.
    payload : bytes
        The msgpack payload.
    topic : {"lines", "header"}
        The topic the subscriber listens on; anything but a ReadoutLine on ``lines`` (a SequenceHeader on
        ``header``) is a ProtocolError.

    Raises
    ------
    ValueError
        The key is not ``<prefix>/<scanner>/<topic>``.
    ProtocolError
        The payload is not a valid message of the expected type.
    """
    scanner, got_topic = keys.parse(key, prefix)
    if got_topic != topic:
        raise ValueError(f"key {key!r} is on topic {got_topic!r}, expected {topic!r}")
    expect: type[ReadoutLine] | type[SequenceHeader] = ReadoutLine if topic == "lines" else SequenceHeader
    return scanner, decode(payload, expect)


class Ingest:
    """Decodes samples on the Zenoh callback threads and queues them for the dispatcher.

    Parameters
    ----------
    prefix : str
        Key prefix (``smart``).
    counters : Counters
        Server-wide counters; per-scanner ones are named ``<scanner>.<counter>``.
    events : EventLog
        Where problems are reported.
    capacity : int
        Depth of the FIFO to the dispatcher, in messages.
    capacity_mib : float
        The same FIFO's bound in MiB of payload.
    metrics : ServerMetrics, optional
        Prometheus counters of lines received and malformed.
    """

    def __init__(
        self,
        prefix: str,
        counters: Counters,
        events: EventLog,
        capacity: int = 8192,
        capacity_mib: float = DEFAULT_CAPACITY_MIB,
        metrics: ServerMetrics | None = None,
    ):
        if capacity < 1 or not capacity_mib > 0:
            raise ValueError(f"ingest capacity must be >= 1 message and > 0 MiB, got {capacity}, {capacity_mib}")
        self.prefix = prefix
        self.counters = counters
        self.events = events
        self.capacity_mib = capacity_mib
        self.metrics = metrics
        self.fifo = InboundQueue(capacity, int(capacity_mib * 2**20))

    # Zenoh callbacks: one per subscribed topic. Each catches everything, because an exception escaping a
    # callback would only be logged by Zenoh and the sample would vanish without a counter.
    def on_line(self, sample) -> None:
        self._on_sample(sample, "lines")

    def on_header(self, sample) -> None:
        self._on_sample(sample, "header")

    def _on_sample(self, sample, topic: str) -> None:
        received_ns = time.time_ns()
        key = str(sample.key_expr)
        try:
            payload = sample.payload.to_bytes()
            self.accept(key, payload, topic, received_ns)
        except Exception as exc:  # never let a bug here kill the sample silently
            self.counters.add("ingest_errors")
            log.exception("ingest failed on %s", key)
            self.events.emit(UNKNOWN_SCANNER, Level.ERROR, "ingest_error", f"{type(exc).__name__}: {exc}", key=key)

    def accept(self, key: str, payload: bytes, topic: str, received_ns: int) -> bool:
        """Decode, validate and queue one sample; False (counted, Event raised) if it was rejected."""
        key_scanner = self._scanner_of(key)
        self.counters.add(f"{topic}_received")
        self.counters.add(f"{key_scanner}.{topic}_received")
        if self.metrics is not None and topic == "lines":
            self.metrics.line_received(key_scanner)
        try:
            scanner, message = decode_sample(key, payload, self.prefix, topic)
        except ProtocolError as exc:
            scanner = self._scanner_of(key)
            what = "line" if topic == "lines" else "header"
            self.counters.add(f"{topic}_malformed")
            self.counters.add(f"{scanner}.{topic}_malformed")
            if self.metrics is not None and topic == "lines":
                self.metrics.line_malformed(scanner)
            self.events.emit(
                scanner,
                Level.WARNING,
                f"malformed_{what}",
                f"rejected a {what}: {exc}",
                key=key,
                field=exc.field,
                n_bytes=len(payload),
            )
            return False
        except ValueError as exc:
            self.counters.add("bad_keys")
            self.events.emit(UNKNOWN_SCANNER, Level.WARNING, "bad_key", str(exc), key=key)
            return False
        full = self.fifo.offer(Inbound(scanner, message, received_ns, len(payload)))
        if full is not None:
            self.counters.add("inbound_overflow")
            self.counters.add(f"{scanner}.inbound_overflow")
            if full == "bytes":
                self.counters.add("inbound_overflow_bytes")
            held = (
                f"{self.fifo.mib:.1f} MiB of {self.capacity_mib:g} MiB"
                if full == "bytes"
                else f"{self.fifo.maxsize} messages"
            )
            self.events.emit(
                scanner,
                Level.ERROR,
                "inbound_overflow",
                f"dispatcher FIFO full ({held}); a {topic} sample of {len(payload)} bytes was discarded",
                capacity=self.fifo.maxsize,
                capacity_mib=self.capacity_mib,
                bound=full,
                n_bytes=len(payload),
            )
            return False
        return True

    def _scanner_of(self, key: str) -> str:
        try:
            return keys.parse(key, self.prefix)[0]
        except ValueError:
            return UNKNOWN_SCANNER
