"""FORECAST templates of a device for a sequence: build, save, load, check, cache, and orientation libraries.

A template is the k-space of the device's artifact at every raw sample of the sequence (all profiles, all
echoes, oversampled readouts, forward sample order), with the device origin at the FOV centre in plane and
in the slice, in a uniform background of unit proton density with T2* ``t2star_ms``. It holds the device's
*perturbation* of that background: the signal of device plus background minus the background alone. The
uniform background carries no position information (a spike at k = 0 on echo 1, nothing on white-marker
echoes, where it dephases), and leaving it out keeps the edges of the finite simulation box out of the
template. Scale: a pixel column of unit density through the slice gives 1, so echo 1 at k = 0 is minus the
number of pixels of signal the device removes.

Phase correlation uses ``sign(S * conj(T))``; the template's phase at every sample is what matters.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from smarttrack.protocol.messages import SequenceHeader
from smarttrack.protocol.trajectory import radial_trajectory

from .devices import DeviceModel, make_device
from .forecast import forecast_echo, separable_background_echo
from .spins import SimulationGrid, device_spins
from .timing import sample_times_s, white_marker_kz_rad_per_mm

__all__ = [
    "TEMPLATE_VERSION",
    "Template",
    "TemplateMismatch",
    "build_template",
    "build_library",
    "header_fields",
    "load_or_build",
    "needle_directions",
    "template_path",
    "template_kspace",
]

logger = logging.getLogger(__name__)

TEMPLATE_VERSION = 1
DEFAULT_T2STAR_MS = 30.0  # uniform background of the template; tissue T2* at 1.5 T is tens of ms


class TemplateMismatch(ValueError):
    """A template was built for another sequence, plane or shape; ``fields`` names what differs."""

    def __init__(self, fields: Sequence[str], message: str):
        super().__init__(message)
        self.fields = tuple(fields)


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


@dataclass
class Template:
    """A device template for one plane of one sequence.

    Attributes
    ----------
    kspace : (n_echoes, n_profiles, n_samples) complex64
        Forward sample order at ``radial_trajectory(header.angles_rad, n_samples, center)``; profile ``p``
        is ``kspace_encode_step_1 = p``.
    device, device_params
        The device model's name and full parameters.
    header_hash : str
        ``SequenceHeader.reconstruction_hash()`` of the header it was built for.
    plane : int
        Plane index into ``header.planes``.
    header_fields : dict
        The header fields it depends on (:func:`header_fields`), to name mismatches.
    settings : dict
        Simulation grid and background (``spacing_mm``, ``box_mm``, ``t2star_ms``, ...).
    build_s : float
        Wall time of the build.
    """

    kspace: np.ndarray
    device: str
    device_params: dict
    header_hash: str
    plane: int
    header_fields: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    build_s: float = 0.0
    version: int = TEMPLATE_VERSION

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
            "shape": list(self.kspace.shape),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write an ``.npz`` (k-space + JSON metadata, no pickle), atomically; returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        with open(tmp, "wb") as fh:
            np.savez(fh, kspace=np.ascontiguousarray(self.kspace, dtype=np.complex64),
                     metadata=np.array(json.dumps(self.metadata(), sort_keys=True)))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Template:
        """Read a template written by :meth:`save`; ValueError names what is wrong with the file."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                kspace = z["kspace"]
                meta = json.loads(str(z["metadata"]))
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path} is not a template file: {exc}") from None
        if meta.get("version") != TEMPLATE_VERSION:
            raise ValueError(f"{path}: template version {meta.get('version')}, this code reads {TEMPLATE_VERSION}")
        if kspace.ndim != 3 or kspace.dtype != np.complex64:
            raise ValueError(f"{path}: kspace must be (echoes, profiles, samples) complex64, got "
                             f"{kspace.shape} {kspace.dtype}")
        return cls(
            kspace=kspace,
            device=meta["device"],
            device_params=meta["device_params"],
            header_hash=meta["header_hash"],
            plane=int(meta["plane"]),
            header_fields=meta.get("header_fields", {}),
            settings=meta.get("settings", {}),
            build_s=float(meta.get("build_s", 0.0)),
        )

    def check_matches(self, header: SequenceHeader, plane: int) -> None:
        """Raise :class:`TemplateMismatch` naming every field in which this template differs from the scan."""
        diffs = []
        if plane != self.plane:
            diffs.append(("plane", self.plane, plane))
        want = (header.n_echoes, header.n_profiles, header.n_samples)
        if tuple(self.kspace.shape) != want:
            diffs.append(("kspace shape", tuple(self.kspace.shape), want))
        if self.header_hash != header.reconstruction_hash():
            if 0 <= plane < len(header.planes):
                theirs = header_fields(header, plane)
                for k in sorted(set(theirs) | set(self.header_fields)):
                    if self.header_fields.get(k) != theirs.get(k):
                        diffs.append((k, self.header_fields.get(k), theirs.get(k)))
            if not any(d[0] not in ("plane", "kspace shape") for d in diffs):
                diffs.append(("header_hash", self.header_hash, header.reconstruction_hash()))
        if diffs:
            text = "; ".join(f"{name}: template {a!r}, scan {b!r}" for name, a, b in diffs)
            raise TemplateMismatch([d[0] for d in diffs], f"template for {self.device} does not match: {text}")


