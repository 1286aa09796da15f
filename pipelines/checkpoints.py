"""Tracker checkpoints on disk: where they go, and a writer that keeps the file I/O off the pose's path.

The tracker stage snapshots its state every frame (a dict, ~0.1 ms) and hands it to :data:`WRITER`; one
background thread per process serialises and writes the newest snapshot of each file atomically. Writing
in the stage itself cost 0.6 ms p50 / 2 ms p99 per frame on the 2-core machine, all of it before the pose
went out. A checkpoint is at most one frame behind; a reader in the same process (a new session of the
same measurement) first waits for the pending write of its file (:meth:`CheckpointWriter.flush`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from pathlib import Path

__all__ = ["WRITER", "CheckpointWriter", "checkpoint_path", "write_checkpoint"]

log = logging.getLogger(__name__)


def checkpoint_path(state_dir: str | os.PathLike, measurement_uid: str) -> Path:
    """The tracker checkpoint of one measurement: ``<state_dir>/<sha256(uid)[:16]>.json``."""
    return Path(state_dir) / f"{hashlib.sha256(measurement_uid.encode()).hexdigest()[:16]}.json"


def write_checkpoint(path: Path, data: dict) -> None:
    """Write ``data`` as JSON atomically (a temporary file renamed over ``path``): a reader, or a server
    killed mid-write, sees the old checkpoint or the new one, never half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


class CheckpointWriter:
    """Writes the newest submitted snapshot of each checkpoint file on one daemon thread.

    A snapshot submitted while an older one of the same file waits replaces it (only the latest state
    matters). Failures are kept per file for the submitter to report (:meth:`take_error`).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._pending: dict[Path, dict] = {}
        self._writing: Path | None = None
        self._errors: dict[Path, OSError] = {}
        self._thread: threading.Thread | None = None
        self.n_written = 0
        self.n_superseded = 0

    def submit(self, path: Path, data: dict) -> None:
        """Queue ``data`` for ``path`` (replacing a snapshot of it not yet written); never blocks on I/O."""
        with self._cond:
            if path in self._pending:
                self.n_superseded += 1
            self._pending[path] = data
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="checkpoint-writer", daemon=True)
                self._thread.start()
            self._cond.notify_all()

    def flush(self, path: Path | None = None, timeout_s: float = 5.0) -> bool:
        """Wait until ``path`` (None: every file) has no write pending or in progress; False on timeout."""

        def done() -> bool:
            if path is None:
                return not self._pending and self._writing is None
            return path not in self._pending and self._writing != path

        with self._cond:
            return self._cond.wait_for(done, timeout=timeout_s)

    def take_error(self, path: Path) -> OSError | None:
        """The last write failure of ``path`` since the previous call, if any."""
        with self._cond:
            return self._errors.pop(path, None)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: bool(self._pending))
                path = next(iter(self._pending))
                data = self._pending.pop(path)
                self._writing = path
            try:
                write_checkpoint(path, data)
                error = None
            except OSError as exc:
                error = exc
            except Exception:  # a state that does not serialise is a bug: log it, keep the thread
                log.exception("checkpoint %s not written", path)
                error = None
            with self._cond:
                self._writing = None
                if error is not None:
                    self._errors[path] = error
                else:
                    self.n_written += 1
                self._cond.notify_all()


WRITER = CheckpointWriter()
