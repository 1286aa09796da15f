"""Giving back the memory of an ended session's pipeline to the operating system.

Each session configures and runs its pipeline on a worker thread of its own, so glibc serves its
allocations from a per-thread malloc arena. When the session ends, its arrays are freed, but the arena
keeps the pages (a free chunk below a live one is never returned by ``free``), and the next session's
thread may be handed another arena: measured on 30 back-to-back measurements of 20 frames of the paper
protocol in one server process, RSS 236 -> 373 MiB without, 230 -> 237 MiB with a ``malloc_trim(0)``
after each measurement. A pipeline can also sit in a reference cycle (stages and their context), which
only a full collection frees; so a collection comes first.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import time

log = logging.getLogger(__name__)

__all__ = ["freeze_long_lived", "limit_malloc_arenas", "release_free_memory"]

M_ARENA_MAX = -8  # glibc's mallopt parameter (malloc.h)


def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        trim = getattr(libc, "malloc_trim", None)
    except OSError:
        return None
    if trim is not None:
        trim.argtypes = [ctypes.c_size_t]
        trim.restype = ctypes.c_int
    return trim


_TRIM = _malloc_trim()  # None off glibc (musl, macOS): nothing to trim there


def limit_malloc_arenas(n_arenas: int) -> bool:
    """Let glibc create at most ``n_arenas`` malloc arenas from now on (False where it cannot be set).

    Every arena keeps a few MiB that ``malloc_trim`` cannot give back (its top and the chunks around live
    ones); by default glibc makes up to 8 per core, one for each new thread until then, and a server starts a
    thread per measurement.
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = getattr(ctypes.CDLL(name), "mallopt", None) if name else None
    except OSError:
        return False
    if mallopt is None:
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_ARENA_MAX, int(n_arenas)))


def release_free_memory() -> float:
    """Collect unreachable objects, then return free heap pages of every malloc arena; the ms it took.

    Once per ended session, on the dispatcher thread: 12-50 ms with four paper-protocol pipelines alive on
    the loaded development machine, nearly all of it the collection (which holds the GIL: workers wait).
    """
    t0 = time.perf_counter()
    gc.collect()
    if _TRIM is not None:
        _TRIM(0)
    ms = (time.perf_counter() - t0) * 1e3
    log.debug("released free memory in %.1f ms", ms)
    return ms


def freeze_long_lived() -> tuple[int, float]:
    """Collect, then move every object alive now into the permanent generation; (objects frozen, ms).

    A process that has imported numpy, scipy, Zenoh and the pipelines tracks about 100 000 container
    objects, and every full (generation 2) collection scans them all while holding the GIL: measured in
    the server of a chaos soak on the loaded 2-core machine, gen-2 pauses of 90-430 ms, the longest
    inside a 647 ms pose gap; ``gc.collect()`` of such a process took 140-200 ms there. Frozen objects are
    never scanned again (nor collected: only what is alive for good, the imports and what start-up built,
    should be frozen; objects freed by reference counting are freed as before). Called once, when start-up
    is done.
    """
    t0 = time.perf_counter()
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count(), (time.perf_counter() - t0) * 1e3
