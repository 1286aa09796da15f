"""Fuzzing the decoder: whatever arrives, decode returns a valid message or raises ProtocolError, cheaply."""

from __future__ import annotations

import copy
import tracemalloc

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from protocol_factories import (
    make_event,
    make_follow_request,
    make_header,
    make_image,
    make_line,
    make_metrics,
    make_plane_request,
    make_pose_frame,
    make_status,
)

from smarttrack.protocol.codec import TYPE_NAMES, decode, encode, from_dict, to_dict
from smarttrack.protocol.errors import ProtocolError

_RNG = np.random.default_rng(7)
_HEADER = make_header(n_planes=2, n_profiles=16, n_samples=32, n_echoes=2)
MESSAGES = [
    _HEADER,
    make_line(_HEADER, 1, 0, 1, 1, _RNG, with_traj=True),
    make_line(_HEADER, 0, 0, 0, 0, _RNG),
    make_pose_frame(),
    make_image(_RNG),
    make_metrics(),
    make_event(),
    make_status(),
    make_plane_request(),
    make_follow_request(),
]
PAYLOADS = [encode(m) for m in MESSAGES]
DICTS = [to_dict(m, arrays=True) for m in MESSAGES]
# What the decoder may allocate beyond the payload: a few copies of it plus small bookkeeping.
_SLACK_BYTES = 2_000_000

FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _decode_only_protocol_errors(payload: bytes) -> None:
    """Decode under tracemalloc: a valid message of a known type, or ProtocolError; small peak memory.

    Tracing runs only around the decode: building the mutated payloads under it cost most of the module's time.
    """
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        try:
            msg = decode(payload)
        except ProtocolError as exc:
            assert exc.field and exc.reason
        else:
            assert type(msg) in TYPE_NAMES
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak - before < 4 * len(payload) + _SLACK_BYTES, f"peak {peak - before} bytes for {len(payload)}"


def test_every_sample_message_decodes():
    for payload, msg in zip(PAYLOADS, MESSAGES, strict=True):
        assert type(decode(payload)) is type(msg)


@FUZZ
@given(st.binary(max_size=4096))
def test_decode_random_bytes(payload):
    _decode_only_protocol_errors(payload)


@FUZZ
@given(st.sampled_from(PAYLOADS), st.floats(0.0, 1.0, exclude_max=True))
def test_decode_truncated_messages(payload, fraction):
    _decode_only_protocol_errors(payload[: int(len(payload) * fraction)])


@FUZZ
@given(
    st.sampled_from(PAYLOADS),
    st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=8),
)
def test_decode_byte_mutated_messages(payload, edits):
    b = bytearray(payload)
    for where, value in edits:
        b[int(where * len(b))] = value
    _decode_only_protocol_errors(bytes(b))


# Values a hostile or broken sender might put anywhere: every msgpack type, extremes, nesting.
_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.sampled_from([0, -1, 2**31, 2**32, 2**63 - 1, 2**64 - 1, -(2**63)]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.binary(max_size=64),
)
_JUNK = st.recursive(
    _SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12,
)
_HUGE_ARRAY = st.fixed_dictionaries(
    {
        "dtype": st.sampled_from(["<c8", "<f4", "<f8", "|b1", "O", ""]),
        "shape": st.lists(st.integers(-5, 2**40), min_size=0, max_size=4),
        "data": st.binary(max_size=64),
    }
)


