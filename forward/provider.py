"""The template provider: a device's template at any radial spoke, interpolated from dense angular tables.

A FORECAST evaluation costs about half a second per echo whatever the number of k-points (spreading the
spins dominates), so a template per frame is out of reach but a dense table is nearly free. Per plane and
echo, :func:`build_table` evaluates the template (:class:`~smarttrack.forward.templates.DevicePerturbation`,
the same physics as :func:`~smarttrack.forward.templates.template_kspace`) on ``n_theta`` full radial
spokes at angles ``2 pi r / n_theta``, with the echo's k = 0 sample (``header.echo_center(e)``) and sample
times (:func:`~smarttrack.forward.timing.sample_times_s`), the readout padded by a few samples at each end.
:meth:`TemplateProvider.spokes` then serves any spoke by interpolating the table:

- in angle, periodic, with a 4-point cubic (Lagrange) kernel (or linear): at fixed sample index the time is
  fixed, and the template is a band-limited periodic function of the angle;
- along the readout, by the fractional sample shift, when a spoke's k = 0 is not the table's (an
  off-centre bipolar echo, a gradient-delay correction). The shift keeps each sample's own acquisition
  time, so a spoke ``d`` samples off the table's centre gets the template at ``d * dwell`` from its true
  sample time: the off-resonant spins near the device are ``2 pi f d dwell`` off in phase. An echo that is
  known to sit elsewhere gets a table of its own (``extra_centers``, or the header's
  ``echo_center_samples``), which is exact.

Angular sampling (:func:`choose_n_theta`). At one sample the template along the circle ``|k| = rho`` is
``sum_n c_n exp(-2 pi i rho r_n cos(theta - phi_n)) = sum_m (-i)^m J_m(2 pi rho r_n) exp(i m (theta -
phi_n))``, and ``J_m(x)`` vanishes quickly for ``|m| > x``: the angular bandwidth is ``m_max = 2 pi rho_max
R`` for spins within ``R`` pixels of the FOV centre (the corner of the simulation box) and ``rho_max`` the
largest ``|k|`` of the padded table. Nyquist is ``2 m_max`` angles; a local kernel needs the table
:data:`ANGULAR_OVERSAMPLING` times denser. When the header's angles lie on a uniform grid of ``M``
divisions of the circle (the bit-reversed tables: multiples of pi / 192 on the paper protocol, ``M =
384``), ``n_theta`` is the smallest multiple of ``M`` at or above that minimum, so every spoke of the
header is a table row, served exactly; otherwise it is at least :data:`DENSE_N_THETA`.

Tables are cached on disk (:func:`load_or_build`): npz + JSON metadata, keyed by the device's parameter
hash, the header's reconstruction hash, the plane and the settings.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from smarttrack.protocol.messages import SequenceHeader
from smarttrack.protocol.trajectory import radial_trajectory

from .devices import DeviceModel, make_device
from .progress import Progress, progress_bar
from .spins import SimulationGrid
from .templates import (
    DEFAULT_EPS,
    DEFAULT_T2STAR_MS,
    DevicePerturbation,
    TemplateTable,
    header_fields,
    padded_sample_times_s,
    physics_settings,
)

__all__ = [
    "ANGULAR_OVERSAMPLING",
    "DENSE_N_THETA",
    "INTERPOLATIONS",
    "TableSettings",
    "TemplateProvider",
    "angular_grid_divisions",
    "box_radius_px",
    "build_table",
    "choose_n_theta",
    "load_or_build",
    "nyquist_n_theta",
    "table_from_function",
    "template_path",
]

logger = logging.getLogger(__name__)

# Table angles per Nyquist angle. The cubic kernel's error falls 16x per doubling: on the paper protocol's
# needle template 5e-3 at Nyquist (96 angles), 3e-5 at 4x (384), FORECAST's own 2.6e-6 at 8x; linear is 8e-4
# at 4x (forward/README.md, "Provider").
ANGULAR_OVERSAMPLING = 4.0
# A header whose angles are on no uniform grid (golden angle, a measured traj) is always interpolated: at 8x
# Nyquist the cubic error is FORECAST's own on the paper protocol.
DENSE_N_THETA = 768
# A finer common grid of the header's angles is treated as no grid: a table that large would buy exact header
# spokes the dense table already serves at FORECAST's precision.
MAX_GRID_DIVISIONS = 4 * DENSE_N_THETA
DEFAULT_MAX_CENTER_SHIFT = 4.0  # samples a spoke's k = 0 may sit from its table's
INTERPOLATIONS = ("cubic", "linear")
_SNAP = 1e-6  # fractions of a table step or sample below this are rounding, served exactly

# A template function for table_from_function: (plane, echo, k (..., 2) cycles/pixel, t (...) s) -> complex.
TemplateFunction = Callable[[int, int, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class TableSettings:
    """What a table depends on besides the device and the header.

    Parameters
    ----------
    grid : SimulationGrid
        Spin grid of the FORECAST simulation.
    t2star_ms : float or None
        T2* of the uniform background (None: no decay).
    eps : float
        finufft tolerance of the template transforms.
    n_theta : int or None
        Angles of the table over [0, 2 pi); None: :func:`choose_n_theta`.
    max_center_shift : float
        How many samples a spoke's k = 0 may sit from its table's (sets the readout padding).
    extra_centers : tuple of (echo, center)
        More k = 0 positions that get exact tables of their own (raw forward samples).
    b0_gradient_hz_per_mm : (3,) float
        The background's B0 gradient about the device, scanner (x, y, z), Hz/mm
        (:class:`~smarttrack.forward.templates.DevicePerturbation`); none by default.
    """

    grid: SimulationGrid = SimulationGrid()
    t2star_ms: float | None = DEFAULT_T2STAR_MS
    eps: float = DEFAULT_EPS
    n_theta: int | None = None
    max_center_shift: float = DEFAULT_MAX_CENTER_SHIFT
    extra_centers: tuple[tuple[int, float], ...] = ()
    b0_gradient_hz_per_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.t2star_ms is not None and not (math.isfinite(self.t2star_ms) and self.t2star_ms > 0):
            raise ValueError(f"t2star_ms must be a positive number of ms (or None), got {self.t2star_ms}")
        if not 1e-12 <= self.eps <= 0.1:
            raise ValueError(f"eps must be in [1e-12, 0.1], got {self.eps}")
        if self.n_theta is not None and not (isinstance(self.n_theta, int) and 8 <= self.n_theta <= 65536):
            raise ValueError(f"n_theta must be an integer in [8, 65536] (or None), got {self.n_theta!r}")
        if not 0 <= self.max_center_shift <= 64:
            raise ValueError(f"max_center_shift must be in [0, 64] samples, got {self.max_center_shift}")
        for item in self.extra_centers:
            if len(item) != 2 or int(item[0]) != item[0] or item[0] < 0 or not math.isfinite(item[1]):
                raise ValueError(f"extra_centers holds (echo >= 0, finite centre) pairs, got {item!r}")
        g = self.b0_gradient_hz_per_mm
        if len(g) != 3 or not all(math.isfinite(v) and abs(v) <= 1000 for v in g):
            raise ValueError(f"b0_gradient_hz_per_mm must be 3 finite values within +-1000 Hz/mm, got {g!r}")

    @property
    def pad(self) -> int:
        """Readout padding of the tables: the shift plus the cubic kernel's reach."""
        return int(math.ceil(self.max_center_shift)) + 2

    def to_dict(self) -> dict:
        """As JSON values, ``n_theta`` unresolved (None: chosen per header)."""
        return {
            **physics_settings(self.grid, self.t2star_ms, self.eps, self.b0_gradient_hz_per_mm),
            "n_theta": self.n_theta,
            "max_center_shift": float(self.max_center_shift),
            "extra_centers": sorted([int(e), float(c)] for e, c in self.extra_centers),
        }

    def resolved(self, header: SequenceHeader) -> dict:
        """:meth:`to_dict` with ``n_theta`` as it is for ``header``: what a table file records."""
        n_theta = self.n_theta if self.n_theta is not None else choose_n_theta(header, self.grid, self.pad)
        return {**self.to_dict(), "n_theta": n_theta}

    def key(self) -> str:
        """File-name suffix: empty for the defaults, else ``-s`` and a hash of :meth:`to_dict`."""
        if self == TableSettings():
            return ""
        return "-s" + hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:8]


