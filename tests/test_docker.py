"""docker/compose.yaml parses, and every command it gives our image is a valid invocation of the real CLI."""

import json
import re
from pathlib import Path

import pytest

from smarttrack.pipelines.chain import load_chain

yaml = pytest.importorskip("yaml")  # in the test extra; skip, not fail, where someone runs without it

DOCKER = Path(__file__).resolve().parents[1] / "docker"


def _parsers():
    from smarttrack.client.main import build_parser as client_parser
    from smarttrack.server.main import build_parser as server_parser

    return {"smart-server": server_parser(), "smart-client": client_parser()}


def _check(command, where):
    """Parse ``command`` with the parser of its entry point; a shipped chain it names must load."""
    parsers = _parsers()
    assert command and command[0] in parsers, f"{where}: {command!r} runs neither smart-server nor smart-client"
    try:
        args = parsers[command[0]].parse_args(command[1:])
    except SystemExit:  # argparse has printed why
        pytest.fail(f"{where}: {command!r} is not a valid {command[0]} command line")
    if getattr(args, "config", None):
        load_chain(args.config)  # a path into the source tree would not exist in the image
    return args


def test_compose_commands_are_valid_cli_invocations():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    ours = {name: s for name, s in compose["services"].items() if s.get("image") == "smarttrack" or "build" in s}
    assert set(ours) == {"server", "stream", "watch", "igtl"}
    commands = {name: s["command"] for name, s in ours.items()}
    assert commands["server"][0] == "smart-server"
    for name, command in commands.items():
        _check(command, f"compose.yaml service {name!r}")
    assert _check(commands["stream"], "stream").command == "stream"
    igtl = _check(commands["igtl"], "igtl")
    assert igtl.command == "igtl" and f"127.0.0.1:{igtl.port}:{igtl.port}" in compose["services"]["igtl"]["ports"]
    for service in compose["services"].values():  # published ports stay on this machine
        for port in service.get("ports", []):
            assert str(port).startswith("127.0.0.1:"), port


def test_dockerfile_is_multi_stage_and_its_default_command_is_valid():
    text = (DOCKER / "Dockerfile").read_text()
    stages = re.findall(r"^FROM\s+\S+", text, re.MULTILINE)
    assert len(stages) == 2 and "AS build" in text and "COPY --from=build" in text
    assert re.search(r'^ENTRYPOINT \["tini", "--"\]$', text, re.MULTILINE)
    (cmd,) = re.findall(r"^CMD (\[.*\])$", text, re.MULTILINE)
    _check(json.loads(cmd), "Dockerfile CMD")
