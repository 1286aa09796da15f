"""Progress bars for the command line, drawn by tqdm when it is installed.

tqdm is in the ``plots`` extra (with matplotlib): the server never shows a bar, so its runtime does not
need it. Libraries pass ``enabled=False`` and get a bar that does nothing.
"""

from __future__ import annotations

import importlib.util
from typing import Protocol

__all__ = ["Progress", "progress_bar"]


class Progress(Protocol):
    """What the builders call on a bar."""

    def update(self, n: int = 1) -> object: ...

    def close(self) -> object: ...


class _Silent:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(total: int, desc: str | None = None, unit: str = "it", enabled: bool = True) -> Progress:
    """A tqdm bar of ``total`` steps, or a silent one when ``enabled`` is False or tqdm is not installed."""
    if not enabled or importlib.util.find_spec("tqdm") is None:
        return _Silent()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit)
