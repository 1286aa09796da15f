"""Diagnostic for pose gaps: every process started with this folder on PYTHONPATH logs its garbage collections
over 5 ms and the stalls of a 10 ms ticker thread (woken more than 60 ms late: the interpreter or the CPU
was held), one file per process, times in ``time.time_ns()``:

    PYTHONPATH=tests/gc_probe GCPROBE_OUT=out/probe/p smart-client chaos-soak ...   # out/probe/p.<pid>

Lines: ``start <ns> <argv>``, ``gc <ns> <ms> gen<g> collected=<n>``, ``stall <ns> <ms>``. Without
``GCPROBE_OUT`` it does nothing.
"""

import gc
import os
import sys
import threading
import time

_OUT = os.environ.get("GCPROBE_OUT")

if _OUT:
    os.makedirs(os.path.dirname(_OUT) or ".", exist_ok=True)
    _f = open(f"{_OUT}.{os.getpid()}", "a", buffering=1)  # noqa: SIM115 (open for the process's life)
    _start: dict[str, float] = {}

    def _on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            _start["t"] = time.perf_counter()
            return
        ms = (time.perf_counter() - _start.get("t", time.perf_counter())) * 1e3
        if ms > 5.0:
            _f.write(f"gc {time.time_ns()} {ms:.1f} gen{info['generation']} collected={info['collected']}\n")

    def _tick() -> None:
        last = time.perf_counter()
        while True:
            time.sleep(0.01)
            now = time.perf_counter()
            if now - last > 0.06:
                _f.write(f"stall {time.time_ns()} {(now - last) * 1e3:.1f}\n")
            last = now

    gc.callbacks.append(_on_gc)
    threading.Thread(target=_tick, daemon=True, name="gcprobe").start()
    _f.write(f"start {time.time_ns()} {' '.join(sys.orig_argv)}\n")
