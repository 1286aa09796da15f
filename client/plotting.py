"""matplotlib for the clients' figures, which the ``plots`` extra installs (the server does not need it)."""

from __future__ import annotations

import importlib.util
from typing import Any

PLOTS_EXTRA = "pip install 'smarttrack[plots]'"


def have_matplotlib() -> bool:
    """True when matplotlib is installed (figures can be drawn)."""
    return importlib.util.find_spec("matplotlib") is not None


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (files only, no display needed).

    Raises
    ------
    ImportError
        matplotlib is not installed; the message says which extra brings it.
    """
    if not have_matplotlib():
        raise ImportError(f"figures need matplotlib: {PLOTS_EXTRA}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
