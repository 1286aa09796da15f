"""Shutdown by signal: SIGINT/SIGTERM set a threading.Event that the main loop waits on."""

from __future__ import annotations

import signal
import threading


def stop_on_signals(signums: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> threading.Event:
    """An Event that the given signals set; the handlers do nothing else (they interrupt the main thread
    wherever it is, so all clean-up happens in the code that waits on the Event)."""
    stop = threading.Event()
    for signum in signums:
        signal.signal(signum, lambda *_: stop.set())
    return stop
