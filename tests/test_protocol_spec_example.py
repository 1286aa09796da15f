"""protocol/README.md is enough on its own.

Its adapter example uses only zenoh, msgpack and numpy and runs, exactly as written there, in a fresh
interpreter that cannot import smarttrack, against a live ``smart-server`` on loopback; its angle formula is
``trajectory.radial_angles``; its messages decode and fit their header; and its event table lists every code
the server and the pipelines emit, with their levels.
"""

from __future__ import annotations

import argparse
import ast
import re
import subprocess
import sys

import msgpack
import numpy as np
import pytest
from server_helpers import REPO, ServerProcess, client_args, wait_for, write_anatomical_chain

from smarttrack.client.outputs import OutputCollector
from smarttrack.pipelines.assembly import FrameAssembler
from smarttrack.protocol.codec import decode
from smarttrack.protocol.consistency import check_line
from smarttrack.protocol.messages import ReadoutLine, SequenceHeader
from smarttrack.protocol.trajectory import radial_angles
from smarttrack.transport.zenoh_config import add_zenoh_arguments, open_session

README = REPO / "protocol" / "README.md"
ALLOWED_IMPORTS = {"sys", "threading", "time", "msgpack", "numpy", "zenoh", "zenoh.ext"}
# Codes documented ahead of the server that emits them (cold-start and time-base work lands in parallel).
ANNOUNCED_CODES: set[str] = set()
# Runs the adapter as __main__ with every smarttrack import refused, and fails if one slipped through.
NO_SMARTTRACK = """
import runpy, sys
class Refuse:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "smarttrack":
            raise ImportError("the protocol/README.md adapter must not import smarttrack")
sys.meta_path.insert(0, Refuse())
script = sys.argv[1]
sys.argv = sys.argv[1:]
try:
    runpy.run_path(script, run_name="__main__")
finally:
    assert not [m for m in sys.modules if m.split(".")[0] == "smarttrack"], "smarttrack was imported"
"""


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def _example_code() -> str:
    blocks = re.findall(r"```python\n(.*?)```", _section("Writing a scanner adapter"), re.S)
    assert blocks, "no ```python block under 'Writing a scanner adapter'"
    return blocks[0]


def _example_namespace() -> dict:
    ns = {"__name__": "readme_adapter"}  # not __main__: defines the protocol and helpers, opens nothing
    exec(compile(_example_code(), "protocol/README.md (adapter)", "exec"), ns)
    return ns


def test_spec_example_imports_only_zenoh_msgpack_and_numpy():
    code = _example_code()
    imported = set()
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.Import):
            imported |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module)
    assert imported <= ALLOWED_IMPORTS, imported - ALLOWED_IMPORTS
    assert {"zenoh", "msgpack", "numpy"} <= imported
    assert not re.search(r"\bimport smarttrack|\bfrom smarttrack|\bsmarttrack\.\w", code)


def test_spec_angle_formula_is_radial_angles():
    ns = _example_namespace()
    for n_profiles, acceleration in [(192, 16), (64, 8), (256, 32), (12, 1), (24, 2), (48, 4)]:
        np.testing.assert_allclose(
            ns["radial_angles"](n_profiles, acceleration), radial_angles(n_profiles, acceleration), rtol=0, atol=1e-12
        )
    text = _section("Conventions")
    assert "theta_p = pi * (j + b(f) / A) / P  +  pi * (j mod 2),   taken modulo 2 pi" in text
    # The worked numbers under the formula are those of the table.
    deg = np.degrees(radial_angles(192, 16))
    assert deg[[0, 1, 2, 12]] == pytest.approx([0.0, 195.0, 30.0, 7.5])
    assert "`theta_0 = 0`, `theta_1 = 195`, `theta_2 = 30`, ... degrees; `theta_12 = 7.5`" in " ".join(text.split())


def test_spec_example_messages_decode_and_fill_whole_frames():
    ns = _example_namespace()
    header = decode(msgpack.packb(ns["header_map"](), use_bin_type=True), SequenceHeader)
    assert header.tick_us == 2500.0 and header.profiles_per_frame == 12 and header.n_echoes == 4
    assert [header.is_echo_reversed(e) for e in range(4)] == [False, True, False, True]
    rng = np.random.default_rng(1)
    assembler, frames = FrameAssembler(header), []
    n_frames = 2
    for repetition in range(n_frames):
        for j, profile in enumerate(ns["frame_profiles"](repetition)):
            for echo in range(header.n_echoes):
                flags = ns["IS_REVERSE"] if ns["REVERSED"][echo] else 0
                if j == 0 and echo == 0:
                    flags |= ns["FIRST_IN_REPETITION"]
                if j == header.profiles_per_frame - 1 and echo == header.n_echoes - 1:
                    flags |= ns["LAST_IN_REPETITION"]
                raw = ns["line_map"](0, 0, flags, profile, echo, repetition, ns["adc_samples"](profile, echo, rng))
                line = decode(msgpack.packb(raw, use_bin_type=True), ReadoutLine)
                check_line(line, header)
                frames += assembler.add(line, 0)
    assert [(f.frame, f.lines_missing, f.lines_duplicate) for f in frames] == [(r, 0, 0) for r in range(n_frames)]


