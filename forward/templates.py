"""FORECAST templates of a device for a sequence: the physics at any k, exact templates, dense angular tables.

A template is the k-space of the device's artifact, with the device origin at the FOV centre in plane and
in the slice, in a uniform background of unit proton density with T2* ``t2star_ms``. It holds the device's
*perturbation* of that background: the signal of device plus background minus the background alone. The
uniform background carries no position information (a spike at k = 0 on echo 1, nothing on white-marker
echoes, where it dephases), and leaving it out keeps the edges of the finite simulation box out of the
template. Scale: a pixel column of unit density through the slice gives 1, so echo 1 at k = 0 is minus the
number of pixels of signal the device removes.

Phase correlation uses ``sign(S * conj(T))``; the template's phase at every sample is what matters.

Two representations of the same physics (:class:`DevicePerturbation`):

- :class:`Template` (:func:`build_template`): FORECAST at the header's own spokes, ``(n_echoes, n_profiles,
  n_samples)``. The exact reference (tests, figures, the simulator); kept in memory, never cached.
- :class:`TemplateTable`: FORECAST on ``n_theta`` full radial spokes at uniform angles over [0, 2 pi) per
  echo, the readout padded at both ends. :class:`smarttrack.forward.provider.TemplateProvider` interpolates
  it for any spoke (any angle, any k = 0 position); it is what the reconstruction uses and what is cached
  on disk (npz + JSON metadata, version :data:`TEMPLATE_VERSION`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from smarttrack.protocol.messages import SequenceHeader
from smarttrack.protocol.trajectory import radial_trajectory

from .devices import DeviceModel
from .forecast import forecast_echo, plane_gradient, separable_background_echo
from .progress import progress_bar
from .spins import SimulationGrid, device_spins
from .timing import sample_times_s, white_marker_kz_rad_per_mm

__all__ = [
    "DEFAULT_EPS",
    "DEFAULT_T2STAR_MS",
    "TEMPLATE_VERSION",
    "DevicePerturbation",
    "StaleTemplateFile",
    "Template",
    "TemplateMismatch",
    "TemplateTable",
    "build_template",
    "header_differences",
    "header_fields",
    "padded_sample_times_s",
    "physics_settings",
    "template_kspace",
]

# 2: dense angular tables (TemplateTable) replace version 1's (n_echoes, n_profiles, n_samples) k-space.
TEMPLATE_VERSION = 2
DEFAULT_T2STAR_MS = 30.0  # uniform background of the template; tissue T2* at 1.5 T is tens of ms
DEFAULT_EPS = 1e-6  # finufft tolerance of the template transforms (float32: about the best it gives)


class TemplateMismatch(ValueError):
    """A template was built for another sequence, plane, shape or settings; ``fields`` names what differs."""

    def __init__(self, fields: Sequence[str], message: str):
        super().__init__(message)
        self.fields = tuple(fields)


class StaleTemplateFile(ValueError):
    """A template file written by another version of this code (``version``): rebuild it, do not read it."""

    def __init__(self, path: Path, version: object):
        super().__init__(f"{path}: template file version {version!r}, this code reads {TEMPLATE_VERSION}")
        self.path = path
        self.version = version


def _jsonable(v):
    return json.loads(json.dumps(v, default=float))


def header_fields(header: SequenceHeader, plane: int) -> dict:
    """The header fields a template depends on (as JSON values), plus the plane's orientation."""
    d = dataclasses.asdict(header)
    for k in ("measurement_uid", "n_coils", "planes"):
        d.pop(k)
    p = header.planes[plane]
    d["plane_orientation"] = [p.read_dir, p.phase_dir, p.slice_dir]
    return _jsonable(d)


