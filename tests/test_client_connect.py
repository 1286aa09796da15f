"""Every smart-client command that needs a router says so, under its own name, and exits 1."""

from __future__ import annotations

import argparse
import threading

import pytest
from server_helpers import free_port

from smarttrack.client import main as client_main
from smarttrack.client import record_cmd, watch_cmd
from smarttrack.client.connect import open_client_session
from smarttrack.transport.zenoh_config import add_zenoh_arguments

pytestmark = pytest.mark.zenoh


def test_open_client_session_reports_an_absent_router_under_the_command_name(capsys):
    port = free_port()  # nothing listens there
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, "client")
    args = p.parse_args(["-e", f"tcp/127.0.0.1:{port}", "--connect-timeout-s", "0.5"])
    assert open_client_session(args, "watch") is None
    err = capsys.readouterr().err
    assert err.startswith("smart-client watch: ") and f"127.0.0.1:{port}" in err


@pytest.mark.parametrize("command, module", [("watch", watch_cmd), ("record", record_cmd)])
def test_client_command_without_router_exits_1(command, module, monkeypatch, capsys, tmp_path):
    # The command's own signal handlers would replace pytest's for the rest of the run.
    monkeypatch.setattr(module, "stop_on_signals", threading.Event)
    port = free_port()
    extra = ["--out", str(tmp_path)] if command == "record" else []
    rc = client_main.main([command, *extra, "-e", f"tcp/127.0.0.1:{port}", "--connect-timeout-s", "0.5"])
    assert rc == 1
    assert f"smart-client {command}: " in capsys.readouterr().err
