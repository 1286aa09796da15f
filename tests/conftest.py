"""Keeps the ``zenoh`` marker honest: a test without it may not open a Zenoh session or start a smarttrack process.

``make test-fast`` deselects ``zenoh`` tests to stay quick, so a test that talks Zenoh or spawns a server,
router or client command without the marker would make the fast set slow and flaky on a loaded machine. While an
unmarked test runs (its fixtures included), ``zenoh.open`` and ``subprocess.Popen`` of a smarttrack command raise,
and the test fails with a message naming the marker it needs. Marked tests are not touched.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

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


# ----------------------------------------------------------------------------------- shared simulated inputs
# Simulating a stream or a chain's templates costs seconds; several modules need the same ones. Each is built
# once per session, by the first test that needs it; a server gets its own copy of a cache (warm_cache).
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="session")
def streams_dir(tmp_path_factory) -> Path:
    """A ``--streams-dir`` holding the streams of :func:`small_stream`, kept as the clients keep theirs:
    ``smart-client stream/soak/chaos-soak --scenario NAME --small --frames N --seed S --streams-dir DIR``
    read them from there instead of simulating them again (read only)."""
    return tmp_path_factory.mktemp("streams")


@pytest.fixture(scope="session")
def small_stream(streams_dir):
    """``get(name, n_frames, seed)``: scenario ``name`` on the small protocol, ``n_frames`` frames per plane,
    as a ``LineSource`` (do not modify it), simulated on first use and kept in :func:`streams_dir`."""
    from smarttrack.client.streamer import scenario_source

    sources = {}

    def get(name: str, n_frames: int, seed: int):
        key = (name, n_frames, seed)
        if key not in sources:
            sources[key] = scenario_source(name, n_frames=n_frames, seed=seed, small=True, cache_dir=streams_dir)
        return sources[key]

    return get


@pytest.fixture(scope="session")
def template_cache(tmp_path_factory) -> Path:
    """The session's cache folder for offline pipelines on the paper's protocol
    (``Pipeline(chain, cache_dir=template_cache)``): a chain's templates for a header are simulated by the
    first test that needs them and found by the others. Never a server's ``--cache-dir`` nor a factory's
    (their tracker checkpoints would cross tests): copy it."""
    return tmp_path_factory.mktemp("templates")


@pytest.fixture(scope="session")
def small_template_cache(tmp_path_factory) -> Path:
    """:func:`template_cache` for the small protocols (a few MiB, so that a server can get a copy)."""
    return tmp_path_factory.mktemp("small-templates")


@pytest.fixture(scope="session")
def small_templates(small_template_cache):
    """``get(chain, planes=(CORONAL,))``: :func:`small_template_cache`, holding the templates of
    ``configs/<chain>.toml`` for the small protocol on ``planes`` (built on first use)."""
    from smarttrack.pipelines.chain import Pipeline, load_chain
    from smarttrack.protocol.messages import CORONAL
    from smarttrack.simulation.sequence import small_header

    cache = small_template_cache
    built = set()

    def get(chain: str, planes: tuple = (CORONAL,)) -> Path:
        if (chain, planes) not in built:
            header = small_header("small-templates", planes=planes)
            Pipeline(load_chain(CONFIGS / f"{chain}.toml"), cache_dir=cache).configure(header)
            built.add((chain, planes))
        return cache

    return get


@pytest.fixture
def warm_cache(small_templates, tmp_path) -> Path:
    """This test's own server cache, holding the spheres chain's small-protocol templates (and any other of
    :func:`small_templates` built so far)."""
    cache = tmp_path / "cache"
    shutil.copytree(small_templates("spheres"), cache)
    return cache