def header_differences(a: SequenceHeader, b: SequenceHeader, plane: int) -> list[tuple[str, object, object]]:
    """``(field, value in a, value in b)`` of every :func:`header_fields` entry in which two headers differ for
    plane ``plane`` (a plane one of them lacks counts as all fields differing)."""
    fa = header_fields(a, plane) if 0 <= plane < len(a.planes) else {}
    fb = header_fields(b, plane) if 0 <= plane < len(b.planes) else {}
    return [(k, fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]


def physics_settings(
    grid: SimulationGrid,
    t2star_ms: float | None,
    eps: float,
    b0_gradient_hz_per_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> dict:
    """What a template depends on besides the device and the header: the spin grid, background T2*, eps, and
    the background's B0 gradient where there is one (absent means none, so tables made before it still
    match)."""
    out = {**grid.to_dict(), "t2star_ms": t2star_ms, "eps": eps}
    if any(b0_gradient_hz_per_mm):
        out["b0_gradient_hz_per_mm"] = [float(g) for g in b0_gradient_hz_per_mm]
    return out


class DevicePerturbation:
    """The template physics of a device in one plane: FORECAST of device-minus-background at any (k, t).

    The spins and their field (the costly part, about a second at the paper's grid) are made once; each
    :meth:`echo` call is one type-3 transform of the spins plus one separable transform of the background,
    about 0.4-0.6 s at the paper's 2.8 M spins whatever the number of k-points.

    Parameters
    ----------
    device : DeviceModel
        The device, origin at the FOV centre.
    header : SequenceHeader
    plane : int
        Index into ``header.planes`` (the orientation relative to B0 shapes the field).
    grid : SimulationGrid, optional
        Spin grid (default the paper's 0.15 mm over 25 x 25 mm x the slice).
    t2star_ms : float or None
        T2* of the uniform background (None: no decay).
    eps : float
        finufft tolerance.
    b0_gradient_hz_per_mm : (3,) float
        The background's B0 gradient about the device, scanner (x, y, z), Hz/mm (a shim residual or a
        susceptibility boundary nearby). Its in-plane part shifts the device's k-space by ``g t``, which the
        position fit reads as a shift of the device when the template leaves it out (pipelines/README.md,
        "Template mismatch"); its slice part is the slab's dephasing over the echo time.
    """

    def __init__(
        self,
        device: DeviceModel,
        header: SequenceHeader,
        plane: int = 0,
        *,
        grid: SimulationGrid | None = None,
        t2star_ms: float | None = DEFAULT_T2STAR_MS,
        eps: float = DEFAULT_EPS,
        b0_gradient_hz_per_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ):
        self.device = device
        self.header = header
        self.plane = plane
        self.grid = grid or SimulationGrid()
        self.t2star_ms = t2star_ms
        self.eps = eps
        self.b0_gradient_hz_per_mm = tuple(float(g) for g in b0_gradient_hz_per_mm)
        if len(self.b0_gradient_hz_per_mm) != 3 or not np.all(np.isfinite(self.b0_gradient_hz_per_mm)):
            raise ValueError(f"b0_gradient_hz_per_mm must be 3 finite Hz/mm (x, y, z), got {b0_gradient_hz_per_mm!r}")
        spins = device_spins(device, header, plane, self.grid)
        g_px, self._gradient_hz_per_mm_slice = plane_gradient(
            header.planes[plane], header.pixel_mm, self.b0_gradient_hz_per_mm
        )
        self._gradient_hz_per_px = (float(g_px[0]), float(g_px[1]))
        keep = (spins.fraction < 1).ravel()
        self._weights = (spins.weight * (1.0 - spins.fraction)).ravel()[keep]
        self._positions_px = spins.positions_px().reshape(-1, 2)[keep]
        self._z_mm = np.broadcast_to(spins.z_mm, spins.shape).ravel()[keep]
        background_hz = self._positions_px @ g_px + self._z_mm * self._gradient_hz_per_mm_slice
        self._offres_hz = spins.offres_hz.ravel()[keep] + background_hz
        n_u, n_v, n_w = spins.shape
        self._background = (
            np.full((n_u, n_v), spins.weight),
            (spins.u_px[1] - spins.u_px[0] if n_u > 1 else 1.0, spins.v_px[1] - spins.v_px[0] if n_v > 1 else 1.0),
            (spins.u_px[0], spins.v_px[0]),
            np.ones(n_w),
            spins.z_mm,
        )
        self._kz = white_marker_kz_rad_per_mm(header)

    @property
    def settings(self) -> dict:
        return physics_settings(self.grid, self.t2star_ms, self.eps, self.b0_gradient_hz_per_mm)

    def echo(self, echo: int, k: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """The template of echo ``echo`` at ``k: (..., 2)`` cycles/pixel acquired at ``t_s`` (broadcastable to
        ``k.shape[:-1]``, seconds after the excitation). Returns ``k.shape[:-1]`` complex64."""
        if not 0 <= echo < self.header.n_echoes:
            raise ValueError(f"echo {echo} out of range for {self.header.n_echoes} echoes")
        k = np.asarray(k, dtype=np.float64)
        t = np.broadcast_to(np.asarray(t_s, dtype=np.float64), k.shape[:-1])
        kz = self._kz[echo]
        # Without white-marker dephasing the box's uniform signal survives in both terms and the perturbation
        # is their small difference: in single precision it is off by about 5e-4 (relative, measured on the
        # paper protocol), in double by 4e-6 like the other echoes, for 1.2 s more per such echo.
        dtype = np.complex128 if kz == 0 else np.complex64
        with_device = forecast_echo(
            self._weights, self._positions_px, self._z_mm, self._offres_hz, k, t, kz, eps=self.eps, dtype=dtype
        )
        density, step, origin, profile, z_mm = self._background
        background = separable_background_echo(
            density,
            step,
            origin,
            profile,
            z_mm,
            k,
            t,
            kz,
            gradient_hz_per_px=self._gradient_hz_per_px,
            gradient_hz_per_mm_slice=self._gradient_hz_per_mm_slice,
            eps=self.eps,
            dtype=dtype,
        )
        decay = np.exp(-t / (self.t2star_ms * 1e-3)) if self.t2star_ms is not None else 1.0
        return ((with_device - background) * decay).astype(np.complex64)


def template_kspace(physics: DevicePerturbation, *, progress: bool = False) -> np.ndarray:
    """The template at the header's own spokes: ``(n_echoes, n_profiles, n_samples)`` complex64.

    Forward sample order; echo ``e`` at ``radial_trajectory(header.angles_rad, n_samples,
    header.echo_center(e))`` and ``sample_times_s(header)[e]``, for ``physics.header``.
    """
    header = physics.header
    bar = progress_bar(header.n_echoes, f"template {physics.device.name}", "echo", enabled=progress)
    times = sample_times_s(header)
    angles = np.asarray(header.angles_rad, dtype=np.float64)
    out = np.empty((header.n_echoes, header.n_profiles, header.n_samples), dtype=np.complex64)
    for e in range(header.n_echoes):
        k = radial_trajectory(angles, header.n_samples, header.echo_center(e))
        out[e] = physics.echo(e, k, times[e][None, :])
        bar.update(1)
    bar.close()
    return out


@dataclass
class Template:
    """The exact template of one plane at the header's own spokes (a reference; not cached).

    Attributes
    ----------
    kspace : (n_echoes, n_profiles, n_samples) complex64
        :func:`template_kspace`; profile ``p`` is ``kspace_encode_step_1 = p``.
    device, device_params
        The device model's name and full parameters.
    header_hash : str
        ``SequenceHeader.reconstruction_hash()`` of the header it was built for.
    plane : int
        Plane index into ``header.planes``.
    settings : dict
        Simulation grid and background (``spacing_mm``, ``box_mm``, ``t2star_ms``, ``eps``, ...).
    build_s : float
        Wall time of the build.
    """

    kspace: np.ndarray
    device: str
    device_params: dict
    header_hash: str
    plane: int
    settings: dict = field(default_factory=dict)
    build_s: float = 0.0


def build_template(physics: DevicePerturbation, *, progress: bool = False) -> Template:
    """Simulate the template of ``physics.device`` at the spokes of its plane (FORECAST, Appendix A).

    ``progress`` shows a bar (the CLI; libraries stay quiet). The reconstruction uses
    :class:`~smarttrack.forward.provider.TemplateProvider` instead, which serves any spoke. The build time
    counts the echoes only: ``physics`` (the spins) is built by the caller.
    """
    t0 = time.perf_counter()
    kspace = template_kspace(physics, progress=progress)
    return Template(
        kspace=kspace,
        device=physics.device.name,
        device_params=_jsonable(physics.device.params),
        header_hash=physics.header.reconstruction_hash(),
        plane=physics.plane,
        settings=physics.settings,
        build_s=time.perf_counter() - t0,
    )


def padded_sample_times_s(header: SequenceHeader, echo: int, pad: int) -> np.ndarray:
    """Sample times of forward samples ``-pad .. n_samples + pad - 1`` of echo ``echo``: ``(n_samples + 2 pad,)``
    float64 s, :func:`~smarttrack.forward.timing.sample_times_s` continued at its dwell over the padding."""
    t = sample_times_s(header)[echo]
    step = t[1] - t[0] if t.size > 1 else header.sample_time_us * 1e-6
    return t[0] + step * (np.arange(-pad, header.n_samples + pad, dtype=np.float64))


@dataclass
class TemplateTable:
    """FORECAST of a device on dense full radial spokes of one plane: what the template provider interpolates.

    ``samples[i, r, j]`` is the template of echo ``echoes[i]`` on the spoke at angle ``2 pi r / n_theta``, at
    forward sample ``s = j - pad`` of a readout whose k = 0 is at sample ``centers[i]``::

        k = (s - centers[i]) / n_samples * (cos, sin)        acquired at padded_sample_times_s(header, e, pad)[j]

    Every echo has a table at ``header.echo_center(e)``; more centres of an echo get tables of their own.

    Attributes
    ----------
    samples : (n_tables, n_theta, n_samples + 2 pad) complex64
    echoes : (n_tables,) int64
    centers : (n_tables,) float64
        Raw forward sample of k = 0 of each table.
    pad : int
        Samples added at each end of the readout, so a spoke whose k = 0 sits up to ``pad - 2`` samples away
        from a table's can be interpolated from it.
    device, device_params
        The device model's name and full parameters.
    header_hash : str
        ``SequenceHeader.reconstruction_hash()`` of the header it was built for.
    plane : int
    header_fields : dict
        The header fields it depends on (:func:`header_fields`), to name mismatches.
    settings : dict
        Everything else it depends on: grid, ``t2star_ms``, ``eps``, ``n_theta``, ``max_center_shift``, ...
    build_s : float
        Wall time of the build.
    """

    samples: np.ndarray
    echoes: np.ndarray
    centers: np.ndarray
    pad: int
    device: str
    device_params: dict
    header_hash: str
    plane: int
    header_fields: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    build_s: float = 0.0
    version: int = TEMPLATE_VERSION

    @property
    def n_theta(self) -> int:
        return int(self.samples.shape[1])

    def metadata(self) -> dict:
        return {
            "version": self.version,
            "device": self.device,
            "device_params": self.device_params,
            "header_hash": self.header_hash,
            "plane": self.plane,
            "header_fields": self.header_fields,
            "settings": self.settings,
            "build_s": self.build_s,
            "pad": self.pad,
            "shape": list(self.samples.shape),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write an ``.npz`` (arrays + JSON metadata, no pickle), atomically; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                samples=np.ascontiguousarray(self.samples, dtype=np.complex64),
                echoes=np.asarray(self.echoes, dtype=np.int64),
                centers=np.asarray(self.centers, np.float64),
                metadata=np.array(json.dumps(self.metadata(), sort_keys=True)),
            )
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> TemplateTable:
        """Read a table written by :meth:`save`.

        Raises
        ------
        StaleTemplateFile
            Written by another version of this code (e.g. a version 1 per-profile template).
        ValueError
            Not a template file, or arrays that disagree with its metadata (named).
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["metadata"]))
                if meta.get("version") != TEMPLATE_VERSION:
                    raise StaleTemplateFile(path, meta.get("version"))
                samples, echoes, centers = z["samples"], z["echoes"], z["centers"]
        except StaleTemplateFile:
            raise
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path} is not a template file: {exc}") from None
        if samples.ndim != 3 or samples.dtype != np.complex64:
            raise ValueError(
                f"{path}: samples must be (tables, n_theta, samples) complex64, got {samples.shape} {samples.dtype}"
            )
        if echoes.shape != (samples.shape[0],) or centers.shape != (samples.shape[0],):
            raise ValueError(f"{path}: {samples.shape[0]} tables but echoes {echoes.shape}, centers {centers.shape}")
        if list(samples.shape) != meta.get("shape"):
            raise ValueError(f"{path}: samples {samples.shape}, metadata says {meta.get('shape')}")
        return cls(
            samples=samples,
            echoes=echoes.astype(np.int64),
            centers=centers.astype(np.float64),
            pad=int(meta["pad"]),
            device=meta["device"],
            device_params=meta["device_params"],
            header_hash=meta["header_hash"],
            plane=int(meta["plane"]),
            header_fields=meta.get("header_fields", {}),
            settings=meta.get("settings", {}),
            build_s=float(meta.get("build_s", 0.0)),
        )

    def check_matches(self, header: SequenceHeader, plane: int, settings: dict | None = None) -> None:
        """Raise :class:`TemplateMismatch` naming every field in which this table differs from the scan.

        ``settings``, when given, must equal the table's (fields named ``settings.<key>``).
        """
        diffs = []
        if plane != self.plane:
            diffs.append(("plane", self.plane, plane))
        want = header.n_samples + 2 * self.pad
        if self.samples.shape[2] != want:
            diffs.append(("table samples", self.samples.shape[2], want))
        missing = sorted(set(range(header.n_echoes)) - {int(e) for e in self.echoes})
        if missing:
            diffs.append(("table echoes", sorted({int(e) for e in self.echoes}), list(range(header.n_echoes))))
        if self.header_hash != header.reconstruction_hash():
            if 0 <= plane < len(header.planes):
                theirs = header_fields(header, plane)
                for k in sorted(set(theirs) | set(self.header_fields)):
                    if self.header_fields.get(k) != theirs.get(k):
                        diffs.append((k, self.header_fields.get(k), theirs.get(k)))
            if not any(d[0] not in ("plane", "table samples", "table echoes") for d in diffs):
                diffs.append(("header_hash", self.header_hash, header.reconstruction_hash()))
        if settings is not None:
            ours, theirs = _jsonable(self.settings), _jsonable(settings)
            for k in sorted(set(ours) | set(theirs)):
                if ours.get(k) != theirs.get(k):
                    diffs.append((f"settings.{k}", ours.get(k), theirs.get(k)))
        if diffs:
            text = "; ".join(f"{name}: template {a!r}, scan {b!r}" for name, a, b in diffs)
            raise TemplateMismatch([d[0] for d in diffs], f"template for {self.device} does not match: {text}")