def template_kspace(
    device: DeviceModel,
    header: SequenceHeader,
    plane: int = 0,
    *,
    grid: SimulationGrid | None = None,
    t2star_ms: float | None = DEFAULT_T2STAR_MS,
    eps: float = 1e-6,
    progress: bool = False,
) -> np.ndarray:
    """The template's k-space ``(n_echoes, n_profiles, n_samples)`` complex64 (see the module docstring)."""
    grid = grid or SimulationGrid()
    bar = tqdm(total=header.n_echoes + 1, desc=f"template {device.name}", unit="step", disable=not progress)
    spins = device_spins(device, header, plane, grid)
    bar.update(1)
    k = radial_trajectory(np.asarray(header.angles_rad), header.n_samples, header.readout_center)
    times = sample_times_s(header)
    kz = white_marker_kz_rad_per_mm(header)
    keep = (spins.fraction < 1).ravel()
    pos = spins.positions_px().reshape(-1, 2)[keep]
    z = np.broadcast_to(spins.z_mm, spins.shape).ravel()[keep]
    w = (spins.weight * (1.0 - spins.fraction)).ravel()[keep]
    f = spins.offres_hz.ravel()[keep]
    n_u, n_v, n_w = spins.shape
    step = (spins.u_px[1] - spins.u_px[0] if n_u > 1 else 1.0, spins.v_px[1] - spins.v_px[0] if n_v > 1 else 1.0)
    out = np.empty((header.n_echoes, header.n_profiles, header.n_samples), dtype=np.complex64)
    for e in range(header.n_echoes):
        t = np.broadcast_to(times[e], k.shape[:-1])
        with_device = forecast_echo(w, pos, z, f, k, t, kz[e], eps=eps)
        background = separable_background_echo(np.full((n_u, n_v), spins.weight), step, (spins.u_px[0], spins.v_px[0]),
                                               np.ones(n_w), spins.z_mm, k, t, kz[e], eps=eps)
        decay = np.exp(-t / (t2star_ms * 1e-3)) if t2star_ms is not None else 1.0
        out[e] = (with_device - background) * decay
        bar.update(1)
    bar.close()
    return out


def build_template(
    device: DeviceModel,
    header: SequenceHeader,
    plane: int = 0,
    *,
    grid: SimulationGrid | None = None,
    t2star_ms: float | None = DEFAULT_T2STAR_MS,
    eps: float = 1e-6,
    progress: bool = False,
) -> Template:
    """Simulate the template of ``device`` for plane ``plane`` of ``header`` (FORECAST, Appendix A).

    Parameters
    ----------
    device : DeviceModel
        The device, origin at the FOV centre (e.g. ``make_device("sphere")``).
    header : SequenceHeader
    plane : int
        Index into ``header.planes``: the template depends on the plane's orientation relative to B0.
    grid : SimulationGrid, optional
        Spin grid (default the paper's 0.15 mm over 25 x 25 mm x the slice).
    t2star_ms : float or None
        T2* of the uniform background.
    eps : float
        finufft tolerance.
    progress : bool
        Show a progress bar (for the CLI; library callers stay quiet).
    """
    grid = grid or SimulationGrid()
    t0 = time.perf_counter()
    kspace = template_kspace(device, header, plane, grid=grid, t2star_ms=t2star_ms, eps=eps, progress=progress)
    build_s = time.perf_counter() - t0
    logger.info("built %s template for plane %d in %.2f s", device.name, plane, build_s)
    return Template(
        kspace=kspace,
        device=device.name,
        device_params=_jsonable(device.params),
        header_hash=header.reconstruction_hash(),
        plane=plane,
        header_fields=header_fields(header, plane),
        settings=_settings(grid, t2star_ms, eps),
        build_s=build_s,
    )


