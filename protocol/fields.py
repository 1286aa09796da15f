"""Typed, bounded reads from a decoded msgpack map; every failure is a ProtocolError naming the field."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any, Literal, overload

import numpy as np

from . import limits
from .errors import ProtocolError

_INT_TYPES = (int,)
_NUMBER_TYPES = (int, float)


class Fields:
    """A view of one msgpack map with a dotted path prefix for error messages.

    >>> Fields({"n": 3}, "header").integer("n", lo=1)
    3
    """

    def __init__(self, mapping: Any, path: str):
        if not isinstance(mapping, dict):
            raise ProtocolError(path or "<message>", f"expected a map, got {type(mapping).__name__}")
        self._m = mapping
        self._path = path

    @property
    def mapping(self) -> dict[str, Any]:
        """The map itself (for a reader that checks it in one pass, as the line's fast path does)."""
        return self._m

    def name(self, key: str) -> str:
        return f"{self._path}.{key}" if self._path else key

    def has(self, key: str) -> bool:
        return key in self._m and self._m[key] is not None

    def raw(self, key: str) -> Any:
        if key not in self._m:
            raise ProtocolError(self.name(key), "missing")
        return self._m[key]

    def integer(self, key: str, lo: int | None = None, hi: int | None = None, default: int | None = None) -> int:
        if default is not None and key not in self._m:
            return default
        v = self.raw(key)
        if type(v) is int and (lo is None or v >= lo) and (hi is None or v <= hi):
            return v  # the common case, checked at once (lines are the hot path)
        if isinstance(v, bool) or not isinstance(v, _INT_TYPES):
            raise ProtocolError(self.name(key), f"expected an integer, got {type(v).__name__}")
        if lo is not None and v < lo:
            raise ProtocolError(self.name(key), f"{v} is below the minimum {lo}")
        if hi is not None and v > hi:
            raise ProtocolError(self.name(key), f"{v} is above the maximum {hi}")
        return int(v)

    def number(
        self,
        key: str,
        lo: float | None = None,
        hi: float | None = None,
        default: float | None = None,
        positive: bool = False,
    ) -> float:
        if default is not None and key not in self._m:
            return default
        v = self.raw(key)
        return check_float(v, self.name(key), lo, hi, positive)

    def boolean(self, key: str, default: bool | None = None) -> bool:
        if default is not None and key not in self._m:
            return default
        v = self.raw(key)
        if not isinstance(v, bool):
            raise ProtocolError(self.name(key), f"expected a boolean, got {type(v).__name__}")
        return v

    def string(
        self,
        key: str,
        choices: Iterable[str] | None = None,
        default: str | None = None,
        max_chars: int = limits.MAX_STRING_CHARS,
    ) -> str:
        if default is not None and key not in self._m:
            return default
        v = self.raw(key)
        if not isinstance(v, str):
            raise ProtocolError(self.name(key), f"expected a string, got {type(v).__name__}")
        if len(v) > max_chars:
            raise ProtocolError(self.name(key), f"string of {len(v)} characters exceeds {max_chars}")
        if choices is not None and v not in choices:
            raise ProtocolError(self.name(key), f"{v[:64]!r} is not one of {sorted(choices)}")
        return v

    def items(self, key: str, min_items: int = 0, max_items: int = limits.MAX_LIST_ITEMS) -> list[Any]:
        v = self.raw(key)
        if not isinstance(v, list | tuple):
            raise ProtocolError(self.name(key), f"expected a list, got {type(v).__name__}")
        if not min_items <= len(v) <= max_items:
            raise ProtocolError(self.name(key), f"{len(v)} items, expected {min_items} to {max_items}")
        return list(v)

    # A fixed count of 2 or 3 (a plane point, a position) reads as a tuple of that length for the type checker.
    @overload
    def floats(
        self,
        key: str,
        n: Literal[2],
        min_items: int = 1,
        max_items: int = limits.MAX_LIST_ITEMS,
        lo: float | None = None,
        hi: float | None = None,
        positive: bool = False,
    ) -> tuple[float, float]: ...

    @overload
    def floats(
        self,
        key: str,
        n: Literal[3],
        min_items: int = 1,
        max_items: int = limits.MAX_LIST_ITEMS,
        lo: float | None = None,
        hi: float | None = None,
        positive: bool = False,
    ) -> tuple[float, float, float]: ...

    @overload
    def floats(
        self,
        key: str,
        n: int | None = None,
        min_items: int = 1,
        max_items: int = limits.MAX_LIST_ITEMS,
        lo: float | None = None,
        hi: float | None = None,
        positive: bool = False,
    ) -> tuple[float, ...]: ...

    def floats(
        self,
        key: str,
        n: int | None = None,
        min_items: int = 1,
        max_items: int = limits.MAX_LIST_ITEMS,
        lo: float | None = None,
        hi: float | None = None,
        positive: bool = False,
    ) -> tuple[float, ...]:
        items = self.items(
            key, min_items=n if n is not None else min_items, max_items=n if n is not None else max_items
        )
        # the common case at once: plain floats whose sum is finite are each finite
        if (
            lo is None
            and hi is None
            and not positive
            and all(type(x) is float for x in items)
            and math.isfinite(sum(items))
        ):
            return tuple(items)
        return tuple(check_float(x, f"{self.name(key)}[{i}]", lo, hi, positive) for i, x in enumerate(items))

    @overload
    def ints(self, key: str, n: Literal[2], lo: int | None = None, hi: int | None = None) -> tuple[int, int]: ...

    @overload
    def ints(self, key: str, n: int, lo: int | None = None, hi: int | None = None) -> tuple[int, ...]: ...

    def ints(self, key: str, n: int, lo: int | None = None, hi: int | None = None) -> tuple[int, ...]:
        items = self.items(key, min_items=n, max_items=n)
        out = []
        for i, x in enumerate(items):
            in_range = (lo is None or x >= lo) and (hi is None or x <= hi) if isinstance(x, int) else False
            if isinstance(x, bool) or not in_range:
                raise ProtocolError(f"{self.name(key)}[{i}]", f"expected an integer in [{lo}, {hi}], got {x!r}")
            out.append(int(x))
        return tuple(out)

    def bools(self, key: str, n: int) -> tuple[bool, ...]:
        items = self.items(key, min_items=n, max_items=n)
        for i, x in enumerate(items):
            if not isinstance(x, bool):
                raise ProtocolError(f"{self.name(key)}[{i}]", f"expected a boolean, got {type(x).__name__}")
        return tuple(items)

    def unit_vector(self, key: str) -> tuple[float, float, float]:
        v = self.floats(key, n=3)
        norm = math.sqrt(sum(x * x for x in v))
        if abs(norm - 1.0) > 1e-3:
            raise ProtocolError(self.name(key), f"expected a unit vector, got norm {norm:.6g}")
        return v

    def sub(self, key: str) -> Fields:
        return Fields(self.raw(key), self.name(key))

    def subs(self, key: str, max_items: int = limits.MAX_LIST_ITEMS, min_items: int = 0) -> list[Fields]:
        return [
            Fields(x, f"{self.name(key)}[{i}]")
            for i, x in enumerate(self.items(key, min_items=min_items, max_items=max_items))
        ]

    def scalar_map(self, key: str, default: dict | None = None) -> dict[str, Any]:
        """A flat map of string keys to scalars (str, int, float, bool)."""
        if default is not None and key not in self._m:
            return dict(default)
        v = self.raw(key)
        if not isinstance(v, dict) or len(v) > limits.MAX_MAP_ITEMS:
            raise ProtocolError(self.name(key), f"expected a map of at most {limits.MAX_MAP_ITEMS} items")
        for k, x in v.items():
            if not isinstance(k, str) or not isinstance(x, str | int | float | bool):
                raise ProtocolError(f"{self.name(key)}.{k}", f"expected a scalar, got {type(x).__name__}")
            if isinstance(x, float) and not math.isfinite(x):
                raise ProtocolError(f"{self.name(key)}.{k}", f"not finite: {x}")
        return dict(v)

    def tree(self, key: str, default: dict | None = None) -> dict[str, Any]:
        """A JSON-like nested map (bounded depth and size), e.g. a server configuration."""
        if default is not None and key not in self._m:
            return dict(default)
        v = self.raw(key)
        if not isinstance(v, dict):
            raise ProtocolError(self.name(key), f"expected a map, got {type(v).__name__}")
        _check_tree(v, self.name(key), 0)
        return v

    def as_tree(self) -> dict[str, Any]:
        """This whole map, checked as a JSON-like tree."""
        _check_tree(self._m, self._path, 0)
        return self._m

    @overload
    def array(
        self, key: str, dtype: str, ndim: int, max_elements: int, optional: Literal[False] = False, finite: bool = True
    ) -> np.ndarray: ...

    @overload
    def array(
        self, key: str, dtype: str, ndim: int, max_elements: int, optional: bool = False, finite: bool = True
    ) -> np.ndarray | None: ...

    def array(
        self, key: str, dtype: str, ndim: int, max_elements: int, optional: bool = False, finite: bool = True
    ) -> np.ndarray | None:
        """An array sent as ``{"dtype", "shape", "data"}`` with raw little-endian bytes; read-only view."""
        if optional and not self.has(key):
            return None
        f = self.sub(key)
        got = f.string("dtype", max_chars=16)
        if got != dtype:
            raise ProtocolError(f.name("dtype"), f"expected {dtype!r}, got {got!r}")
        shape = f.ints("shape", n=ndim, lo=0, hi=max_elements)
        n = math.prod(shape)
        if n > max_elements:
            raise ProtocolError(f.name("shape"), f"{shape} has {n} elements, more than {max_elements}")
        blob = f.raw("data")
        if not isinstance(blob, bytes | bytearray | memoryview):
            raise ProtocolError(f.name("data"), f"expected raw bytes, got {type(blob).__name__}")
        dt = np.dtype(dtype)
        if len(blob) != n * dt.itemsize:
            raise ProtocolError(
                f.name("data"), f"{len(blob)} bytes for shape {list(shape)} of {dtype}, expected {n * dt.itemsize}"
            )
        arr = np.frombuffer(blob, dtype=dt).reshape(shape)
        if finite and dt.kind in "fc" and not np.isfinite(arr).all():
            bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
            raise ProtocolError(self.name(key), f"{bad} non-finite values (NaN or inf)")
        return arr


def check_float(v: Any, name: str, lo: float | None = None, hi: float | None = None, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, _NUMBER_TYPES):
        raise ProtocolError(name, f"expected a number, got {type(v).__name__}")
    try:
        v = float(v)
    except OverflowError:  # a Python int (from JSON) beyond the float range
        raise ProtocolError(name, f"integer of {v.bit_length()} bits is too large for a float") from None
    if not math.isfinite(v):
        raise ProtocolError(name, f"not finite: {v}")
    if positive and v <= 0:
        raise ProtocolError(name, f"must be positive, got {v}")
    if lo is not None and v < lo:
        raise ProtocolError(name, f"{v} is below the minimum {lo}")
    if hi is not None and v > hi:
        raise ProtocolError(name, f"{v} is above the maximum {hi}")
    return v


def _check_tree(v: Any, name: str, depth: int) -> None:
    if depth > limits.MAX_NESTING:
        raise ProtocolError(name, f"nested deeper than {limits.MAX_NESTING}")
    if isinstance(v, dict):
        if len(v) > limits.MAX_MAP_ITEMS:
            raise ProtocolError(name, f"map of {len(v)} items exceeds {limits.MAX_MAP_ITEMS}")
        for k, x in v.items():
            if not isinstance(k, str):
                raise ProtocolError(name, f"map key {k!r} is not a string")
            _check_tree(x, f"{name}.{k}", depth + 1)
    elif isinstance(v, list):
        if len(v) > limits.MAX_MAP_ITEMS:
            raise ProtocolError(name, f"list of {len(v)} items exceeds {limits.MAX_MAP_ITEMS}")
        for i, x in enumerate(v):
            _check_tree(x, f"{name}[{i}]", depth + 1)
    elif isinstance(v, float):
        if not math.isfinite(v):
            raise ProtocolError(name, f"not finite: {v}")
    elif not (v is None or isinstance(v, str | int | bool)):
        raise ProtocolError(name, f"unsupported value of type {type(v).__name__}")