def _code_levels(paths) -> dict[str, set[str]]:
    """Event codes emitted in the source, with the levels they are emitted at (empty: decided at run time)."""
    found: dict[str, set[str]] = {}
    emit = re.compile(r"\.emit\(\s*[^,]+,\s*Level\.(\w+),\s*f?\"([a-z_{}]+)\"")
    # pipelines' event() helper, the frame assembler's notes (the session relays them), a monitor's _emit()
    event = re.compile(r"\b(?:event|AssemblyNote|_emit)\(\s*Level\.(\w+),\s*\"([a-z_]+)\"")
    track = re.compile(r"TrackEvent\(\s*\"([a-z_]+)\"")
    for path in paths:
        text = path.read_text()
        for level, code in emit.findall(text) + event.findall(text):
            for c in [code.replace("{what}", w) for w in ("line", "header")] if "{what}" in code else [code]:
                found.setdefault(c, set()).add(level.lower())
        for code in track.findall(text):
            found.setdefault(code, set())
    return found


def _documented_levels() -> dict[str, str]:
    rows = re.findall(r"^\| `([a-z_]+)` \| (info|warning|error) \|", _section("Event codes"), re.M)
    return dict(rows)


def test_spec_event_table_lists_every_emitted_code_with_its_level():
    sources = sorted((REPO / "server").glob("*.py")) + sorted((REPO / "pipelines").glob("*.py"))
    emitted = _code_levels(sources)
    assert {"session_streaming", "line_rejected", "track_lost", "malformed_line", "malformed_header"} <= set(emitted)
    documented = _documented_levels()
    missing = sorted(set(emitted) - set(documented))
    assert not missing, f"event codes emitted but not in protocol/README.md 'Event codes': {missing}"
    wrong = {c: (documented[c], sorted(lv)) for c, lv in emitted.items() if lv and documented[c] not in lv}
    assert not wrong, f"levels in the table differ from the source: {wrong}"
    stale = sorted(set(documented) - set(emitted) - ANNOUNCED_CODES)
    assert not stale, f"documented codes nothing emits: {stale}"
    assert "**ready**" in _section("Event codes").split("`session_streaming`", 1)[1].split("\n", 1)[0]


@pytest.fixture()
def server(tmp_path):
    srv = ServerProcess(write_anatomical_chain(tmp_path), log_path=tmp_path / "server.log")
    srv.wait_ready()
    yield srv
    assert srv.terminate() == 0, srv.log_text()


@pytest.mark.zenoh
def test_spec_example_streams_to_a_live_server_and_gets_its_poses(server, tmp_path):
    script = tmp_path / "adapter.py"
    script.write_text(_example_code())
    n_frames, scanner = 16, "spec-example"
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    session = open_session(p.parse_args(client_args(server.port)))
    collector = OutputCollector(session, scanner=scanner, topics=("poses", "events"))
    try:
        # -I: isolated (no PYTHONPATH, no script directory or working directory on the path), from a folder
        # outside the repository; the bootstrap refuses any smarttrack import.
        run = subprocess.run(
            [sys.executable, "-I", "-c", NO_SMARTTRACK, str(script), server.endpoint, str(n_frames), scanner],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=90,
        )
        out = run.stdout + run.stderr
        assert run.returncode == 0, out
        assert "event info session_streaming" in out and f"poses for {n_frames} of {n_frames} frames" in out, out
        assert wait_for(lambda: collector.counts["poses"] >= n_frames, 10)
        got = collector.take()
    finally:
        collector.close()
        session.close()
    poses = [r.message for r in got if r.topic == "poses"]
    uid = poses[0].measurement_uid
    assert uid.startswith("exam42-series3") and sorted(p.frame for p in poses) == list(range(n_frames))
    codes = [r.message.code for r in got if r.topic == "events" and r.message.context.get("measurement_uid") == uid]
    assert "session_started" in codes and "session_streaming" in codes, codes
    refused = [r.message for r in got if r.topic == "events" and r.message.level != "info"]
    assert not refused, refused
