"""The scanner's time base: the duration of one ``acquisition_time_stamp`` tick, inferred or checked against TR.

MRD leaves the tick to the vendor (100 us, 2.5 ms and 1 ms are all in use), and a time base that is wrong by
a factor of 25 makes a tracker's velocities 25 times wrong. Consecutive TRs are ``tr_ms`` apart, so the
stamps of successive TRs, fitted against their ordinal, give the tick even when it is coarser than TR
(stamps then step by 3 or 4 ticks, and the fit recovers the fraction).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["MIN_TRS", "TICK_TOLERANCE", "infer_tick_us", "tick_error"]

MIN_TRS = 8  # TRs a fit needs: fewer leave a coarse tick's quantisation above the 10 % tolerance
TICK_TOLERANCE = 0.10  # relative TR x tick mismatch that is reported


def _ticks_per_tr(stamps: Sequence[int] | np.ndarray) -> float | None:
    t = np.asarray(stamps, dtype=np.float64)
    if t.size < MIN_TRS or np.ptp(t) <= 0:
        return None
    slope = np.polyfit(np.arange(t.size, dtype=np.float64), t, 1)[0]
    return float(slope) if slope > 0 else None


def infer_tick_us(tr_stamps: Sequence[int] | np.ndarray, tr_ms: float) -> float | None:
    """Tick duration (us) from the stamps of successive TRs.

    Parameters
    ----------
    tr_stamps : sequence of int
        ``acquisition_time_stamp`` of each TR in acquisition order, one per TR (the echoes of one TR share
        it, or take the first), with no TR left out: at least ``MIN_TRS`` of them.
    tr_ms : float
        Repetition time.

    Returns
    -------
    float or None
        ``tr_ms * 1000 / slope`` for the least-squares slope of stamp against TR ordinal; None when there are
        too few TRs or the stamps do not increase.
    """
    slope = _ticks_per_tr(tr_stamps)
    return None if slope is None else tr_ms * 1e3 / slope


def tick_error(tr_stamps: Sequence[int] | np.ndarray, tr_ms: float, tick_us: float) -> float | None:
    """Relative mismatch ``slope * tick / TR - 1`` of declared tick and TR against the stamps (None: too few)."""
    slope = _ticks_per_tr(tr_stamps)
    return None if slope is None else slope * tick_us / (tr_ms * 1e3) - 1.0