def angular_grid_divisions(angles_rad: Sequence[float], max_divisions: int = MAX_GRID_DIVISIONS) -> int | None:
    """The smallest ``M`` such that every angle is a multiple of ``2 pi / M`` (None: none up to ``max_divisions``).

    The bit-reversed radial tables of the paper protocol give 384 (multiples of pi / 192).
    """
    divisions = 1
    for turns in np.unique(np.round(np.mod(np.asarray(angles_rad, dtype=np.float64), 2 * np.pi) / (2 * np.pi), 15)):
        frac = Fraction(float(turns)).limit_denominator(max_divisions)
        if abs(float(frac) - turns) > 1e-10:
            return None
        divisions = math.lcm(divisions, frac.denominator)
        if divisions > max_divisions:
            return None
    return divisions


def box_radius_px(header: SequenceHeader, grid: SimulationGrid) -> float:
    """Distance from the FOV centre to the farthest spin of the simulation box, pixels (the ``R`` of Nyquist)."""
    n_u, n_v, _ = grid.shape(header.slice_thickness_mm)
    half = np.array([(n_u - 1) / 2, (n_v - 1) / 2]) * grid.spacing_mm / np.array(header.pixel_mm)
    return float(np.hypot(*half))


def nyquist_n_theta(header: SequenceHeader, grid: SimulationGrid, pad: int) -> float:
    """``2 m_max = 4 pi rho_max R``: the Nyquist angle count of a table (module docstring)."""
    center_max = max(header.echo_center(e) for e in range(header.n_echoes))
    center_min = min(header.echo_center(e) for e in range(header.n_echoes))
    rho_max = max(center_max + pad, header.n_samples - 1 - center_min + pad) / header.n_samples
    return 4 * np.pi * rho_max * box_radius_px(header, grid)


