"""Whether FFTW's wisdom can be kept on disk for the FFTW that finufft plans with."""

from __future__ import annotations

import ctypes
from pathlib import Path

from finufft import _finufft

from smarttrack.pipelines.fftw_wisdom import PLANNER_FUNCTION, WISDOM_FUNCTIONS, probe


def test_fftw_wisdom_probe_looks_at_the_library_finufft_plans_with():
    support = probe()
    assert Path(support.library) == Path(_finufft.lib._name).resolve()
    lib = ctypes.CDLL(support.library)
    assert hasattr(lib, PLANNER_FUNCTION)  # finufft's FFTW is inside that library
    assert support.missing == tuple(n for n in WISDOM_FUNCTIONS if not hasattr(lib, n))
    assert support.available == (not support.missing)


def test_fftw_wisdom_the_installed_finufft_wheel_has_no_wisdom_api():
    # The Linux wheel links FFTW statically and keeps only what finufft calls. When a finufft build that
    # exports the wisdom functions is installed, this fails: then keep the wisdom in cache/fftw/.
    support = probe()
    assert not support.available
    assert "fftw_export_wisdom_to_filename" in support.missing and "statically" in support.reason
