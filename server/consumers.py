"""Finding the subscriber that does not read: its TCP send queue fills while the others stay empty.

Zenoh (the Python wheel, without the ``stats`` feature) does not say which transport a DROP put dropped
for. The kernel does: a subscriber that stops reading (its callback blocks, its FIFO is never drained, its
process is stopped, its link is dead) stops acknowledging, and the server's socket to it keeps its unsent
bytes (``tx_queue`` in ``/proc/net/tcp``) while every healthy link drains to ~0 between frames. So every
``interval_s`` the monitor maps the session's links (``session.info.links()``: Zenoh id, local and remote
locator) to their socket's send queue; a link whose queue stays above ``send_queue_kib`` for
``n_polls`` polls in a row is a *slow consumer*:

- event ``slow_consumer`` (WARNING) naming its Zenoh id and address, counter ``slow_consumers_detected``;
- while it is slow its Zenoh queue is full, so every output put in that time (``output_puts.<kind>``,
  counted by the publishers) was dropped for it: that is what it missed; when it drains or disconnects
  (Zenoh closes a transport whose lease expires), event ``slow_consumer_cleared`` (INFO) with the number
  of poses, images, metrics and events it missed, added to ``slow_consumer_missed.<kind>``.

Where the queues cannot be read (no ``/proc/net/tcp``), slow pose puts in ``n_polls`` polls in a row
still raise ``slow_consumer`` with ``zid`` ``unknown`` (at most one per 10 s; a loaded host makes a single
put slow now and then, so this fallback is the less certain sign).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from smarttrack.protocol.messages import Level

from .events import EventLog
from .metrics import Counters
from .publish import OUTPUT_KINDS

log = logging.getLogger(__name__)

# Healthy loopback and LAN links hold well under this between two frames (a paper image is ~256 KiB and
# goes out in < 1 ms); a stalled one fills its whole send buffer (MiBs) within seconds.
DEFAULT_SEND_QUEUE_KIB = 256
_PROC_TCP = (Path("/proc/net/tcp"), Path("/proc/net/tcp6"))


def parse_locator(locator: str) -> tuple[str, int] | None:
    """``("127.0.0.1", 7447)`` from ``tcp/127.0.0.1:7447`` (or ``tcp/[::1]:7447``); None if not TCP."""
    proto, _, rest = str(locator).partition("/")
    if proto not in ("tcp", "tls") or ":" not in rest:
        return None
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    host, _, port = rest.rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        return None


def _decode_addr(hex_addr: str) -> tuple[str, int]:
    """A ``/proc/net/tcp`` address (``0100007F:1D27``) as ``("127.0.0.1", 7447)``."""
    ip_hex, port_hex = hex_addr.split(":")
    raw = bytes.fromhex(ip_hex)
    if len(raw) == 4:
        host = ".".join(str(b) for b in raw[::-1])
    else:  # IPv6: four little-endian 32-bit words
        words = [raw[i : i + 4][::-1] for i in range(0, 16, 4)]
        b = b"".join(words)
        if b[:12] == b"\x00" * 10 + b"\xff\xff":  # IPv4-mapped
            host = ".".join(str(x) for x in b[12:])
        else:
            import ipaddress

            host = str(ipaddress.IPv6Address(b))
    return host, int(port_hex, 16)


def tcp_send_queues() -> dict[tuple[tuple[str, int], tuple[str, int]], int] | None:
    """``{(local, remote): tx_queue_bytes}`` of this host's TCP sockets, or None where unreadable."""
    out: dict[tuple[tuple[str, int], tuple[str, int]], int] = {}
    readable = False
    for path in _PROC_TCP:
        try:
            text = path.read_text()
        except OSError:
            continue
        readable = True
        for row in text.splitlines()[1:]:
            cols = row.split()
            if len(cols) < 5:
                continue
            try:
                local, remote = _decode_addr(cols[1]), _decode_addr(cols[2])
                tx = int(cols[4].split(":")[0], 16)
            except ValueError:
                continue
            out[(local, remote)] = tx
    return out if readable else None


@dataclass
class _Suspect:
    zid: str
    remote: str
    polls_over: int = 0
    slow: bool = False
    since_s: float = 0.0
    slow_at_start: dict[str, int] = field(default_factory=dict)
    peak_kib: int = 0


