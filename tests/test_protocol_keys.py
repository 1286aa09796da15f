"""Key expressions of protocol v1: ``<prefix>/<scanner>/<topic>``."""

from __future__ import annotations

import pytest

from smarttrack.protocol.keys import DEFAULT_PREFIX, DEFAULT_SCANNER, ENCODING, TOPICS, ScannerKeys, parse, selector


def test_scanner_keys_defaults_match_the_spec():
    k = ScannerKeys()
    assert (DEFAULT_PREFIX, DEFAULT_SCANNER) == ("smart", "scanner0")
    assert k.header == "smart/scanner0/header"
    assert k.lines == "smart/scanner0/lines"
    assert k.poses == "smart/scanner0/poses"
    assert k.images("anatomical") == "smart/scanner0/images/anatomical"
    assert k.images("pc") == "smart/scanner0/images/pc"
    assert k.metrics == "smart/scanner0/metrics"
    assert k.events == "smart/scanner0/events"
    assert k.status == "smart/scanner0/status"
    assert k.alive == "smart/scanner0/alive"


def test_scanner_keys_multi_chunk_prefix():
    k = ScannerKeys(prefix="lab/mr1.smart", scanner="philips-1.5T_a")
    assert k.lines == "lab/mr1.smart/philips-1.5T_a/lines"
    assert parse(k.lines, prefix="lab/mr1.smart") == ("philips-1.5T_a", "lines")


@pytest.mark.parametrize("scanner", ["", "a/b", "*", "**", "scan$ner", "a?b", "a#b", "a b", "ü"])
def test_scanner_keys_refuse_bad_scanner_ids(scanner):
    with pytest.raises(ValueError, match="scanner id"):
        ScannerKeys(scanner=scanner)


@pytest.mark.parametrize("prefix", ["", "smart/", "/smart", "smart//x", "sm*rt"])
def test_scanner_keys_refuse_bad_prefixes(prefix):
    with pytest.raises(ValueError, match="prefix chunk"):
        ScannerKeys(prefix=prefix)


def test_image_kind_must_be_one_chunk():
    with pytest.raises(ValueError, match="image kind"):
        ScannerKeys().images("pc/extra")


def test_selector_for_one_and_all_scanners():
    assert selector("lines") == "smart/*/lines"
    assert selector("lines", scanner="s1") == "smart/s1/lines"
    assert selector("images") == "smart/*/images/*"
    assert selector("poses", prefix="lab/smart", scanner="s1") == "lab/smart/s1/poses"
    with pytest.raises(ValueError, match="topic"):
        selector("pose")
    with pytest.raises(ValueError, match="scanner id"):
        selector("lines", scanner="a/b")


@pytest.mark.parametrize("topic", [t for t in TOPICS if t != "images"])
def test_parse_inverts_scanner_keys(topic):
    key = getattr(ScannerKeys(scanner="s7"), topic)
    assert parse(key) == ("s7", topic)


def test_parse_image_keys_keep_their_kind():
    assert parse(ScannerKeys(scanner="s7").images("pc")) == ("s7", "images/pc")


@pytest.mark.parametrize(
    "key",
    [
        "other/s1/lines",  # wrong prefix
        "smartx/s1/lines",  # prefix is a whole chunk
        "smart/s1",  # no topic
        "smart/s1/pose",  # unknown topic
        "smart/s1/lines/extra",  # extra chunk
        "smart/s1/images",  # image without kind
        "smart/s1/images/pc/x",  # image kind of two chunks
        "smart/a*b/lines",  # scanner with a wildcard
    ],
)
def test_parse_refuses_keys_that_are_not_ours(key):
    with pytest.raises(ValueError):
        parse(key)


def test_encoding_names_msgpack_and_the_schema_version():
    assert ENCODING == "application/msgpack;smarttrack/1"