def choose_n_theta(
    header: SequenceHeader, grid: SimulationGrid, pad: int, oversampling: float = ANGULAR_OVERSAMPLING
) -> int:
    """Table angles for ``header``: a multiple of the header's angular grid at or above ``oversampling`` x
    Nyquist, so its own spokes are table rows; without a grid, at least :data:`DENSE_N_THETA`."""
    n_min = math.ceil(oversampling * nyquist_n_theta(header, grid, pad))
    divisions = angular_grid_divisions(header.angles_rad)
    if divisions is not None:
        return divisions * max(1, math.ceil(n_min / divisions))
    return max(DENSE_N_THETA, n_min)


def _table_centers(header: SequenceHeader, extra: Sequence[tuple[int, float]]) -> list[tuple[int, float]]:
    """(echo, centre) of every table: the header's centre of each echo, then the distinct extra ones."""
    out = [(e, header.echo_center(e)) for e in range(header.n_echoes)]
    for echo, center in sorted(extra):
        if echo >= header.n_echoes:
            raise ValueError(f"extra_centers: echo {echo} but the header has {header.n_echoes} echoes")
        if all(e != echo or abs(c - center) > _SNAP for e, c in out):
            out.append((int(echo), float(center)))
    return out


def _table_points(header: SequenceHeader, n_theta: int, echo: int, center: float, pad: int):
    """k: (n_theta, n_samples + 2 pad, 2) cycles/pixel and t: (n_samples + 2 pad,) s of one table."""
    angles = 2 * np.pi * np.arange(n_theta) / n_theta
    k = radial_trajectory(angles, header.n_samples + 2 * pad, center + pad) * (
        (header.n_samples + 2 * pad) / header.n_samples
    )
    return k, padded_sample_times_s(header, echo, pad)