class ConsumerMonitor:
    """Polls the session's links on its own thread and reports the ones that do not drain.

    Parameters
    ----------
    session : zenoh.Session
    counters : Counters
        The node's counters (read: ``output_puts.<kind>``, the outputs put or, on a router, passing through,
        and ``output_puts_slow.<kind>``; written: ``slow_consumers_detected``, ``slow_consumer_missed.<kind>``).
    events : EventLog
    scanners : callable () -> list of str
        The scanner namespaces whose events key gets the events (those with outputs).
    interval_s : float
        Poll period.
    send_queue_kib : int
        A link holding more than this in its socket's send queue ...
    n_polls : int
        ... for this many polls in a row is slow.
    """

    def __init__(
        self,
        session: zenoh.Session,
        counters: Counters,
        events: EventLog,
        scanners: Callable[[], list[str]],
        interval_s: float = 0.5,
        send_queue_kib: int = DEFAULT_SEND_QUEUE_KIB,
        n_polls: int = 3,
    ):
        if interval_s <= 0 or send_queue_kib < 1 or n_polls < 1:
            raise ValueError(
                f"interval_s > 0, send_queue_kib >= 1 and n_polls >= 1 expected, got "
                f"{interval_s}, {send_queue_kib}, {n_polls}"
            )
        self.session = session
        self.counters = counters
        self.events = events
        self.scanners = scanners
        self.interval_s = interval_s
        self.send_queue_bytes = send_queue_kib * 1024
        self.n_polls = n_polls
        self._suspects: dict[tuple[str, str], _Suspect] = {}
        self._unknown_polls = 0
        self._last_slow_poses = 0
        self._unknown_reported_s = -1e9
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="consumers", daemon=True)

    @property
    def n_slow_now(self) -> int:
        """Links that are slow right now."""
        return sum(1 for s in list(self._suspects.values()) if s.slow)

    def start(self) -> None:
        self._thread.start()

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.poll()
            except Exception:  # the monitor must never end; its failure is counted
                self.counters.add("consumer_monitor_errors")
                log.exception("consumer monitor poll failed")

    def _slow_counts(self, prefix: str = "output_puts_slow") -> dict[str, int]:
        snap = self.counters.snapshot()
        return {k: snap.get(f"{prefix}.{k}", 0) for k in OUTPUT_KINDS}

    def _emit(self, level: str, code: str, message: str, **context) -> None:
        for scanner in self.scanners() or []:
            self.events.emit(scanner, level, code, message, **context)

    def poll(self) -> None:
        """One look at every link (also callable directly, e.g. from a test)."""
        queues = tcp_send_queues()
        now = time.monotonic()
        seen: set[tuple[str, str]] = set()
        if queues is not None:
            for link in self.session.info.links():
                local, remote = parse_locator(str(link.src)), parse_locator(str(link.dst))
                if local is None or remote is None:
                    continue
                tx = queues.get((local, remote))
                if tx is None:
                    continue
                key = (str(link.zid), str(link.dst))
                seen.add(key)
                s = self._suspects.get(key)
                if tx > self.send_queue_bytes:
                    if s is None:
                        s = self._suspects[key] = _Suspect(zid=str(link.zid), remote=str(link.dst))
                    s.polls_over += 1
                    s.peak_kib = max(s.peak_kib, tx // 1024)
                    if not s.slow and s.polls_over >= self.n_polls:
                        self._detected(s, tx, now)
                elif s is not None:
                    if s.slow:
                        self._cleared(s, "drained", now)
                    del self._suspects[key]
        for key in [k for k in self._suspects if k not in seen]:
            s = self._suspects.pop(key)
            if s.slow:
                self._cleared(s, "disconnected", now)
        if queues is None:  # slow puts (a server's own publishers) are the fallback
            self._check_unknown(now)

    def _detected(self, s: _Suspect, tx: int, now: float) -> None:
        s.slow = True
        s.since_s = now
        s.slow_at_start = self._slow_counts("output_puts")
        self.counters.add("slow_consumers_detected")
        self._emit(
            Level.WARNING,
            "slow_consumer",
            f"subscriber {s.zid} at {s.remote} is not reading: {tx // 1024} KiB wait in its send queue; "
            f"outputs to it are dropped (other subscribers are not affected)",
            zid=s.zid,
            remote=s.remote,
            send_queue_kib=int(tx // 1024),
        )

    def _cleared(self, s: _Suspect, why: str, now: float) -> None:
        slow_s = now - s.since_s
        said = f"subscriber {s.zid} at {s.remote} {why} after {slow_s:.1f} s"
        fields = {"zid": s.zid, "remote": s.remote, "reason": why, "slow_s": round(slow_s, 1)}
        fields["peak_send_queue_kib"] = s.peak_kib
        counts = self._slow_counts("output_puts")
        missed = {k: max(0, counts[k] - s.slow_at_start.get(k, 0)) for k in OUTPUT_KINDS}
        for k, v in missed.items():
            if v:
                self.counters.add(f"slow_consumer_missed.{k}", v)
        said += (
            f"; it missed {missed['poses']} poses, {missed['images']} images, {missed['metrics']} metrics, "
            f"{missed['events']} events"
        )
        self._emit(Level.INFO, "slow_consumer_cleared", said, **fields, **{f"missed_{k}": v for k, v in missed.items()})

    def _check_unknown(self, now: float) -> None:
        """Slow pose puts that no link explains (queues unreadable): still say that someone is slow."""
        slow_poses = self._slow_counts()["poses"]
        grew = slow_poses > self._last_slow_poses
        self._last_slow_poses = slow_poses
        self._unknown_polls = self._unknown_polls + 1 if grew else 0
        if self._unknown_polls >= self.n_polls and now - self._unknown_reported_s > 10.0:
            self._unknown_reported_s = now
            self.counters.add("slow_consumers_detected")
            self._emit(
                Level.WARNING,
                "slow_consumer",
                f"pose puts met a full queue in {self._unknown_polls} polls in a row: a subscriber is not "
                f"reading ({slow_poses} slow pose puts so far); which one is unknown here",
                zid="unknown",
                remote="unknown",
                slow_pose_puts=slow_poses,
            )
