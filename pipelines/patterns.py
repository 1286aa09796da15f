"""Sampling patterns: the set of spokes of a frame, and what the stages compute once per pattern.

A frame's k-space sampling is fixed by its spokes, not by its profile numbers: every profile ``j`` is the
line ``k[s] = (s - c[e, j]) / n * (cos, sin)(angle[j])`` of the working readout (oversampling removed,
``c`` the raw centre over the oversampling). A :class:`Pattern` is one such set, keyed by the rounded
angles, centres and TR order of its profiles (plane-independent); frames that repeat a pattern (the 16
bit-reversed patterns of the paper protocol) find everything in the :class:`PatternCache`, a bounded LRU.
A new pattern (every frame of a golden-angle stream) is built once: its points, its density weights and,
as stages ask for them, its per-plane template samples, its motion-compensation phases and so on.

Echoes with different centres (a bipolar readout whose reversed echoes sit off centre) sample different
points: a pattern groups its echoes by identical points (:class:`EchoGroup`), and each group gets its own
weights and its own batched NUFFT.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from smarttrack.protocol.messages import SequenceHeader

from .frame import tau_from_tr_index
from .nufft import NufftPoints

__all__ = [
    "DcfDiskCache",
    "EchoGroup",
    "Pattern",
    "PatternCache",
    "pattern_key",
    "spoke_points",
]

log = logging.getLogger(__name__)

# Resolution of the pattern key: float32 traj gives angles to ~1e-7 rad and centres to ~1e-4 samples, and
# a spoke 1e-6 rad or 1e-3 samples off changes a 192-sample readout's k by far less than finufft's eps.
ANGLE_STEPS_PER_RAD = 1e6
CENTER_STEPS_PER_SAMPLE = 1e3

# density weights of one echo group: (k (P, n, 2), angles (P,), working centres (P,)) -> (P, n) float32
DcfFunction = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _quantized(values: np.ndarray, steps: float) -> bytes:
    # integers: no -0.0 / 0.0 distinction, and cheaper than np.round (the key is made every frame)
    return (np.asarray(values, dtype=np.float64) * steps).round().astype(np.int64).tobytes()


def pattern_key(angles_rad: np.ndarray, centers: np.ndarray, tr_index: np.ndarray) -> tuple:
    """Hashable key of a set of spokes: quantized angles ``(P,)``, centres ``(n_echoes, P)`` and TR order."""
    centers = np.asarray(centers)
    return (
        centers.shape,
        _quantized(angles_rad, ANGLE_STEPS_PER_RAD),
        _quantized(centers, CENTER_STEPS_PER_SAMPLE),
        np.asarray(tr_index, dtype=np.int64).tobytes(),
    )


def spoke_points(angles_rad: np.ndarray, centers: np.ndarray, n_samples: int) -> np.ndarray:
    """Forward-order k ``(P, n_samples, 2)`` float64 of spokes with per-spoke (fractional) centres ``(P,)``."""
    angles = np.asarray(angles_rad, dtype=np.float64)
    r = (np.arange(n_samples, dtype=np.float64)[None, :] - np.asarray(centers, dtype=np.float64)[:, None]) / n_samples
    return np.stack([r * np.cos(angles)[:, None], r * np.sin(angles)[:, None]], axis=-1)


class EchoGroup:
    """The echoes of a pattern that sample the same points.

    Attributes
    ----------
    echoes : tuple of int
        Echo indices, ascending.
    centers : (P,) float64
        k = 0 of each spoke on the working readout.
    k : (P, n_samples, 2) float64
        Working-readout k (cycles/pixel).
    points : NufftPoints
        ``k`` for finufft (held while a plan uses them).
    dcf : (P, n_samples) float32
        Density weights, zero beyond ``|k| = 0.5``.
    """

    def __init__(self, echoes: tuple[int, ...], angles_rad: np.ndarray, centers: np.ndarray, n_samples: int):
        self.echoes = echoes
        self.centers = centers
        self.k = spoke_points(angles_rad, centers, n_samples)
        self.points = NufftPoints(self.k)
        self.dcf: np.ndarray | None = None

    @property
    def contiguous(self) -> slice | None:
        """The echoes as a slice when they are consecutive (no fancy-index copy of the data)."""
        e = self.echoes
        return slice(e[0], e[-1] + 1) if e == tuple(range(e[0], e[-1] + 1)) else None


class Pattern:
    """One set of spokes and what the stages derived from it (see the module docstring).

    Attributes
    ----------
    key : tuple
        :func:`pattern_key`.
    angles_rad : (P,) float64
        Spoke directions.
    centers : (n_echoes, P) float64
        Working-readout k = 0 of every line.
    tr_index : (P,) int64
        TR of each profile within the frame; ``tau_s`` (P,) its time from the frame's mid-time.
    groups : tuple of EchoGroup
        Echoes by identical points; ``echo_group[e]`` is the group of echo ``e``.
    dcf : (n_echoes, P, n_samples) float32
        Density weights per echo (read-only; a broadcast view when all echoes share the points). They may
        be replaced once (first-sight weights made precise): read them per frame, never memoize them.
    """

    def __init__(
        self,
        key: tuple,
        angles_rad: np.ndarray,
        centers: np.ndarray,
        tr_index: np.ndarray,
        n_samples: int,
        tr_ms: float,
    ):
        self.key = key
        self.angles_rad = np.asarray(angles_rad, dtype=np.float64)
        self.centers = np.asarray(centers, dtype=np.float64)
        self.tr_index = np.asarray(tr_index, dtype=np.int64)
        self.tau_s = tau_from_tr_index(self.tr_index, tr_ms)
        self.n_samples = n_samples
        rows = (self.centers * CENTER_STEPS_PER_SAMPLE).round().astype(np.int64)
        groups: dict[bytes, list[int]] = {}
        for e in range(rows.shape[0]):
            groups.setdefault(rows[e].tobytes(), []).append(e)
        self.groups = tuple(
            EchoGroup(tuple(g), self.angles_rad, self.centers[g[0]], n_samples) for g in groups.values()
        )
        self.echo_group = np.empty(rows.shape[0], np.int64)
        for i, g in enumerate(self.groups):
            self.echo_group[list(g.echoes)] = i
        self.dcf: np.ndarray | None = None
        self.precise = True  # False while the weights are a cheaper first-sight estimate
        self._memo: dict[Any, Any] = {}

    @property
    def n_profiles(self) -> int:
        return int(self.angles_rad.size)

    @property
    def n_echoes(self) -> int:
        return int(self.centers.shape[0])

    def group_of(self, echo: int) -> EchoGroup:
        return self.groups[int(self.echo_group[echo])]

    def set_dcf(self, per_group: list[np.ndarray]) -> None:
        """Store each group's ``(P, n_samples)`` float32 weights and the per-echo view."""
        shape = (self.n_profiles, self.n_samples)
        weights = []
        for g, w in zip(self.groups, per_group, strict=True):
            if w.shape != shape:
                raise ValueError(f"density weights {w.shape} for a pattern of {shape}")
            dcf = np.ascontiguousarray(w, dtype=np.float32)
            dcf.setflags(write=False)
            g.dcf = dcf
            weights.append(dcf)
        if len(weights) == 1:
            self.dcf = np.broadcast_to(weights[0], (self.n_echoes, *shape))
        else:
            self.dcf = np.stack([weights[int(self.echo_group[e])] for e in range(self.n_echoes)])
            self.dcf.setflags(write=False)

    def memo(self, name: Any, build: Callable[[], Any]) -> Any:
        """``build()`` once per pattern under ``name`` (template samples of a plane, phases, weights, ...)."""
        try:
            return self._memo[name]
        except KeyError:
            value = self._memo[name] = build()
            return value


