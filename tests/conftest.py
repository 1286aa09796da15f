"""Keeps the ``zenoh`` marker honest: a test without it may not open a Zenoh session or start a smarttrack process.

``make test-fast`` deselects ``zenoh`` tests to stay quick, so a test that talks Zenoh or spawns a server,
router or client command without the marker would make the fast set slow and flaky on a loaded machine. While an
unmarked test runs (its fixtures included), ``zenoh.open`` and ``subprocess.Popen`` of a smarttrack command raise,
and the test fails with a message naming the marker it needs. Marked tests are not touched.
"""

from __future__ import annotations

import subprocess

import pytest
import zenoh

# Command-line words that start a process of ours which opens a Zenoh session (or is meant to, when the test
# checks how it refuses its arguments: still a server start, with its interpreter and import cost).
_PROCESS_WORDS = (
    "smarttrack.server.main",
    "smarttrack.transport.router",
    "smarttrack.client.main",
    "smart-server",
    "smart-router",
    "smart-client",
)

_current: pytest.Item | None = None
_violations: dict[str, list[str]] = {}


def _needs_marker(what: str) -> None:
    item = _current
    if item is None or item.get_closest_marker("zenoh") is not None:
        return
    _violations.setdefault(item.nodeid, []).append(what)
    raise RuntimeError(f"{item.nodeid} {what} without @pytest.mark.zenoh (add the marker: make test-fast skips it)")


def _install_guards() -> None:
    real_open = zenoh.open
    real_popen_init = subprocess.Popen.__init__

    def guarded_open(*args, **kwargs):
        _needs_marker("opens a Zenoh session")
        return real_open(*args, **kwargs)

    def guarded_popen_init(self, args, *rest, **kwargs):
        words = [args] if isinstance(args, str | bytes) else list(args)
        text = " ".join(str(w) for w in words)
        if any(word in text for word in _PROCESS_WORDS):
            _needs_marker(f"starts a process ({text[:120]})")
        real_popen_init(self, args, *rest, **kwargs)

    zenoh.open = guarded_open
    subprocess.Popen.__init__ = guarded_popen_init


def pytest_configure(config: pytest.Config) -> None:
    _install_guards()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    global _current
    _current = item
    try:
        yield
    finally:
        _current = None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    report = outcome.get_result()
    # A guard raised inside a thread or a swallowed exception still fails the test, at its call phase.
    if report.when == "call" and item.nodeid in _violations and not report.failed:
        report.outcome = "failed"
        report.longrepr = "; ".join(_violations[item.nodeid]) + " without @pytest.mark.zenoh"
