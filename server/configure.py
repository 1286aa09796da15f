"""Pipelines for headers: the cache directory they fill, how long configuring takes, and preparing ahead.

A pipeline configured for a header the cache has not seen simulates its FORECAST templates (seconds per
plane) and plans its FFTs; one the cache knows loads them. :class:`PipelineFactory` builds the configured
pipeline of a session (on its worker thread) under one cache directory, and :class:`ConfigureEstimator`
says beforehand how long that will take, from whether the templates are cached, whether this process
has planned FFTs of that size already, and the configure times measured so far (kept in
``<cache>/configure-times.json`` across restarts). :func:`prepare` configures a pipeline for a header
ahead of a procedure (``smart-client prepare``, ``smart-server --prepare``) and reports what it built.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from smarttrack.forward.provider import template_path
from smarttrack.pipelines.cache import CACHE_KINDS, cache_subdir, default_cache_dir
from smarttrack.pipelines.frame import Frame
from smarttrack.protocol.messages import SequenceHeader

from .budget import ResourceEstimate, estimate_resources

log = logging.getLogger(__name__)

__all__ = [
    "ConfigureEstimate",
    "ConfigureEstimator",
    "PipelineFactory",
    "PrepareReport",
    "prepare",
    "read_header_file",
    "templates_cached",
]

TIMES_FILE = "configure-times.json"
# Until a category has been measured (development machine, paper protocol, one plane): a template simulated
# per plane 2.4-3 s, FFTW MEASURE planning 0.6 s and density weights 0.3 s in a fresh process, 0.3 s after.
DEFAULT_TEMPLATE_BUILD_S = 3.0
DEFAULT_FRESH_PROCESS_S = 1.0
DEFAULT_WARM_PROCESS_S = 0.3
DEFAULT_REPEATED_S = 0.1  # measured: 0.09 s for the paper protocol configured a second time (spheres chain)
_HISTORY = 8  # measurements kept per category

# FFTW keeps its planning (wisdom) per process, by transform size: a matrix planned once plans instantly again.
_planned_lock = threading.Lock()
_planned_matrices: set[tuple[int, ...]] = set()
_configured_hashes: set[str] = set()  # reconstructions configured in this process (their operators shared)


def templates_cached(chain: Any, header: SequenceHeader, cache_dir: str | os.PathLike | None) -> bool | None:
    """Whether the cache holds the chain's templates for every plane of ``header`` (None: it uses none).

    Looks for the files the template provider would read (``forward.provider.template_path``), so an
    estimate never pays for opening them.
    """
    config = getattr(chain, "template", None)
    if config is None:
        return None
    folder = cache_subdir(cache_dir, "templates")
    try:
        return all(
            template_path(folder, config.device, config.params, header, plane, config.settings).exists()
            for plane in range(len(header.planes))
        )
    except (KeyError, TypeError, ValueError):  # a device the chain cannot build: configure will say so
        return False


@dataclass(frozen=True)
class ConfigureEstimate:
    """How long configuring a pipeline for a header should take, and why.

    Attributes
    ----------
    estimate_s : float
        Expected wall time of the configuration.
    templates_cached : bool or None
        The cache holds the templates (None: the chain simulates none).
    fftw_planned : bool
        This process has planned FFTs for this matrix already.
    measured : bool
        From configure times measured before (else from the defaults of the development machine).
    repeated : bool
        This process has configured this reconstruction (hash) before: its spreading operators are shared
        (pipelines.incremental.OPERATORS), which is most of a warm configuration.
    """

    estimate_s: float
    templates_cached: bool | None
    fftw_planned: bool
    measured: bool
    repeated: bool = False

    @property
    def category(self) -> str:
        """``cold`` / ``warm`` (templates) + ``-fresh`` / ``-planned`` / ``-repeated`` (process)."""
        cache = "cold" if self.templates_cached is False else "warm"
        process = "repeated" if self.repeated else "planned" if self.fftw_planned else "fresh"
        return f"{cache}-{process}"

    @property
    def cache(self) -> str:
        """``hit``, ``miss`` or ``none`` (no templates), for events and status."""
        return {True: "hit", False: "miss", None: "none"}[self.templates_cached]


class ConfigureEstimator:
    """Configure-time estimates per category, from measurements (persisted in the cache) or defaults.

    Thread-safe: sessions configure on their own worker threads.

    Parameters
    ----------
    cache_dir : path or None
        The cache root; its ``configure-times.json`` keeps measurements across restarts (None: default).
    """

    def __init__(self, cache_dir: str | os.PathLike | None = None):
        self.root = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        self.path = self.root / TIMES_FILE
        self._lock = threading.Lock()
        self._times: dict[str, list[float]] = self._load()
        self.n_hits = 0
        self.n_misses = 0
        self.last_configure_s: float | None = None

    def _load(self) -> dict[str, list[float]]:
        try:
            data = json.loads(self.path.read_text())
            return {str(k): [float(x) for x in v][-_HISTORY:] for k, v in data.items() if isinstance(v, list)}
        except FileNotFoundError:
            return {}
        except (OSError, ValueError, TypeError) as exc:
            log.warning("ignoring unreadable %s: %s", self.path, exc)
            return {}

    def estimate(self, chain: Any, header: SequenceHeader) -> ConfigureEstimate:
        """The estimate for configuring ``chain`` for ``header`` now, in this process."""
        cached = templates_cached(chain, header, self.root)
        with _planned_lock:
            planned = tuple(header.matrix) in _planned_matrices
            repeated = header.reconstruction_hash() in _configured_hashes
        probe = ConfigureEstimate(0.0, cached, planned, False, repeated)
        n_planes = len(header.planes)
        with self._lock:
            seen = list(self._times.get(probe.category, ()))
        if seen:
            # Cold configure times are per plane (each plane simulates its template).
            scale = n_planes if cached is False else 1
            return ConfigureEstimate(statistics.median(seen) * scale, cached, planned, True, repeated)
        base = DEFAULT_REPEATED_S if repeated else DEFAULT_WARM_PROCESS_S if planned else DEFAULT_FRESH_PROCESS_S
        if cached is False:
            base += DEFAULT_TEMPLATE_BUILD_S * n_planes
        return ConfigureEstimate(base, cached, planned, False, repeated)

    def record(self, estimate: ConfigureEstimate, header: SequenceHeader, configure_s: float) -> None:
        """Count a configuration (cache hit or miss) and keep its measured time for later estimates."""
        with _planned_lock:
            _planned_matrices.add(tuple(header.matrix))
            _configured_hashes.add(header.reconstruction_hash())
        value = configure_s / len(header.planes) if estimate.templates_cached is False else configure_s
        with self._lock:
            if estimate.templates_cached is False:
                self.n_misses += 1
            elif estimate.templates_cached:
                self.n_hits += 1
            self.last_configure_s = configure_s
            times = self._times.setdefault(estimate.category, [])
            times.append(round(value, 4))
            del times[:-_HISTORY]
            snapshot = json.dumps(self._times, indent=1, sort_keys=True)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            tmp = self.path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(snapshot)
            tmp.replace(self.path)
        except OSError as exc:  # a read-only cache still serves; the estimate just forgets
            log.warning("cannot keep configure times in %s: %s", self.path, exc)

    def snapshot(self) -> dict[str, Any]:
        """JSON-like state for the status queryable."""
        with self._lock:
            return {
                "cache_hits": self.n_hits,
                "cache_misses": self.n_misses,
                "last_configure_s": self.last_configure_s,
                "measured_s": {k: list(v) for k, v in self._times.items()},
            }


class PipelineFactory:
    """Builds the configured :class:`~smarttrack.pipelines.chain.Pipeline` of each session, under one cache.

    Parameters
    ----------
    chain : Chain
        From :func:`~smarttrack.pipelines.chain.load_chain`.
    cache_dir : path or None
        The cache root (None: :func:`~smarttrack.pipelines.cache.default_cache_dir`).
    """

    def __init__(self, chain: Any, cache_dir: str | os.PathLike | None = None):
        self.chain = chain
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        self.estimator = ConfigureEstimator(self.cache_dir)

    def estimate(self, header: SequenceHeader) -> ConfigureEstimate:
        return self.estimator.estimate(self.chain, header)

    def resources(self, header: SequenceHeader, max_queued_frames: int = 2) -> ResourceEstimate:
        """Memory and per-frame compute of this chain's pipeline for ``header`` (nothing is allocated)."""
        cached = templates_cached(self.chain, header, self.cache_dir)
        return estimate_resources(self.chain, header, max_queued_frames, templates_cached=cached)

    def configure(self, header: SequenceHeader) -> tuple[Any, float]:
        """A Pipeline configured for ``header`` and the seconds it took (measured and recorded)."""
        from smarttrack.pipelines.chain import Pipeline

        estimate = self.estimate(header)
        t0 = time.perf_counter()
        pipeline = Pipeline(
            self.chain, cache_dir=self.cache_dir, state_dir=cache_subdir(self.cache_dir, "tracker_state")
        )
        pipeline.configure(header)
        seconds = time.perf_counter() - t0
        self.estimator.record(estimate, header, seconds)
        return pipeline, seconds

    def __call__(self, header: SequenceHeader) -> Callable[[Frame], Any]:
        """``header -> process(frame)``, the session's processor factory (runs on its worker thread); the
        function's ``on_line`` is the pipeline's per-line work (server/worker.py queues the lines)."""
        return PipelineProcessor(self.configure(header)[0])


