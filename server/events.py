"""Server events: problems and state changes, logged and queued for publication on ``<prefix>/<scanner>/events``.

Events are created on any thread (Zenoh callbacks included) but published only by the dispatcher thread,
so no Zenoh call ever happens inside a callback. A flood of one kind of problem (a scanner sending garbage
at line rate) is rate-limited per (scanner, code): the next event that does go out carries the number
suppressed in between, so nothing is lost without trace.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import replace

from smarttrack.protocol.limits import MAX_STRING_CHARS
from smarttrack.protocol.messages import Event, Level

log = logging.getLogger(__name__)

_LOG_LEVELS = {Level.INFO: logging.INFO, Level.WARNING: logging.WARNING, Level.ERROR: logging.ERROR}


class EventLog:
    """Thread-safe queue of events waiting to be published, with per-(scanner, code) rate limiting.

    Parameters
    ----------
    min_interval_s : float
        At most one event per (scanner, code) in this interval; later ones are counted, not queued.
    capacity : int
        Events waiting for publication; beyond it the oldest are dropped and counted in ``n_overflow``.
    """

    def __init__(self, min_interval_s: float = 1.0, capacity: int = 1024):
        if min_interval_s < 0 or capacity < 1:
            raise ValueError(f"min_interval_s must be >= 0 and capacity >= 1, got {min_interval_s}, {capacity}")
        self.min_interval_s = min_interval_s
        self._lock = threading.Lock()
        self._pending: deque[tuple[str, Event]] = deque(maxlen=capacity)
        self._last_s: dict[tuple[str, str], float] = {}
        self._suppressed: dict[tuple[str, str], int] = {}
        self.n_emitted = 0
        self.n_suppressed = 0
        self.n_overflow = 0

    def emit(self, scanner: str, level: str, code: str, message: str, **context: str | int | float | bool) -> bool:
        """Log an event and queue it for ``scanner``'s events key; False if rate-limited (counted)."""
        if level not in Level.ALL:
            raise ValueError(f"event level must be one of {Level.ALL}, got {level!r}")
        now = time.monotonic()
        key = (scanner, code)
        with self._lock:
            last = self._last_s.get(key)
            if last is not None and now - last < self.min_interval_s:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                self.n_suppressed += 1
                return False
            self._last_s[key] = now
            suppressed = self._suppressed.pop(key, 0)
            if suppressed:
                context["suppressed_since_last"] = suppressed
            event = Event(
                level=level,
                code=code,
                message=_bounded(message),
                time_ns=time.time_ns(),
                context={k: _bounded(v) if isinstance(v, str) else v for k, v in context.items()},
            )
            if len(self._pending) == self._pending.maxlen:
                self.n_overflow += 1
            self._pending.append((scanner, event))
            self.n_emitted += 1
        log.log(_LOG_LEVELS[level], "[%s] %s: %s %s", scanner, code, message, context or "")
        return True

    def add(self, scanner: str, event: Event) -> None:
        """Queue an event made elsewhere (a pipeline stage's), stamped now if it has no time."""
        if event.time_ns <= 0:
            event = replace(event, time_ns=time.time_ns())
        if len(event.message) > MAX_STRING_CHARS:
            event = replace(event, message=_bounded(event.message))
        with self._lock:
            if len(self._pending) == self._pending.maxlen:
                self.n_overflow += 1
            self._pending.append((scanner, event))
            self.n_emitted += 1
        log.log(_LOG_LEVELS.get(event.level, logging.INFO), "[%s] %s: %s", scanner, event.code, event.message)

    def drain(self) -> list[tuple[str, Event]]:
        """All queued ``(scanner, event)`` pairs, oldest first; the queue is left empty."""
        with self._lock:
            out = list(self._pending)
            self._pending.clear()
        return out


def _bounded(text: str) -> str:
    """``text`` cut to what a protocol string may hold, visibly (a garbage line's repr can be long)."""
    if len(text) <= MAX_STRING_CHARS:
        return text
    marker = " ... (truncated)"
    return text[: MAX_STRING_CHARS - len(marker)] + marker
