"""finufft plans under one FFTW planner lock, for every part of smarttrack that makes, re-points or frees one.

finufft serialises its FFTW planning (a plan's creation and destruction) with a mutex of its own, which the
Python binding does not expose; the fine grid's FFT is planned by smarttrack directly on the same FFTW
(pipelines/incremental.py). Two planners at once corrupt the heap: FineGrids built in four threads while
finufft plans were made and freed aborted the process in 3 runs of 3 (tests/test_pipelines_incremental.py).
So every plan smarttrack makes or frees, and every one-off transform, holds :data:`FFTW_PLANNER` (reentrant:
a plan freed by the garbage collector inside a locked section of the same thread).
"""

from __future__ import annotations

import threading
from typing import Any

import finufft

__all__ = ["FFTW_PLANNER", "Plan"]

FFTW_PLANNER = threading.RLock()


class Plan(finufft.Plan):
    """``finufft.Plan`` whose creation and destruction (and a type 3's ``setpts``, which plans its FFT) hold
    :data:`FFTW_PLANNER`; executing needs no lock."""

    def __init__(self, *args: Any, **kwargs: Any):
        with FFTW_PLANNER:
            super().__init__(*args, **kwargs)

    def setpts(self, *args: Any, **kwargs: Any) -> Any:
        if self.type != 3:
            return super().setpts(*args, **kwargs)
        with FFTW_PLANNER:
            return super().setpts(*args, **kwargs)

    def __del__(self) -> None:
        with FFTW_PLANNER:
            super().__del__()