def _tables(
    header: SequenceHeader, plane: int, evaluate: TemplateFunction, settings: TableSettings, bar: Progress
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    n_theta = settings.resolved(header)["n_theta"]
    pad = settings.pad
    centers = _table_centers(header, settings.extra_centers)
    samples = np.empty((len(centers), n_theta, header.n_samples + 2 * pad), dtype=np.complex64)
    for echo in range(header.n_echoes):
        # All tables of an echo in one evaluation: a FORECAST call costs the same for any number of points.
        rows = [i for i, (e, _) in enumerate(centers) if e == echo]
        points = [_table_points(header, n_theta, echo, centers[i][1], pad) for i in rows]
        k = np.stack([p[0] for p in points])
        t = np.broadcast_to(np.stack([p[1] for p in points])[:, None, :], k.shape[:-1])
        samples[rows] = evaluate(plane, echo, k, t)
        bar.update(1)
    echoes = np.array([e for e, _ in centers], dtype=np.int64)
    return samples, echoes, np.array([c for _, c in centers], dtype=np.float64), pad


def build_table(
    device: DeviceModel,
    header: SequenceHeader,
    plane: int = 0,
    settings: TableSettings | None = None,
    *,
    progress: bool = False,
) -> TemplateTable:
    """Simulate the dense angular table of ``device`` for plane ``plane`` of ``header`` (module docstring).

    One :class:`~smarttrack.forward.templates.DevicePerturbation` (the spins and their field) and one FORECAST
    evaluation per echo, covering all of that echo's tables.
    """
    settings = settings or TableSettings()
    t0 = time.perf_counter()
    bar = progress_bar(header.n_echoes + 1, f"template {device.name}", "step", enabled=progress)
    physics = DevicePerturbation(
        device,
        header,
        plane,
        grid=settings.grid,
        t2star_ms=settings.t2star_ms,
        eps=settings.eps,
        b0_gradient_hz_per_mm=settings.b0_gradient_hz_per_mm,
    )
    bar.update(1)
    samples, echoes, centers, pad = _tables(header, plane, lambda _p, e, k, t: physics.echo(e, k, t), settings, bar)
    bar.close()
    build_s = time.perf_counter() - t0
    logger.info(
        "built %s template table for plane %d (%d angles x %d samples x %d tables) in %.2f s",
        device.name,
        plane,
        samples.shape[1],
        samples.shape[2],
        samples.shape[0],
        build_s,
    )
    return TemplateTable(
        samples=samples,
        echoes=echoes,
        centers=centers,
        pad=pad,
        device=device.name,
        device_params=json.loads(json.dumps(device.params, default=float)),
        header_hash=header.reconstruction_hash(),
        plane=plane,
        header_fields=header_fields(header, plane),
        settings=settings.resolved(header),
        build_s=build_s,
    )


def table_from_function(
    header: SequenceHeader,
    plane: int,
    evaluate: TemplateFunction,
    settings: TableSettings | None = None,
    *,
    name: str = "function",
) -> TemplateTable:
    """A table of any template function ``evaluate(plane, echo, k (..., 2), t_s (...)) -> complex (...)``.

    For analytic templates (tests, synthetic devices); ``settings`` only set the table's layout (``n_theta``,
    ``max_center_shift``, ``extra_centers``) here, ``n_theta`` defaulting as for a FORECAST table.
    """
    settings = settings or TableSettings()
    t0 = time.perf_counter()
    samples, echoes, centers, pad = _tables(
        header,
        plane,
        lambda p, e, k, t: np.asarray(evaluate(p, e, k, t), dtype=np.complex64),
        settings,
        progress_bar(0, enabled=False),
    )
    return TemplateTable(
        samples=samples,
        echoes=echoes,
        centers=centers,
        pad=pad,
        device=name,
        device_params={},
        header_hash=header.reconstruction_hash(),
        plane=plane,
        header_fields=header_fields(header, plane),
        settings=settings.resolved(header),
        build_s=time.perf_counter() - t0,
    )


def template_path(
    cache_dir: str | os.PathLike,
    device_name: str,
    device_params: dict,
    header: SequenceHeader,
    plane: int,
    settings: TableSettings | None = None,
) -> Path:
    """Cache file of a table: ``<device>-<params hash>-<header hash>-plane<i>[-s<settings>].npz``.

    ``device_params`` may be partial: the device is built to fill in its defaults before hashing.
    """
    params_hash = make_device(device_name, **device_params).params_hash()
    key = (settings or TableSettings()).key()
    return Path(cache_dir) / f"{device_name}-{params_hash}-{header.reconstruction_hash()}-plane{plane}{key}.npz"


def load_or_build(
    cache_dir: str | os.PathLike,
    device: DeviceModel,
    header: SequenceHeader,
    plane: int = 0,
    settings: TableSettings | None = None,
    *,
    build_if_missing: bool = True,
    progress: bool = False,
) -> TemplateTable:
    """The cached table of ``device`` for ``header``/``plane`` in ``cache_dir``, built and stored if missing.

    A file of another template version, or one that is not a template file, is rebuilt (and says so in the
    log), never read.

    Raises
    ------
    FileNotFoundError
        Not cached (or not usable) and ``build_if_missing`` is False (names the expected file or the problem).
    TemplateMismatch
        A cached file under the right name that does not match the header or the settings (names the fields).
    """
    settings = settings or TableSettings()
    path = template_path(cache_dir, device.name, device.params, header, plane, settings)
    if path.exists():
        try:
            table = TemplateTable.load(path)
        except ValueError as exc:  # another version's file, or not a template file: the cache is disposable
            if not build_if_missing:
                raise FileNotFoundError(
                    f"cached {device.name} template for plane {plane} cannot be used ({exc}) and building is off"
                ) from exc
            logger.warning("%s: rebuilding", exc)
        else:
            table.check_matches(header, plane, settings.resolved(header))
            return table
    elif not build_if_missing:
        raise FileNotFoundError(f"no cached {device.name} template for plane {plane}: expected {path}")
    table = build_table(device, header, plane, settings, progress=progress)
    table.save(path)
    return table


# The 4-point Lagrange weights of offsets -1, 0, 1, 2 at a fraction f in [0, 1) as polynomials in f:
# _LAGRANGE[k] @ [1, f, f^2, f^3] is the weight of offset k - 1 (-f (f - 1) (f - 2) / 6, (f + 1) (f - 1) (f - 2) / 2,
# -(f + 1) f (f - 2) / 2, (f + 1) f (f - 1) / 6), and _LAGRANGE_SLOPE[k] @ [1, f, f^2] its derivative. One matrix
# product for every fraction: a few times faster than the factored forms on a frame's dozen spokes.
_LAGRANGE = np.array(
    [
        [0.0, -1 / 3, 1 / 2, -1 / 6],
        [1.0, -1 / 2, -1.0, 1 / 2],
        [0.0, 1.0, 1 / 2, -1 / 2],
        [0.0, -1 / 6, 0.0, 1 / 6],
    ]
)
_LAGRANGE_SLOPE = np.array(
    [
        [-1 / 3, 1.0, -1 / 2],
        [-1 / 2, -2.0, 3 / 2],
        [1.0, 1.0, -3 / 2],
        [-1 / 6, 0.0, 1 / 2],
    ]
)


def _kernel(frac: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Offsets ``(K,)`` and weights ``(n, K)`` float32 of an interpolation kernel at fractions ``(n,)`` in [0, 1)."""
    f = frac[:, None]
    if kind == "linear":
        return np.array([0, 1]), np.hstack([1 - f, f]).astype(np.float32)
    # 4-point Lagrange: exact for cubics, error O(h^4) on smooth (oversampled) data, 1 at the nodes.
    return np.array([-1, 0, 1, 2]), (f ** np.arange(4) @ _LAGRANGE.T).astype(np.float32)


# The interpolant's derivative at a node is one-sided in each cell; the two cells' mean is the 5-point
# central difference (cubic), or the 3-point one (linear): smooth across nodes, like a finite difference.
_NODE_DERIVATIVE = {
    "cubic": np.array([1 / 12, -2 / 3, 0.0, 2 / 3, -1 / 12]),
    "linear": np.array([0.0, -0.5, 0.0, 0.5, 0.0]),
}


def _kernel_with_derivative(frac: np.ndarray, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Offsets ``(5,)`` = -2..2 and weights ``(n, 2, 5)`` float32 at fractions ``(n,)`` in [0, 1): the
    interpolant's value (as :func:`_kernel`) and its derivative per unit fraction (:data:`_NODE_DERIVATIVE`
    at a node)."""
    f = frac[:, None]
    out = np.zeros((frac.size, 2, 5))
    if kind == "linear":
        out[:, 0, 2], out[:, 0, 3] = 1 - frac, frac
        out[:, 1, 2], out[:, 1, 3] = -1.0, 1.0
    else:
        powers = f ** np.arange(4)  # (n, 4): 1, f, f^2, f^3
        out[:, 0, 1:] = powers @ _LAGRANGE.T
        out[:, 1, 1:] = powers[:, :3] @ _LAGRANGE_SLOPE.T
    out[frac == 0, 1] = _NODE_DERIVATIVE[kind]
    return np.arange(-2, 3), out.astype(np.float32)


def _split(position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer part and fraction in [0, 1) of ``position``; fractions within _SNAP of a node snap to it."""
    nearest = np.round(position)
    on_node = np.abs(position - nearest) < _SNAP
    base = np.where(on_node, nearest, np.floor(position))
    return base.astype(np.int64), np.where(on_node, 0.0, position - base)


def _readout_shift(echo: int, spokes: np.ndarray, table_center: float, centers: np.ndarray, pad: int) -> np.ndarray:
    """``table_center - centers`` (S,): how far along its table each spoke reads; a shift the table's padding
    cannot serve raises (names the spoke)."""
    shift = table_center - centers
    far = np.abs(shift) > pad - 2 + _SNAP
    if far.any():
        j = np.argmax(far)
        raise ValueError(
            f"echo {echo}: spoke {spokes[j]}'s k = 0 at sample {centers[j]:.3f} is {abs(shift[j]):.3f} "
            f"samples from the nearest table centre {table_center:.3f}; the tables serve up to {pad - 2} "
            "(declare the centre in header.echo_center_samples or build with extra_centers)"
        )
    return shift


@dataclass
class _EchoTables:
    centers: np.ndarray  # (n,) float64
    samples: list[np.ndarray] = field(default_factory=list)  # n x (n_theta, n_samples + 2 pad) complex64


class TemplateProvider:
    """Device templates at any radial spoke of a sequence's planes, interpolated from dense angular tables.

    Parameters
    ----------
    header : SequenceHeader
    tables : sequence of TemplateTable
        One per plane of ``header``, in plane order (:func:`build_table`, :func:`load_or_build`).
    interpolation : {"cubic", "linear"}
        Kernel in angle and along the readout (cubic: measured far more accurate, forward/README.md).

    Raises
    ------
    TemplateMismatch
        A table built for another header or plane (names the fields).
    """

    def __init__(self, header: SequenceHeader, tables: Sequence[TemplateTable], *, interpolation: str = "cubic"):
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
        if len(tables) != len(header.planes):
            raise ValueError(f"{len(tables)} tables for {len(header.planes)} planes")
        for plane, table in enumerate(tables):
            table.check_matches(header, plane)
        self.header = header
        self.n_planes = len(header.planes)
        self.tables = tuple(tables)
        self.interpolation = interpolation
        self._lut: list[list[_EchoTables]] = []
        for table in self.tables:
            per_echo = [_EchoTables(np.array([], dtype=np.float64)) for _ in range(header.n_echoes)]
            for i, echo in enumerate(table.echoes):
                lut = per_echo[int(echo)]
                lut.centers = np.append(lut.centers, table.centers[i])
                lut.samples.append(table.samples[i])
            self._lut.append(per_echo)

    @classmethod
    def build(
        cls,
        device: DeviceModel,
        header: SequenceHeader,
        settings: TableSettings | None = None,
        *,
        interpolation: str = "cubic",
        progress: bool = False,
    ) -> TemplateProvider:
        """Simulate the tables of every plane (not cached)."""
        tables = [build_table(device, header, p, settings, progress=progress) for p in range(len(header.planes))]
        return cls(header, tables, interpolation=interpolation)

    @classmethod
    def load_or_build(
        cls,
        cache_dir: str | os.PathLike,
        device: DeviceModel,
        header: SequenceHeader,
        settings: TableSettings | None = None,
        *,
        build_if_missing: bool = True,
        interpolation: str = "cubic",
        progress: bool = False,
    ) -> TemplateProvider:
        """The tables of every plane from ``cache_dir`` (the templates folder), built and cached if missing;
        raises as :func:`load_or_build`."""
        tables = [
            load_or_build(cache_dir, device, header, p, settings, build_if_missing=build_if_missing, progress=progress)
            for p in range(len(header.planes))
        ]
        return cls(header, tables, interpolation=interpolation)

    @classmethod
    def from_function(
        cls,
        header: SequenceHeader,
        evaluate: TemplateFunction,
        settings: TableSettings | None = None,
        *,
        name: str = "function",
        interpolation: str = "cubic",
    ) -> TemplateProvider:
        """Tables of an analytic template ``evaluate(plane, echo, k, t_s)`` (:func:`table_from_function`)."""
        tables = [table_from_function(header, p, evaluate, settings, name=name) for p in range(len(header.planes))]
        return cls(header, tables, interpolation=interpolation)

    @property
    def n_echoes(self) -> int:
        return self.header.n_echoes

    @property
    def n_samples(self) -> int:
        return self.header.n_samples

    @property
    def device(self) -> str:
        return self.tables[0].device

    @property
    def build_s(self) -> float:
        """Wall time the tables took to build (whenever that was: a loaded table keeps its build time)."""
        return float(sum(t.build_s for t in self.tables))

    def spokes(self, plane: int, angles_rad: np.ndarray, centers: np.ndarray) -> np.ndarray:
        """Template samples of ``P`` radial spokes of plane ``plane``, every echo.

        Parameters
        ----------
        plane : int
            Index into ``header.planes``.
        angles_rad : (P,) float64
            Forward direction of each spoke (any real value; taken modulo 2 pi).
        centers : (n_echoes, P) float64
            k = 0 of each spoke in forward raw-sample order (fractional allowed), within the tables'
            ``max_center_shift`` of a table's centre for that echo.

        Returns
        -------
        (n_echoes, P, n_samples) complex64
            Raw (oversampled) forward-order samples at ``k[s] = (s - centers[e, p]) / n_samples * (cos, sin)``,
            acquired at ``sample_times_s(header)[e, s]``. A spoke at a table angle and centre is a copy of the
            table (exact FORECAST); others are interpolated, never simulated.

        Raises
        ------
        ValueError
            A plane out of range, shapes that disagree, non-finite values, or a centre too far from every
            table of its echo (named).
        """
        angles, centers = self._spoke_arguments(plane, angles_rad, centers)
        table = self.tables[plane]
        n_theta, n, pad = table.n_theta, self.n_samples, table.pad
        out = np.empty((self.n_echoes, angles.size, n), dtype=np.complex64)
        if not angles.size:
            return out
        base, frac = _split(np.mod(angles, 2 * np.pi) * (n_theta / (2 * np.pi)))
        offsets, w_angle = _kernel(frac, self.interpolation)
        rows = np.mod(base[:, None] + offsets[None, :], n_theta)  # (P, K)
        on_rows = not frac.any()
        w_angle_c = w_angle.astype(np.complex64)
        columns = np.arange(n)
        for e in range(self.n_echoes):
            lut = self._lut[plane][e]
            nearest = np.argmin(np.abs(centers[e][:, None] - lut.centers[None, :]), axis=1)
            for i in np.unique(nearest):
                sel = np.flatnonzero(nearest == i)
                samples = lut.samples[i]
                # In angle.
                if on_rows:  # every spoke on a table angle: the rows themselves
                    line = samples[base[sel] % n_theta]
                else:  # weights (0, 1, 0, 0) on a table angle still give the row bit for bit
                    # (as a matmul: several times einsum's speed on these shapes, the same sums)
                    line = np.matmul(w_angle_c[sel][:, None, :], samples[rows[sel]])[:, 0]
                # Along the readout: sample s of the spoke is table sample s + (table centre - spoke centre).
                shift = _readout_shift(e, sel, lut.centers[i], centers[e, sel], pad)
                start, sub = _split(shift + pad)
                if not sub.any():
                    out[e, sel] = line[np.arange(sel.size)[:, None], start[:, None] + columns[None, :]]
                    continue
                k_off, w_sample = _kernel(sub, self.interpolation)
                taps = line[
                    np.arange(sel.size)[:, None, None],
                    start[:, None, None] + k_off[None, :, None] + columns[None, None, :],
                ]  # (P, K, n): each output sample's K neighbours along the readout
                out[e, sel] = np.matmul(w_sample.astype(np.complex64)[:, None, :], taps)[:, 0]
        return out

    def spoke_derivatives(
        self, plane: int, angles_rad: np.ndarray, centers: np.ndarray, echoes: Sequence[int] | None = None
    ) -> np.ndarray:
        """The derivatives of :meth:`spokes` in each spoke's angle and in its k = 0 sample.

        They are the derivatives of the same interpolant, so the cost is about one :meth:`spokes` call where
        central differences would take four (at a table angle or centre: the mean of the two cells' slopes,
        a central difference). The arguments and errors are those of :meth:`spokes`; ``echoes`` picks the
        echoes wanted (None: all).

        Returns
        -------
        (2, len(echoes), P, n_samples) complex64
            ``[d/d angle (per rad), d/d centre (per raw sample)]`` of the raw forward-order samples.
        """
        angles, centers = self._spoke_arguments(plane, angles_rad, centers)
        wanted = list(range(self.n_echoes)) if echoes is None else [int(e) for e in echoes]
        if any(not 0 <= e < self.n_echoes for e in wanted):
            raise ValueError(f"echoes {wanted} out of range for {self.n_echoes} echoes")
        table = self.tables[plane]
        n_theta, n, pad = table.n_theta, self.n_samples, table.pad
        out = np.empty((2, len(wanted), angles.size, n), dtype=np.complex64)
        if not angles.size:
            return out
        base, frac = _split(np.mod(angles, 2 * np.pi) * (n_theta / (2 * np.pi)))
        offsets, w_angle = _kernel_with_derivative(frac, self.interpolation)
        w_angle[:, 1] *= n_theta / (2 * np.pi)  # per unit fraction -> per rad
        rows = np.mod(base[:, None] + offsets[None, :], n_theta)  # (P, 5)
        w_angle_c = w_angle.astype(np.complex64)
        for slot, e in enumerate(wanted):
            lut = self._lut[plane][e]
            nearest = np.argmin(np.abs(centers[e][:, None] - lut.centers[None, :]), axis=1)
            for i in np.unique(nearest):
                sel = np.flatnonzero(nearest == i)
                lines = np.matmul(w_angle_c[sel], lut.samples[i][rows[sel]])  # (S, 2, L): value, d/d angle
                shift = _readout_shift(e, sel, lut.centers[i], centers[e, sel], pad)
                start, sub = _split(shift + pad)
                k_off, w_sample = _kernel_with_derivative(sub, self.interpolation)
                # (S, 5, 2, n): each output sample's 5 neighbours along the readout, in both lines
                taps = sliding_window_view(lines, n, axis=2)[np.arange(sel.size)[:, None], :, start[:, None] + k_off]
                w_c = w_sample.astype(np.complex64)
                out[0, slot, sel] = np.matmul(w_c[:, None, 0], taps[:, :, 1])[:, 0]
                # Sample s is table sample s + (table centre - spoke centre): a later centre reads earlier.
                out[1, slot, sel] = -np.matmul(w_c[:, None, 1], taps[:, :, 0])[:, 0]
        return out

    def _spoke_arguments(
        self, plane: int, angles_rad: np.ndarray, centers: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``angles_rad`` (P,) and ``centers`` (n_echoes, P) as float64, checked (:meth:`spokes`' errors)."""
        if not 0 <= plane < self.n_planes:
            raise ValueError(f"plane {plane} out of range for {self.n_planes} planes")
        angles = np.asarray(angles_rad, dtype=np.float64)
        if angles.ndim != 1:
            raise ValueError(f"angles_rad must be (P,), got shape {angles.shape}")
        centers = np.asarray(centers, dtype=np.float64)
        if centers.shape != (self.n_echoes, angles.size):
            raise ValueError(f"centers must be (n_echoes, P) = {(self.n_echoes, angles.size)}, got {centers.shape}")
        if not (np.all(np.isfinite(angles)) and np.all(np.isfinite(centers))):
            raise ValueError("angles_rad or centers contain non-finite values")
        return angles, centers

    def profiles(self, plane: int, profiles: np.ndarray | None = None) -> np.ndarray:
        """The header's own spokes (``angles_rad[profiles]``, every echo at ``header.echo_center(e)``):
        ``(n_echoes, len(profiles), n_samples)`` complex64, all profiles when None."""
        idx = np.arange(self.header.n_profiles) if profiles is None else np.asarray(profiles, dtype=np.int64)
        angles = np.asarray(self.header.angles_rad, dtype=np.float64)[idx]
        centers = np.repeat([[self.header.echo_center(e)] for e in range(self.n_echoes)], idx.size, axis=1)
        return self.spokes(plane, angles, centers)
