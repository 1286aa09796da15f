"""How finufft's OpenMP threads wait, set before libgomp loads.

finufft's OpenMP threads share the CPUs with Zenoh's threads and ours. libgomp's default makes a thread
spin at each barrier, so on a machine with as many busy threads as cores a frame waits whole scheduler
slices for a spinning thread to yield. libgomp reads ``OMP_WAIT_POLICY`` once, when it loads (the first
``import finufft``), so every entry point that runs a pipeline calls :func:`prefer_passive_wait` first.
This module imports nothing heavy for that reason.

Measured on the 2-core dev machine:

- the server under load, per-frame processing p50: 48-125 ms spinning, 20-25 ms passive;
- a golden-angle stream offline (``tests/pipelines_helpers.py golden-angle 144 auto``), per frame
  p50 / p99: 21.7 / 104 ms spinning, 15.7 / 25.9 ms passive; the spikes were the phase correlation's
  transforms (p99 85 ms against 7 ms).
"""

from __future__ import annotations

import os
import sys

__all__ = ["prefer_passive_wait"]


def prefer_passive_wait() -> bool:
    """Make OpenMP threads sleep rather than spin while they wait, unless the environment says otherwise.

    Returns
    -------
    bool
        True when the policy is in force: set here, or already ``PASSIVE`` in the environment. False when the
        environment asks for another policy (an explicit setting wins), or when finufft was imported before
        this call, so that libgomp has read the environment already.
    """
    if "finufft" in sys.modules:
        return os.environ.get("OMP_WAIT_POLICY", "").upper() == "PASSIVE"
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return os.environ["OMP_WAIT_POLICY"].upper() == "PASSIVE"
