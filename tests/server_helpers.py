"""Shared by the server and live-client tests: hand-built line streams, free ports, a server process."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from smarttrack.pipelines.chain import parse_chain

# Hand-built noise streams: the builder lives with the simulation so that the benches (client/) share it.
from smarttrack.simulation.noise_stream import noise_lines as synthetic_lines  # noqa: F401

REPO = Path(__file__).resolve().parents[1]

# A real chain without templates: reconstructs the anatomical image (every frame, from the first one on)
# and tracks nothing; enough to exercise sessions, workers and publishers without FORECAST templates.
ANATOMICAL_CHAIN = {
    "name": "anatomical",
    "stage": [
        {"name": "readout_reversal"},
        {"name": "readout_oversampling"},
        {"name": "density_compensation", "n_iter": 5},
        {"name": "anatomical_image", "emit_partial": True},
    ],
}


def anatomical_chain():
    return parse_chain(ANATOMICAL_CHAIN, "tests/server_helpers.py")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_args(port: int, *extra: str) -> list[str]:
    return ["-e", f"tcp/127.0.0.1:{port}", "--connect-timeout-s", "10", *extra]


class ServerProcess:
    """``smart-server`` as a child process on a free loopback port (multicast scouting off by default).

    ``scheme="tls"`` listens on TLS (the secure profile's ``--zenoh-config`` then gives the certificates);
    ``listen=False`` passes no ``-l`` (a server that is a client of a separate router).
    Its cache is ``cache_dir``, else ``cache`` beside ``log_path``, else a temporary folder removed on
    :meth:`terminate`: a test never writes into the user's cache.
    """

    def __init__(
        self,
        config: str | Path,
        *extra: str,
        port: int | None = None,
        log_path: Path | None = None,
        cache_dir: Path | None = None,
        scheme: str = "tcp",
        listen: bool = True,
    ):
        self.port = port or free_port()
        self.endpoint = f"{scheme}/127.0.0.1:{self.port}"
        self.log_path = log_path
        self._own_cache = None
        if cache_dir is None:
            if log_path is not None:
                cache_dir = Path(log_path).parent / "cache"
            else:
                cache_dir = self._own_cache = Path(tempfile.mkdtemp(prefix="smarttrack-cache-"))
        self.cache_dir = Path(cache_dir)
        cmd = [
            sys.executable,
            "-m",
            "smarttrack.server.main",
            "--config",
            str(config),
            *(["-l", self.endpoint] if listen else []),
            "--log-level",
            "INFO",
            "--cache-dir",
            str(self.cache_dir),
            *extra,
        ]
        self._log = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1")
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    def terminate(self, timeout_s: float = 15.0) -> int:
        """SIGTERM and wait; returns the exit code (kills and raises if it does not stop)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"smart-server did not stop within {timeout_s} s of SIGTERM") from None
        if self._log is not subprocess.DEVNULL:
            self._log.close()
        if self._own_cache is not None:
            shutil.rmtree(self._own_cache, ignore_errors=True)
        return self.proc.returncode

    def log_text(self) -> str:
        return self.log_path.read_text() if self.log_path else ""

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Until the server logs that it is ready (needs ``log_path``); AssertionError if it exits first."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if "smart-server ready" in self.log_text():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"smart-server exited with {self.proc.returncode}:\n{self.log_text()}")
            time.sleep(0.05)
        raise AssertionError(f"smart-server not ready within {timeout_s} s:\n{self.log_text()}")


def stream_mrd(path: str | Path, scanner: str, zenoh_args: list[str], rate: str = "2") -> subprocess.CompletedProcess:
    """``smart-client stream --mrd PATH`` as a child process (waiting up to 120 s for the server to configure),
    run to its end; stdout and stderr captured."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "smarttrack.client.main",
            "stream",
            "--mrd",
            str(path),
            "--scanner",
            scanner,
            "--rate",
            rate,
            "--wait-configured-s",
            "120",
            *zenoh_args,
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
    )


def wait_for(predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


ANATOMICAL_CHAIN_TOML = """name = "anatomical"
description = "test chain: anatomical image only, no templates"
[[stage]]
name = "readout_reversal"
[[stage]]
name = "readout_oversampling"
[[stage]]
name = "density_compensation"
n_iter = 5
[[stage]]
name = "anatomical_image"
emit_partial = true
"""


def write_anatomical_chain(directory: Path) -> Path:
    path = Path(directory) / "anatomical.toml"
    path.write_text(ANATOMICAL_CHAIN_TOML)
    return path
