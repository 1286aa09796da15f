"""The status queryable: its answer (server version, configuration, counters, uptime, sessions) and the
thread that answers it from a snapshot, rate-limited, so that no number of queries delays a frame."""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import Counter, deque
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


OVERFLOW_CLIENT = "overflow"  # the bucket shared by queriers that find the client table full


def query_source(query: Any) -> str:
    """Who asks, for the per-client rate limit: ``zid:<id>`` of the querier's session when the query carries
    Zenoh's source info (``session.get(..., source_info=zenoh.SourceInfo(session.id, 0))``, as this project's
    clients send it), else ``key:<key expression>``: anonymous queriers of one key share a bucket.

    The source info is the querier's claim, not an authentication (the secure profile's ACL decides who may
    query at all): it gives well-behaved clients a share of their own that an anonymous flood cannot use up.
    """
    info = getattr(query, "source_info", None)
    if info is not None:
        return f"zid:{info.source_id.zid}"
    return f"key:{query.key_expr}"


class StatusService:
    """Answers the status queryable on its own thread, from a snapshot, rate-limited per client.

    The Zenoh callback only appends the query to a bounded backlog (a full backlog, or one that holds
    ``burst`` queries of the same client already, refuses it: counted in ``status_queries_refused``, the
    querier gets no reply). The service thread asks the owner of the state (the dispatcher) for a fresh
    snapshot with :meth:`want_snapshot`, waits for it at most ``max_wait_s`` (else it answers from the last
    one), and replies from it: the dispatcher builds at most one snapshot per pass and at most one per
    ``min_snapshot_interval_s``, however many queries arrive, and never encodes or sends a reply.

    Each client (:func:`query_source`) has its own token bucket of ``rate_per_s`` and ``burst``, so one
    flooding client does not starve another. Queries beyond its rate are counted in
    ``status_queries_rate_limited`` and get a short error reply ``rate limited``, as many as the same rate
    allows over all clients; the rest of a flood is dropped without a reply (``status_queries_refused`` too).
    The client table is bounded (``max_clients``): a bucket refilled to full is forgotten (nothing is lost,
    a new one starts full), and while the table is full of active clients a new one shares the
    :data:`OVERFLOW_CLIENT` bucket (counted in ``status_clients_overflow``).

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
        max_clients: int = 64,
    ):
        if rate_per_s <= 0 or burst < 1 or backlog < 1 or max_clients < 1:
            raise ValueError(
                f"rate_per_s > 0, burst >= 1, backlog >= 1 and max_clients >= 1 expected, got {rate_per_s}, "
                f"{burst}, {backlog}, {max_clients}"
            )
        self.max_clients = max_clients
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.max_wait_s = max_wait_s
        self.min_snapshot_interval_s = min_snapshot_interval_s
        self._reply_key = reply_key
        self._counters = counters
        self._cond = threading.Condition()
        self._backlog: deque[tuple[Any, str]] = deque()  # (query, its client's bucket)
        self._queued: Counter[str] = Counter()  # queries of each bucket in the backlog
        self._capacity = backlog
        self._snapshot: StatusSnapshot | None = None
        self._wanted = False
        self._buckets: dict[str, tuple[float, float]] = {}  # client -> (tokens, refilled at monotonic s)
        self._error_bucket: tuple[float, float] | None = None  # the error replies', over all clients
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="status", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(key, self._on_query, complete=False)

    # ------------------------------------------------------------------------------ Zenoh callback
    def _on_query(self, query: Any) -> None:
        source = query_source(query)
        with self._cond:
            client = self._client(source)
            if len(self._backlog) >= self._capacity or self._queued[client] >= self.burst:
                refused = True
            else:
                refused = False
                self._backlog.append((query, client))
                self._queued[client] += 1
                self._wanted = True
                self._cond.notify_all()
        if refused:  # dropping the query ends it without a reply
            self._counters.add("status_queries_refused")

    def _client(self, source: str) -> str:
        """The bucket of ``source``: its own, or the overflow bucket while the table is full (under _cond)."""
        if source in self._buckets:
            return source
        if len(self._buckets) >= self.max_clients:
            now = time.monotonic()
            for name, bucket in list(self._buckets.items()):
                # A bucket that has refilled is a new client's bucket: forgetting it changes nothing.
                if self._refill(bucket, now) >= self.burst and not self._queued[name] and name != OVERFLOW_CLIENT:
                    del self._buckets[name]
            if len(self._buckets) >= self.max_clients:
                self._counters.add("status_clients_overflow")
                self._buckets.setdefault(OVERFLOW_CLIENT, (float(self.burst), now))
                return OVERFLOW_CLIENT
        self._buckets[source] = (float(self.burst), time.monotonic())
        return source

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
    def _refill(self, bucket: tuple[float, float] | None, now: float) -> float:
        tokens, since = bucket if bucket is not None else (float(self.burst), now)
        return min(float(self.burst), tokens + (now - since) * self.rate_per_s)

    def _take_token(self, client: str) -> bool:
        """One reply's token from ``client``'s bucket (under _cond: the callback's table pruning reads it)."""
        now = time.monotonic()
        tokens = self._refill(self._buckets.get(client), now)
        ok = tokens >= 1.0
        self._buckets[client] = (tokens - 1.0 if ok else tokens, now)
        return ok

    def _take_error_token(self) -> bool:
        now = time.monotonic()
        tokens = self._refill(self._error_bucket, now)
        ok = tokens >= 1.0
        self._error_bucket = (tokens - 1.0 if ok else tokens, now)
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
                self._queued.clear()
                # The tokens of the whole batch at once: the table is the callback's too.
                allowed = [self._take_token(client) for _, client in queries]
            encoded: dict[str | None, bytes] = {}
            for (query, _client), ok in zip(queries, allowed, strict=True):
                try:
                    self._answer(query, ok, snapshot, encoded)
                except Exception:  # one failed reply must not end the service
                    self._counters.add("status_reply_errors")
                    log.exception("status reply failed")
                finally:
                    query.drop()

    def _fresh_after(self, arrived_s: float) -> Callable[[], bool]:
        return lambda: (self._snapshot is not None and self._snapshot.taken_s >= arrived_s) or self._stop.is_set()

    def _answer(
        self, query: Any, allowed: bool, snapshot: StatusSnapshot | None, encoded: dict[str | None, bytes]
    ) -> None:
        from smarttrack.protocol.codec import encode
        from smarttrack.protocol.keys import ENCODING

        if not allowed:
            self._counters.add("status_queries_rate_limited")
            # The error replies are rate-limited too: beyond them a flood costs no reply at all.
            if self._take_error_token():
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
            for query, _client in self._backlog:
                query.drop()
            self._backlog.clear()
            self._queued.clear()