class PipelineProcessor:
    """A configured Pipeline as the worker's processor: ``process(frame)`` (the poses), ``after_pose()`` (the
    rest of that frame: images; server/worker.py ``Processed.complete``) and ``on_line(line)``."""

    def __init__(self, pipeline: Any):
        self.pipeline = pipeline
        self.on_line = pipeline.on_line if pipeline.handles_lines else None
        self.after_pose = pipeline.after_pose

    def __call__(self, frame: Frame) -> Any:
        return self.pipeline.process_pose(frame)


@dataclass
class PrepareReport:
    """What :func:`prepare` did for one header."""

    measurement_uid: str
    header_hash: str
    matrix: tuple[int, ...]
    n_planes: int
    chain: str
    cache_dir: str
    templates: str  # hit / miss / none, before preparing
    configure_s: float
    warm_configure_s: float | None
    created: list[tuple[str, int]] = field(default_factory=list)  # (path under cache_dir, bytes)
    fftw_wisdom: str = ""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def text(self) -> str:
        head = (
            f"prepared {self.measurement_uid} (hash {self.header_hash}, {self.matrix[0]}x{self.matrix[1]}, "
            f"{self.n_planes} plane{'s' if self.n_planes > 1 else ''}) for chain {self.chain}: configured in "
            f"{self.configure_s:.2f} s (templates: {self.templates})"
        )
        lines = [head]
        if self.warm_configure_s is not None:
            lines.append(f"  a server that prepared it configures a session in {self.warm_configure_s:.2f} s")
        lines.append(
            f"  cache {self.cache_dir}: "
            + (
                f"{len(self.created)} new file{'s' if len(self.created) != 1 else ''}"
                if self.created
                else "nothing new"
            )
        )
        lines += [f"    {path} ({size / 2**20:.1f} MiB)" for path, size in self.created]
        if self.fftw_wisdom:
            lines.append(f"  fftw: {self.fftw_wisdom}")
        return "\n".join(lines)


