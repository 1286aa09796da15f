"""Whether FFTW's planning (wisdom) can be kept on disk for the FFTW inside finufft.

finufft plans its FFTs with FFTW; with ``fftw="measure"`` that costs about 0.6 s per transform size in a
fresh process (then FFTW's in-process wisdom makes later plans of that size instant). Keeping the wisdom in
the cache (``cache_subdir(cache_dir, "fftw")``) would take that off a fresh server's first session, but only
if the FFTW that finufft runs exports FFTW's wisdom functions. The finufft wheels for Linux link FFTW
statically and leave those functions out (the linker keeps only what finufft calls), so a separate FFTW
loaded next to it would hold a wisdom that finufft's planner never sees. :func:`probe` says which case
this installation is; the server reports it, and plans at start-up instead (``smart-server --prepare``).
"""

from __future__ import annotations

import ctypes
import functools
from dataclasses import dataclass
from pathlib import Path

__all__ = ["PLANNER_FUNCTION", "WISDOM_FUNCTIONS", "WisdomSupport", "probe"]

# FFTW's public wisdom API (fftw3.h), double and single precision: finufft plans both.
WISDOM_FUNCTIONS = (
    "fftw_export_wisdom_to_filename",
    "fftw_import_wisdom_from_filename",
    "fftwf_export_wisdom_to_filename",
    "fftwf_import_wisdom_from_filename",
)
# What finufft itself calls to plan: present in any library that holds finufft's FFTW.
PLANNER_FUNCTION = "fftwf_plan_many_dft"


@dataclass(frozen=True)
class WisdomSupport:
    """What :func:`probe` found.

    Attributes
    ----------
    available : bool
        Every function of :data:`WISDOM_FUNCTIONS` resolves in the library finufft plans with.
    library : str
        That library's path.
    missing : tuple of str
        The wisdom functions it lacks.
    reason : str
        One sentence for an operator.
    """

    available: bool
    library: str
    missing: tuple[str, ...]
    reason: str


def _finufft_library() -> ctypes.CDLL:
    from finufft import _finufft

    return _finufft.lib


@functools.cache
def probe() -> WisdomSupport:
    """Look for FFTW's wisdom functions in the shared library that finufft loaded (once per process)."""
    lib = _finufft_library()
    path = str(Path(lib._name).resolve()) if getattr(lib, "_name", None) else "<finufft library>"
    if not hasattr(lib, PLANNER_FUNCTION):
        return WisdomSupport(
            False,
            path,
            WISDOM_FUNCTIONS,
            f"{Path(path).name} does not hold the FFTW it plans with ({PLANNER_FUNCTION} absent)",
        )
    missing = tuple(name for name in WISDOM_FUNCTIONS if not hasattr(lib, name))
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        reason = f"{Path(path).name} links FFTW statically without its wisdom functions ({missing[0]}{more} absent)"
        return WisdomSupport(False, path, missing, reason)
    return WisdomSupport(True, path, (), f"{Path(path).name} exports FFTW's wisdom functions")