def _paths(obj, prefix=()):
    """Every (path to a container, key) pair in a nested msgpack map."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix, k
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield prefix, i
            yield from _paths(v, prefix + (i,))


def _node(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def _mutated(original, mutations):
    """A deep copy of a message map with each ``(op, where, value)`` applied at the path ``where`` points to:
    ``delete`` removes it, otherwise ``value`` replaces it."""
    d = copy.deepcopy(original)
    for op, where, value in mutations:
        paths = list(_paths(d))
        if not paths:
            break
        parent_path, key = paths[int(where * len(paths))]
        parent = _node(d, parent_path)
        if op == "delete":
            if isinstance(parent, dict):
                del parent[key]
            else:
                parent.pop(key)
        else:
            parent[key] = value
    return d


_MUTATION = st.tuples(
    st.sampled_from(["delete", "replace", "array"]),
    st.floats(0.0, 1.0, exclude_max=True),
    st.one_of(_JUNK, _HUGE_ARRAY),
)


@FUZZ
@given(st.integers(0, len(DICTS) - 1), st.lists(_MUTATION, min_size=1, max_size=4))
def test_decode_structurally_mutated_maps(which, mutations):
    d = _mutated(DICTS[which], mutations)
    payload = msgpack.packb(d, use_bin_type=True)
    _decode_only_protocol_errors(payload)


@FUZZ
@given(st.data())
def test_from_dict_with_arbitrary_python_values(data):
    """The JSON path (from_dict) sees Python values msgpack cannot carry, like ints beyond 64 bits."""
    d = copy.deepcopy(data.draw(st.sampled_from(DICTS)))
    key = data.draw(st.sampled_from(sorted(d)))
    d[key] = data.draw(st.one_of(_JUNK, st.integers(-(10**400), 10**400)))
    try:
        msg = from_dict(d)
    except ProtocolError as exc:
        assert exc.field and exc.reason
    else:
        assert type(msg) in TYPE_NAMES


# -- the line's fast path against the field-by-field reader -------------------------------------------------------

_LINE_DICTS = [d for d in DICTS if d["type"] == "line"]


def _near_misses(v):
    """Values next to ``v`` that a sender might write instead: the other numeric type, a bool, the limits' edges."""
    out = [None, True, False, "1", b"\x00", [], {}, float("nan"), float("inf"), -1, 2**64]
    if type(v) is int:
        out += [float(v), v + 1, v - 1, -v, 2**32, 2**63]
    elif type(v) is float:
        out += [int(v), -v, v * 1.01, 1e300, -0.0]
    elif type(v) is list:
        out += [tuple(v), v[:-1], v + v[-1:], [float(x) if type(x) is int else x for x in v]]
        out += [[int(x) if type(x) is float else x for x in v], [True if x == 1 else x for x in v]]
    elif type(v) is bytes:
        out += [bytearray(v), v[:-1], v + b"\x00", np.full(len(v) // 4, np.nan, "<f4").tobytes()]
    return out


def _leaves(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix + (k,), v
            yield from _leaves(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield prefix + (i,), v


def _same_line(a, b) -> bool:
    fa, fb = to_dict(a, arrays=True), to_dict(b, arrays=True)
    return fa == fb and type(a.data) is type(b.data)


def _agree(d) -> None:
    """The fast path gives the field-by-field reader's line, or None where that reader refuses (or must name it)."""
    from smarttrack.protocol import codec
    from smarttrack.protocol.fields import Fields

    fast = codec._line_fast(d)
    try:
        slow = codec._line_by_field(Fields(d, ""))
    except ProtocolError:
        assert fast is None, "the fast path took a line the field-by-field reader refuses"
        return
    if fast is not None:
        assert _same_line(fast, slow)


def test_line_fast_path_takes_the_common_lines():
    from smarttrack.protocol import codec

    for d in _LINE_DICTS:
        line = codec._line_fast(copy.deepcopy(d))
        assert line is not None and _same_line(line, from_dict(d))


def test_line_fast_path_agrees_on_every_near_miss():
    for d in _LINE_DICTS:
        for path, value in list(_leaves(d)):
            for other in _near_misses(value):
                m = copy.deepcopy(d)
                parent = _node(m, path[:-1])
                parent[path[-1]] = other
                _agree(m)
            m = copy.deepcopy(d)
            parent = _node(m, path[:-1])
            del parent[path[-1]]
            _agree(m)


@FUZZ
@given(st.integers(0, len(_LINE_DICTS) - 1), st.lists(_MUTATION, min_size=1, max_size=3))
def test_line_fast_path_agrees_under_mutation(which, mutations):
    _agree(_mutated(_LINE_DICTS[which], mutations))


def test_line_fast_path_refuses_a_bool_for_a_one():
    """``[True, n] == [1, n]`` in Python: the shape is compared item by item, as the field reader reads it."""
    from smarttrack.protocol import codec

    d = copy.deepcopy(_LINE_DICTS[0])
    d["data"] = to_dict(make_line(make_header(n_coils=1, n_samples=32), 0, 0, 0, 0, _RNG), arrays=True)["data"]
    d["active_channels"] = 1
    assert codec._line_fast(copy.deepcopy(d)) is not None
    d["data"]["shape"][0] = True
    _agree(d)
    d["active_channels"] = True
    _agree(d)
