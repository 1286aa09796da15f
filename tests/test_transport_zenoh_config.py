"""The shared CLI -> zenoh.Config helper, and failing loudly when --connect reaches nobody."""

from __future__ import annotations

import argparse
import json

import pytest
from server_helpers import free_port

from smarttrack.transport.zenoh_config import (
    DEFAULT_ENDPOINT,
    ZenohConnectError,
    add_zenoh_arguments,
    config_from_args,
    connect_endpoints,
    open_session,
)


def _args(role: str, *argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, role)
    return p.parse_args(list(argv))


def _get(conf, key):
    raw = conf.get_json(key)
    return json.loads(raw) if isinstance(raw, str) else raw


def test_zenoh_config_defaults_server_router_listens_client_connects_no_multicast():
    server = config_from_args(_args("server"))
    assert _get(server, "mode") == "router"
    assert _get(server, "listen/endpoints") == [DEFAULT_ENDPOINT]
    assert _get(server, "scouting/multicast/enabled") is False
    client = config_from_args(_args("client"))
    assert _get(client, "mode") == "client"
    assert connect_endpoints(client) == [DEFAULT_ENDPOINT]
    assert _get(client, "timestamping/enabled") is True


def test_zenoh_config_flags_and_cfg_pairs_override():
    conf = config_from_args(
        _args(
            "server",
            "--mode",
            "peer",
            "-e",
            "tcp/10.0.0.1:7447",
            "-l",
            "tcp/0.0.0.0:7448",
            "--cfg",
            "transport/unicast/max_links:2",
            "--multicast-scouting",
        )
    )
    assert _get(conf, "mode") == "peer"
    assert connect_endpoints(conf) == ["tcp/10.0.0.1:7447"]
    assert _get(conf, "listen/endpoints") == ["tcp/0.0.0.0:7448"]
    assert _get(conf, "transport/unicast/max_links") == 2
    assert _get(conf, "scouting/multicast/enabled") is not False


@pytest.mark.parametrize("item", ["no-colon", ":value", "no/such/key:1"])
def test_zenoh_config_bad_cfg_names_the_option(item):
    with pytest.raises(ValueError, match="--cfg"):
        config_from_args(_args("client", "--cfg", item))


@pytest.mark.zenoh
def test_zenoh_config_connect_to_nobody_fails_loudly():
    port = free_port()  # nothing listens there
    with pytest.raises(ZenohConnectError, match=f"127.0.0.1:{port}"):
        open_session(_args("client", "-e", f"tcp/127.0.0.1:{port}", "--connect-timeout-s", "0.5"))
    with pytest.raises(ZenohConnectError, match="no Zenoh router or peer"):
        open_session(_args("client", "--mode", "peer", "-e", f"tcp/127.0.0.1:{port}", "--connect-timeout-s", "0.5"))
