import numpy as np
import pytest

from smarttrack.protocol.timebase import MIN_TRS, infer_tick_us, tick_error

TR_MS = 8.46


@pytest.mark.parametrize("tick_us", [100.0, 1000.0, 2500.0])
def test_tick_is_recovered_from_quantised_stamps(tick_us):
    """Vendor ticks coarser than TR step by 3 or 4 per TR; a frame's worth of TRs still gives the tick."""
    n = np.arange(12)
    stamps = np.floor((1234.5 + n * TR_MS * 1e3) / tick_us).astype(int)
    assert infer_tick_us(stamps, TR_MS) == pytest.approx(tick_us, rel=0.05)
    assert abs(tick_error(stamps, TR_MS, tick_us)) < 0.05


def test_a_wrong_declared_tick_is_measured():
    stamps = np.round(np.arange(24) * TR_MS * 1e3 / 2500.0).astype(int)  # 2.5 ms ticks
    assert tick_error(stamps, TR_MS, 100.0) == pytest.approx(100.0 / 2500.0 - 1.0, abs=0.02)


def test_too_few_or_constant_stamps_give_no_answer():
    assert infer_tick_us(list(range(MIN_TRS - 1)), TR_MS) is None
    assert infer_tick_us([5] * 20, TR_MS) is None
    assert tick_error([5] * 20, TR_MS, 100.0) is None
