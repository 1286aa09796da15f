"""The status queryable: its answer (server version, configuration, counters, uptime, sessions) and the
thread that answers it from a snapshot, rate-limited, so that no number of queries delays a frame."""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from smarttrack.protocol.messages import Status

log = logging.getLogger(__name__)


def server_version() -> str:
    try:
        return metadata.version("smarttrack")
    except metadata.PackageNotFoundError:
        return "unknown"


def json_like(value: Any) -> Any:
    """``value`` as plain dicts, lists, str, int, float (finite), bool and None, for Status.config."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: json_like(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): json_like(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_like(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "item"):  # numpy scalar
        return json_like(value.item())
    return str(value)


def chain_config(chain: Any) -> dict[str, Any]:
    """The loaded chain as a JSON-like map: name, source, devices, template and each stage's parameters."""
    return {
        "name": chain.name,
        "source": chain.source,
        "description": chain.description,
        "n_devices": chain.n_devices,
        "template": json_like(chain.template),
        "stages": [{"name": name, "params": json_like(params)} for name, params in chain.stages],
    }


def build_status(
    uptime_s: float, config: dict[str, Any], counters: dict[str, int], sessions: list[dict], scanner: str | None = None
) -> Status:
    """The Status message; with ``scanner`` only that scanner's sessions are listed."""
    if scanner is not None:
        sessions = [s for s in sessions if s.get("scanner") == scanner]
    return Status(
        server_version=server_version(),
        uptime_s=max(0.0, uptime_s),
        config=json_like(config),
        counters={k: int(v) for k, v in counters.items()},
        sessions=tuple(json_like(s) for s in sessions),
    )


@dataclass(frozen=True)
class StatusSnapshot:
    """What a status reply reports, taken at one instant by the thread that owns the sessions."""

    uptime_s: float
    config: dict[str, Any]
    counters: dict[str, int]
    sessions: list[dict]
    taken_s: float  # time.monotonic() when it was taken


class StatusService:
    """Answers the status queryable on its own thread, from a snapshot, rate-limited.

    The Zenoh callback only appends the query to a bounded backlog (a full backlog refuses it: counted in
    ``status_queries_refused``, the querier gets no reply). The service thread asks the owner of the state
    (the dispatcher) for a fresh snapshot with :meth:`want_snapshot`, waits for it at most
    ``max_wait_s`` (else it answers from the last one), and replies from it: the dispatcher builds at most one
    snapshot per pass and at most one per ``min_snapshot_interval_s``, however many queries arrive, and
    never encodes or sends a reply. Queries beyond ``rate_per_s`` (a token bucket of ``burst``) are counted
    in ``status_queries_rate_limited`` and get a short error reply ``rate limited``, as many as the same
    rate allows; the rest of a flood is dropped without a reply (``status_queries_refused`` too).

    Parameters
    ----------
    session : zenoh.Session
    key : str
        The queryable's key expression.
    reply_key : callable (asked key) -> (reply key, scanner filter or None)
    counters : Counters-like
        ``add(name)`` for ``status_queries``, ``status_queries_rate_limited``, ``status_queries_refused``.
    """

    def __init__(
        self,
        session: Any,
        key: str,
        reply_key: Callable[[str], tuple[str, str | None]],
        counters: Any,
        rate_per_s: float = 50.0,
        burst: int = 100,
        backlog: int = 1024,
        max_wait_s: float = 0.2,
        min_snapshot_interval_s: float = 0.02,
    ):
        if rate_per_s <= 0 or burst < 1 or backlog < 1:
            raise ValueError(
                f"rate_per_s > 0, burst >= 1 and backlog >= 1 expected, got {rate_per_s}, {burst}, {backlog}"
            )
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.max_wait_s = max_wait_s
        self.min_snapshot_interval_s = min_snapshot_interval_s
        self._reply_key = reply_key
        self._counters = counters
        self._cond = threading.Condition()
        self._backlog: deque[Any] = deque()
        self._capacity = backlog
        self._snapshot: StatusSnapshot | None = None
        self._wanted = False
        self._buckets: dict[str, tuple[float, float]] = {}  # name -> (tokens, refilled at monotonic s)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(key, self._on_query, complete=False)

    # ------------------------------------------------------------------------------ Zenoh callback
    def _on_query(self, query: Any) -> None:
        with self._cond:
            if len(self._backlog) >= self._capacity:
                refused = True
            else:
                refused = False
                self._backlog.append(query)
                self._wanted = True
                self._cond.notify_all()
        if refused:  # dropping the query ends it without a reply
            self._counters.add("status_queries_refused")

    # ------------------------------------------------------------------------------ the owner's side
    def want_snapshot(self) -> bool:
        """True when a snapshot is wanted now (queries wait and the last one is old enough)."""
        with self._cond:
            if not self._wanted:
                return False
            last = self._snapshot
            return last is None or time.monotonic() - last.taken_s >= self.min_snapshot_interval_s

    def publish(self, snapshot: StatusSnapshot) -> None:
        """Hand over a new snapshot (from the thread that owns the state)."""
        with self._cond:
            self._snapshot = snapshot
            self._wanted = False
            self._cond.notify_all()

    # ------------------------------------------------------------------------------ the service thread
    def _take_token(self, bucket: str = "reply") -> bool:
        now = time.monotonic()
        tokens, since = self._buckets.get(bucket, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - since) * self.rate_per_s)
        ok = tokens >= 1.0
        self._buckets[bucket] = (tokens - 1.0 if ok else tokens, now)
        return ok

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                if not self._cond.wait_for(lambda: self._backlog or self._stop.is_set(), timeout=0.5):
                    continue
                if self._stop.is_set():
                    break
                # A snapshot taken after the first waiting query arrived, or the last one after max_wait_s.
                self._cond.wait_for(self._fresh_after(time.monotonic()), timeout=self.max_wait_s)
                snapshot = self._snapshot
                queries = list(self._backlog)
                self._backlog.clear()
            encoded: dict[str | None, bytes] = {}
            for query in queries:
                try:
                    self._answer(query, snapshot, encoded)
                except Exception:  # one failed reply must not end the service
                    self._counters.add("status_reply_errors")
                    log.exception("status reply failed")
                finally:
                    query.drop()

    def _fresh_after(self, arrived_s: float) -> Callable[[], bool]:
        return lambda: (self._snapshot is not None and self._snapshot.taken_s >= arrived_s) or self._stop.is_set()

    def _answer(self, query: Any, snapshot: StatusSnapshot | None, encoded: dict[str | None, bytes]) -> None:
        from smarttrack.protocol.codec import encode
        from smarttrack.protocol.keys import ENCODING

        if not self._take_token():
            self._counters.add("status_queries_rate_limited")
            # The error replies are rate-limited too: beyond them a flood costs no reply at all.
            if self._take_token("error"):
                query.reply_err(b"rate limited")
            else:
                self._counters.add("status_queries_refused")
            return
        if snapshot is None:
            self._counters.add("status_queries_refused")
            query.reply_err(b"status not ready")
            return
        reply_key, scanner = self._reply_key(str(query.key_expr))
        if scanner not in encoded:
            encoded[scanner] = encode(
                build_status(snapshot.uptime_s, snapshot.config, snapshot.counters, snapshot.sessions, scanner)
            )
        query.reply(reply_key, encoded[scanner], encoding=ENCODING)
        self._counters.add("status_queries")

    def close(self, timeout_s: float = 2.0) -> None:
        self._queryable.undeclare()
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout_s)
        with self._cond:
            for query in self._backlog:
                query.drop()
            self._backlog.clear()
