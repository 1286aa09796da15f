"""The status queryable's answer: server version, configuration, counters, uptime and sessions."""

from __future__ import annotations

import dataclasses
import math
from importlib import metadata
from typing import Any

from smarttrack.protocol.messages import Status


def server_version() -> str:
    try:
        return metadata.version("smarttrack")
    except metadata.PackageNotFoundError:
        return "unknown"


def json_like(value: Any) -> Any:
    """``value`` as plain dicts, lists, str, int, float (finite), bool and None, for Status.config."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: json_like(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): json_like(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_like(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if hasattr(value, "item"):  # numpy scalar
        return json_like(value.item())
    return str(value)


def chain_config(chain: Any) -> dict[str, Any]:
    """The loaded chain as a JSON-like map: name, source, devices, template and each stage's parameters."""
    return {
        "name": chain.name,
        "source": chain.source,
        "description": chain.description,
        "n_devices": chain.n_devices,
        "template": json_like(chain.template),
        "stages": [{"name": name, "params": json_like(params)} for name, params in chain.stages],
    }


def build_status(uptime_s: float, config: dict[str, Any], counters: dict[str, int], sessions: list[dict],
                 scanner: str | None = None) -> Status:
    """The Status message; with ``scanner`` only that scanner's sessions are listed."""
    if scanner is not None:
        sessions = [s for s in sessions if s.get("scanner") == scanner]
    return Status(server_version=server_version(), uptime_s=max(0.0, uptime_s), config=json_like(config),
                  counters={k: int(v) for k, v in counters.items()}, sessions=tuple(json_like(s) for s in sessions))