class DcfDiskCache:
    """Density weights of patterns on disk: one ``.npy`` per pattern under ``directory``.

    The file name hashes the header's reconstruction hash, the pattern's spokes (angles and working
    centres, quantized as in the key), the working readout length, the image shape and the DCF parameters,
    so a file is only ever read back for the same weights. Writes are atomic (temporary file, rename).
    """

    def __init__(self, directory: str | os.PathLike, header: SequenceHeader, params: str):
        self.directory = Path(directory)
        self._prefix = f"{header.reconstruction_hash()}|{params}|".encode()

    def path(self, pattern: Pattern, shape: tuple[int, int]) -> Path:
        h = hashlib.sha256(self._prefix)
        h.update(repr((pattern.n_samples, shape, pattern.centers.shape)).encode())
        h.update(pattern.key[1])
        h.update(pattern.key[2])
        return self.directory / f"{h.hexdigest()[:32]}.npy"

    def load(self, pattern: Pattern, shape: tuple[int, int]) -> list[np.ndarray] | None:
        path = self.path(pattern, shape)
        try:
            stacked = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("ignoring unreadable density cache file %s: %s", path, exc)
            return None
        want = (len(pattern.groups), pattern.n_profiles, pattern.n_samples)
        if stacked.shape != want or stacked.dtype != np.float32:
            log.warning(
                "ignoring density cache file %s: %s %s, expected %s float32", path, stacked.shape, stacked.dtype, want
            )
            return None
        return list(stacked)

    def save(self, pattern: Pattern, shape: tuple[int, int], per_group: list[np.ndarray]) -> None:
        path = self.path(pattern, shape)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
            with open(tmp, "wb") as fh:
                np.save(fh, np.stack(per_group).astype(np.float32), allow_pickle=False)
            os.replace(tmp, path)
        except OSError as exc:  # a read-only or full cache must not stop the reconstruction
            log.warning("cannot write density cache file %s: %s", path, exc)


