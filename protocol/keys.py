"""Zenoh key expressions of protocol v1: ``<prefix>/<scanner>/<topic>``.

This module only builds and parses strings; it does not import zenoh, so any adapter can use it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_PREFIX = "smart"
DEFAULT_SCANNER = "scanner0"
# Zenoh encoding string put on every payload: msgpack, with our schema and version.
ENCODING = "application/msgpack;smarttrack/1"

TOPICS = ("header", "lines", "poses", "images", "metrics", "events", "status", "alive", "plane_request")
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(name: str, what: str) -> str:
    """A single key chunk: letters, digits, ``_ . -``; no ``/``, wildcards or Zenoh's reserved ``$ ? #``."""
    if not isinstance(name, str) or not _CHUNK.match(name):
        raise ValueError(f"{what} {name!r} must be non-empty and use only letters, digits, '_', '.', '-'")
    return name


@dataclass(frozen=True)
class ScannerKeys:
    """All key expressions of one scanner namespace."""

    prefix: str = DEFAULT_PREFIX
    scanner: str = DEFAULT_SCANNER

    def __post_init__(self) -> None:
        for chunk in self.prefix.split("/"):
            check_chunk(chunk, "prefix chunk")
        check_chunk(self.scanner, "scanner id")

    def _key(self, topic: str) -> str:
        return f"{self.prefix}/{self.scanner}/{topic}"

    @property
    def header(self) -> str:
        return self._key("header")

    @property
    def lines(self) -> str:
        return self._key("lines")

    @property
    def poses(self) -> str:
        return self._key("poses")

    def images(self, kind: str) -> str:
        return self._key(f"images/{check_chunk(kind, 'image kind')}")

    @property
    def metrics(self) -> str:
        return self._key("metrics")

    @property
    def events(self) -> str:
        return self._key("events")

    @property
    def status(self) -> str:
        return self._key("status")

    @property
    def plane_request(self) -> str:
        """Requests to move an imaging plane (PlaneRequest), e.g. from a navigation system."""
        return self._key("plane_request")

    @property
    def alive(self) -> str:
        """Liveliness token of the server serving this scanner."""
        return self._key("alive")


def selector(topic: str, prefix: str = DEFAULT_PREFIX, scanner: str = "*") -> str:
    """Key expression for one topic of one scanner or, with ``scanner="*"``, of every scanner."""
    if topic not in TOPICS:
        raise ValueError(f"topic {topic!r} is not one of {TOPICS}")
    for chunk in prefix.split("/"):
        check_chunk(chunk, "prefix chunk")
    if scanner != "*":
        check_chunk(scanner, "scanner id")
    suffix = "images/*" if topic == "images" else topic
    return f"{prefix}/{scanner}/{suffix}"


def parse(key: str, prefix: str = DEFAULT_PREFIX) -> tuple[str, str]:
    """``(scanner, topic)`` of a concrete key under ``prefix``; ValueError if it is not one of ours."""
    head = prefix + "/"
    if not key.startswith(head):
        raise ValueError(f"key {key!r} is not under prefix {prefix!r}")
    parts = key[len(head) :].split("/")
    # images carry exactly one kind chunk (images/<kind>); every other topic is the last chunk
    n_parts = 3 if len(parts) > 1 and parts[1] == "images" else 2
    if len(parts) != n_parts or parts[1] not in TOPICS:
        raise ValueError(f"key {key!r} is not <prefix>/<scanner>/<topic> (or .../images/<kind>) with topic in {TOPICS}")
    check_chunk(parts[0], "scanner id")
    if n_parts == 3:
        check_chunk(parts[2], "image kind")
    return parts[0], "/".join(parts[1:])