def _cache_files(root: Path) -> dict[str, int]:
    out = {}
    for kind in CACHE_KINDS:
        folder = root / kind
        if folder.is_dir():
            for p in folder.rglob("*"):
                if p.is_file():
                    out[str(p.relative_to(root))] = p.stat().st_size
    return out


def prepare(factory: PipelineFactory, header: SequenceHeader, measure_warm: bool = True) -> PrepareReport:
    """Configure a pipeline for ``header`` so that its templates, weights and plans are cached.

    Parameters
    ----------
    factory : PipelineFactory
        Its chain and cache directory; its estimator records the configure time.
    header : SequenceHeader
        The protocol to prepare for.
    measure_warm : bool
        Configure a second time, to report what a session of a prepared process will take.

    Raises
    ------
    ConfigureError
        The chain cannot serve ``header``.
    """
    from smarttrack.pipelines import fftw_wisdom

    before = _cache_files(factory.cache_dir)
    estimate = factory.estimate(header)
    _, configure_s = factory.configure(header)
    warm_s = factory.configure(header)[1] if measure_warm else None
    after = _cache_files(factory.cache_dir)
    created = sorted((p, n) for p, n in after.items() if p not in before)
    support = fftw_wisdom.probe()
    return PrepareReport(
        measurement_uid=header.measurement_uid,
        header_hash=header.reconstruction_hash(),
        matrix=tuple(header.matrix),
        n_planes=len(header.planes),
        chain=factory.chain.name,
        cache_dir=str(factory.cache_dir),
        templates=estimate.cache,
        configure_s=configure_s,
        warm_configure_s=warm_s,
        created=created,
        fftw_wisdom=f"planning is kept for this process only: {support.reason}",
    )


def read_header_file(path: str | os.PathLike) -> SequenceHeader:
    """A SequenceHeader from a ``.json`` file (the protocol's dict form) or from an MRD file's header.

    Raises
    ------
    OSError
        The file cannot be read.
    ValueError
        It holds no valid header (ProtocolError names the field).
    """
    path = Path(path)
    if path.suffix.lower() == ".json":
        from smarttrack.protocol.codec import header_from_dict

        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON: {exc}") from exc
        return header_from_dict(data)
    from smarttrack.protocol.mrd import read_mrd

    header, lines = read_mrd(path)
    lines.close()
    return header