class PatternCache:
    """Bounded LRU of :class:`Pattern` s, each built once with its points and density weights.

    Parameters
    ----------
    n_samples : int
        Working readout length.
    decimation : int
        Raw samples per working sample (the removed oversampling): a raw centre ``c`` is ``c / decimation``.
    shape : (ny, nx)
        Recon image shape (the density weights' grid).
    tr_ms : float
        TR, for each profile's time within its frame.
    dcf : callable
        ``dcf(k (P, n, 2), angles (P,), working centres (P,)) -> (P, n) float32`` for one echo group.
    first_sight : callable, optional
        A cheaper ``dcf`` for a pattern first met while streaming (``get(..., precise=False)``); a pattern
        met a second time repeats, and gets ``dcf``'s weights then. None: ``dcf`` from the start.
    capacity : int
        Patterns kept; the least recently used goes first.
    disk : DcfDiskCache, optional
        Where ``dcf``'s weights are read from and written to; ``disk_writes`` bounds the writes.

    Attributes
    ----------
    counters : collections.Counter
        ``hits``, ``misses``, ``evictions``, ``dcf_computed`` (by ``dcf``), ``dcf_first_sight``,
        ``dcf_refined`` (first-sight weights replaced on a repeat), ``dcf_disk_hits``, ``dcf_disk_writes``.
    """

    def __init__(
        self,
        n_samples: int,
        decimation: int,
        shape: tuple[int, int],
        tr_ms: float,
        dcf: DcfFunction,
        first_sight: DcfFunction | None = None,
        capacity: int = 64,
        disk: DcfDiskCache | None = None,
        disk_writes: int = 64,
    ):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.n_samples = n_samples
        self.decimation = decimation
        self.shape = shape
        self.tr_ms = tr_ms
        self.capacity = capacity
        self._dcf = dcf
        self._first_sight = first_sight
        self._disk = disk
        self._disk_writes_left = disk_writes
        self._patterns: OrderedDict[tuple, Pattern] = OrderedDict()
        self._tables: dict[tuple, Pattern] = {}
        self.counters: Counter[str] = Counter()

    def __len__(self) -> int:
        return len(self._patterns)

    def __iter__(self) -> Iterator[Pattern]:
        return iter(list(self._patterns.values()))

    def get(
        self, angles_rad: np.ndarray, centers_raw: np.ndarray, tr_index: np.ndarray, precise: bool = False
    ) -> Pattern:
        """The pattern of these spokes (raw forward centres ``(n_echoes, P)``), built on first sight.

        ``precise``: give a new pattern ``dcf``'s weights at once (configure-time warm-up), not the
        first-sight ones.
        """
        centers = np.asarray(centers_raw, dtype=np.float64) / self.decimation
        key = pattern_key(angles_rad, centers, tr_index)
        pattern = self._patterns.get(key)
        if pattern is not None:
            self._patterns.move_to_end(key)
            self.counters["hits"] += 1
            if not pattern.precise:  # it repeats: worth the precise weights now
                pattern.set_dcf(self._weights(pattern, precise=True))
                self.counters["dcf_refined"] += 1
            return pattern
        self.counters["misses"] += 1
        pattern = Pattern(key, angles_rad, centers, tr_index, self.n_samples, self.tr_ms)
        pattern.set_dcf(self._weights(pattern, precise or self._first_sight is None))
        self._patterns[key] = pattern
        if len(self._patterns) > self.capacity:
            self._patterns.popitem(last=False)
            self.counters["evictions"] += 1
        return pattern

    def table(self, angles_rad: np.ndarray, centers_raw: np.ndarray) -> Pattern:
        """A pattern of many spokes kept outside the LRU (a whole header table, for a sliding window's
        weights), with ``dcf``'s weights; built once per (angles, centres)."""
        centers = np.asarray(centers_raw, dtype=np.float64) / self.decimation
        tr_index = np.zeros(np.asarray(angles_rad).size, np.int64)
        key = pattern_key(angles_rad, centers, tr_index)
        pattern = self._tables.get(key)
        if pattern is None:
            pattern = self._tables[key] = Pattern(key, angles_rad, centers, tr_index, self.n_samples, self.tr_ms)
            pattern.set_dcf(self._weights(pattern, precise=True))
        return pattern

    def _weights(self, pattern: Pattern, precise: bool) -> list[np.ndarray]:
        pattern.precise = precise
        if precise and self._disk is not None:
            cached = self._disk.load(pattern, self.shape)
            if cached is not None:
                self.counters["dcf_disk_hits"] += 1
                return cached
        fn = self._dcf if precise else self._first_sight
        assert fn is not None  # precise whenever there is no first-sight estimate (callers above)
        per_group = []
        for g in pattern.groups:
            w = np.array(fn(g.k, pattern.angles_rad, g.centers), dtype=np.float32)
            # Beyond the grid's Nyquist radius a sample would alias (finufft is periodic in k): no weight.
            w[np.einsum("psi,psi->ps", g.k, g.k) > 0.25 + 1e-9] = 0.0
            per_group.append(w)
        self.counters["dcf_computed" if precise else "dcf_first_sight"] += 1
        if precise and self._disk is not None and self._disk_writes_left > 0:
            self._disk_writes_left -= 1
            self._disk.save(pattern, self.shape, per_group)
            self.counters["dcf_disk_writes"] += 1
        return per_group