def _settings(grid: SimulationGrid, t2star_ms: float | None, eps: float) -> dict:
    return {**grid.to_dict(), "t2star_ms": t2star_ms, "eps": eps}


def _settings_key(grid: SimulationGrid | None, t2star_ms: float | None, eps: float) -> str:
    s = _settings(grid or SimulationGrid(), t2star_ms, eps)
    if s == _settings(SimulationGrid(), DEFAULT_T2STAR_MS, 1e-6):
        return ""
    return "-s" + hashlib.sha256(json.dumps(s, sort_keys=True).encode()).hexdigest()[:8]


def template_path(
    cache_dir: str | os.PathLike,
    device_name: str,
    device_params: dict,
    header: SequenceHeader,
    plane: int,
    *,
    grid: SimulationGrid | None = None,
    t2star_ms: float | None = DEFAULT_T2STAR_MS,
    eps: float = 1e-6,
) -> Path:
    """Cache file of a template: ``<device>-<params hash>-<header hash>-plane<i>[-s<settings>].npz``.

    ``device_params`` may be partial: the device is built to fill in its defaults before hashing.
    """
    params_hash = make_device(device_name, **device_params).params_hash()
    key = _settings_key(grid, t2star_ms, eps)
    return Path(cache_dir) / f"{device_name}-{params_hash}-{header.reconstruction_hash()}-plane{plane}{key}.npz"


def load_or_build(
    cache_dir: str | os.PathLike,
    device: DeviceModel,
    header: SequenceHeader,
    plane: int = 0,
    *,
    build_if_missing: bool = True,
    grid: SimulationGrid | None = None,
    t2star_ms: float | None = DEFAULT_T2STAR_MS,
    eps: float = 1e-6,
    progress: bool = False,
) -> Template:
    """The cached template of ``device`` for ``header``/``plane``, built and stored if missing.

    Raises
    ------
    FileNotFoundError
        Not cached and ``build_if_missing`` is False (names the expected file).
    TemplateMismatch
        A cached file under the right name that does not match the header.
    """
    path = template_path(cache_dir, device.name, device.params, header, plane, grid=grid, t2star_ms=t2star_ms,
                         eps=eps)
    if path.exists():
        tpl = Template.load(path)
        tpl.check_matches(header, plane)
        return tpl
    if not build_if_missing:
        raise FileNotFoundError(f"no cached {device.name} template for plane {plane}: expected {path}")
    tpl = build_template(device, header, plane, grid=grid, t2star_ms=t2star_ms, eps=eps, progress=progress)
    tpl.save(path)
    return tpl


def needle_directions(axis, max_angle_deg: float, n_rings: int = 1, per_ring: int = 6) -> list[np.ndarray]:
    """Unit vectors around ``axis``: the axis itself and ``n_rings`` cones up to ``max_angle_deg``.

    For a template library of needle orientations (the paper's Discussion: a deflecting tip).
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    helper = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    out = [a]
    for ring in range(1, n_rings + 1):
        theta = np.deg2rad(max_angle_deg) * ring / n_rings
        for j in range(per_ring):
            phi = 2 * np.pi * j / per_ring
            out.append(np.cos(theta) * a + np.sin(theta) * (np.cos(phi) * e1 + np.sin(phi) * e2))
    return out


def build_library(
    devices: Sequence[DeviceModel],
    header: SequenceHeader,
    plane: int = 0,
    *,
    cache_dir: str | os.PathLike | None = None,
    progress: bool = False,
    **options,
) -> list[Template]:
    """Templates of several devices (e.g. one needle per direction), cached when ``cache_dir`` is given."""
    out = []
    for dev in tqdm(devices, desc="library", unit="template", disable=not progress):
        if cache_dir is None:
            out.append(build_template(dev, header, plane, **options))
        else:
            out.append(load_or_build(cache_dir, dev, header, plane, **options))
    return out
