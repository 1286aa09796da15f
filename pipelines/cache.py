"""The one on-disk cache of smarttrack: templates, density weights and FFTW wisdom, keyed by header hash.

A daemon must not cache wherever it happens to be started, so the default is the user's cache directory
(XDG Base Directory spec): ``$SMARTTRACK_CACHE_DIR``, else ``$XDG_CACHE_HOME/smarttrack``, else
``~/.cache/smarttrack``. ``smart-server --cache-dir`` and ``smart-client prepare --cache-dir`` override it.
Inside it, each kind of entry has its own folder (:func:`cache_subdir`).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["CACHE_KINDS", "cache_subdir", "default_cache_dir"]

CACHE_KINDS = ("templates", "dcf", "fftw", "tracker_state")


def default_cache_dir() -> Path:
    """``$SMARTTRACK_CACHE_DIR``, else ``$XDG_CACHE_HOME/smarttrack``, else ``~/.cache/smarttrack``."""
    explicit = os.environ.get("SMARTTRACK_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg and os.path.isabs(os.path.expanduser(xdg)) else Path.home() / ".cache"
    return base / "smarttrack"


def cache_subdir(cache_dir: str | os.PathLike | None, kind: str) -> Path:
    """The folder for one kind of entry (``templates``, ``dcf``, ``fftw``) under ``cache_dir`` (None: default)."""
    if kind not in CACHE_KINDS:
        raise ValueError(f"unknown cache kind {kind!r}; kinds: {', '.join(CACHE_KINDS)}")
    root = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    return root / kind
