"""Metal device models in scanner space (mm, B0 along z) and their rasterization to susceptibility grids.

A device is a set of materials, each a region with a susceptibility difference ``delta_chi`` (SI volume
susceptibility relative to the surrounding tissue, dimensionless; parameters in ppm) and no MR signal.
Regions are signed-distance functions combined with max/min, which keeps them lower bounds of the true
distance, so a voxel whose centre is farther than half a voxel diagonal from every boundary is uniform and
only the others are supersampled (partial volume).

Device coordinates: the device's *origin* (the point a tracker reports, the template centre) is at 0.
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

__all__ = [
    "DEVICES",
    "DeviceModel",
    "FileDevice",
    "Needle",
    "Sphere",
    "grid_points_mm",
    "make_device",
    "register_device",
]

PPM = 1e-6

# 20 G needle, regular wall (Stubs gauge table): outer 0.908 mm, inner 0.603 mm.
NEEDLE_20G_OUTER_MM = 0.908
NEEDLE_20G_INNER_MM = 0.603


def grid_points_mm(
    shape: tuple[int, int, int],
    spacing_mm: float,
    offset_mm=(0.0, 0.0, 0.0),
    axes: np.ndarray | None = None,
    index_slice: tuple[slice, slice, slice] | None = None,
) -> np.ndarray:
    """Scanner-space positions (relative to the device origin) of voxel centres of a grid.

    Voxel ``i`` along an axis sits at ``(i - (n - 1) / 2) * spacing_mm`` from the grid centre; the device
    origin sits at ``offset_mm`` (grid-axes frame) from the grid centre. ``axes`` ``(3, 3)``: row ``a`` is
    grid axis ``a`` as a scanner-space unit vector (default identity).

    Returns ``(*shape_or_slice_shape, 3)`` float64.
    """
    axes = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64)
    sl = index_slice or (slice(None),) * 3
    coords = [
        (np.arange(n, dtype=np.float64)[s] - (n - 1) / 2) * spacing_mm - o
        for n, s, o in zip(shape, sl, offset_mm, strict=True)
    ]
    g0, g1, g2 = np.meshgrid(*coords, indexing="ij")
    return g0[..., None] * axes[0] + g1[..., None] * axes[1] + g2[..., None] * axes[2]


@dataclass(frozen=True)
class Material:
    name: str
    delta_chi: float  # dimensionless SI
    sdf: Callable[[np.ndarray], np.ndarray]  # (..., 3) device-frame mm -> (...) mm, < 0 inside


class DeviceModel(ABC):
    """A device: materials with susceptibility, no signal of its own.

    Subclasses define :meth:`materials`, :meth:`extent_mm` and :attr:`params`.
    """

    name: str = ""

    @property
    @abstractmethod
    def params(self) -> dict:
        """All parameters (defaults included) as JSON-compatible values: the template file's metadata."""

    @abstractmethod
    def materials(self) -> list[Material]:
        """The device's materials in device coordinates."""

    @abstractmethod
    def extent_mm(self) -> np.ndarray:
        """``(n, 3)`` device-frame points whose convex hull contains the device."""

    def params_hash(self) -> str:
        """Short stable hash of ``name`` and ``params`` (a template cache key)."""
        import hashlib

        blob = json.dumps({"name": self.name, "params": self.params}, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]

    def analytic_field_t(self, points_mm: np.ndarray, b0_t: float, b0_dir) -> np.ndarray | None:
        """Exact field shift ``(...)`` tesla at device-frame points, where a closed form exists (else None)."""
        return None

    def materials_at(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Point-sampled ``(delta_chi, metal)`` at device-frame points ``(..., 3)``: float64 and bool."""
        chi = np.zeros(points_mm.shape[:-1])
        metal = np.zeros(points_mm.shape[:-1], dtype=bool)
        for m in self.materials():
            inside = m.sdf(points_mm) < 0
            chi[inside] = m.delta_chi
            metal |= inside
        return chi, metal

    def rasterize_materials(
        self,
        shape: tuple[int, int, int],
        spacing_mm: float,
        offset_mm=(0.0, 0.0, 0.0),
        axes: np.ndarray | None = None,
        supersample: int = 4,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Voxel-averaged susceptibility and metal fraction on a grid (see :func:`grid_points_mm`).

        Parameters
        ----------
        shape : (n0, n1, n2)
            Grid size.
        spacing_mm : float
            Isotropic voxel size.
        offset_mm : (3,) float
            Device origin relative to the grid centre, in the grid-axes frame (sub-voxel placement).
        axes : (3, 3) float, optional
            Grid axes as scanner unit vectors (rows).
        supersample : int
            Sub-samples per axis in voxels that straddle a material boundary.

        Returns
        -------
        delta_chi : (n0, n1, n2) float32, dimensionless
        fraction : (n0, n1, n2) float32 in [0, 1], the metal volume fraction
        """
        shape = tuple(int(n) for n in shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"grid shape must be three positive sizes, got {shape}")
        if not spacing_mm > 0:
            raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        axes = np.eye(3) if axes is None else _orthonormal_axes(axes)
        offset = np.asarray(offset_mm, dtype=np.float64).reshape(3)
        chi = np.zeros(shape, dtype=np.float32)
        frac = np.zeros(shape, dtype=np.float32)
        block = self._index_block(shape, spacing_mm, offset, axes)
        if block is None:
            return chi, frac
        mats = self.materials()
        half_diag = np.sqrt(3) / 2 * spacing_mm
        sub = ((np.arange(supersample) + 0.5) / supersample - 0.5) * spacing_mm
        su, sv, sw = np.meshgrid(sub, sub, sub, indexing="ij")
        sub_off = (su[..., None] * axes[0] + sv[..., None] * axes[1] + sw[..., None] * axes[2]).reshape(-1, 3)
        # Slabs along axis 0 bound the memory of the point arrays.
        lo0, hi0 = block[0].start, block[0].stop
        step = max(1, int(2e6 // max(1, (block[1].stop - block[1].start) * (block[2].stop - block[2].start))))
        for a in range(lo0, hi0, step):
            sl = (slice(a, min(a + step, hi0)), block[1], block[2])
            p = grid_points_mm(shape, spacing_mm, offset, axes, sl)
            c_chi = np.zeros(p.shape[:-1])
            c_frac = np.zeros(p.shape[:-1])
            near = np.zeros(p.shape[:-1], dtype=bool)
            for m in mats:
                d = m.sdf(p)
                c_chi[d < 0] = m.delta_chi
                c_frac[d < 0] = 1.0
                near |= np.abs(d) < half_diag
            if near.any():
                pts = p[near][:, None, :] + sub_off[None, :, :]
                s_chi, s_metal = self.materials_at(pts)
                c_chi[near] = s_chi.mean(axis=1)
                c_frac[near] = s_metal.mean(axis=1)
            chi[sl] = c_chi
            frac[sl] = c_frac
        return chi, frac

    def rasterize(
        self,
        shape: tuple[int, int, int],
        spacing_mm: float,
        offset_mm=(0.0, 0.0, 0.0),
        axes: np.ndarray | None = None,
        supersample: int = 4,
    ) -> np.ndarray:
        """Voxel-averaged ``delta_chi`` ``(n0, n1, n2)`` float32 (see :meth:`rasterize_materials`)."""
        return self.rasterize_materials(shape, spacing_mm, offset_mm, axes, supersample)[0]

    def _index_block(self, shape, spacing_mm, offset, axes) -> tuple[slice, slice, slice] | None:
        """Index range of the grid that can touch the device (its extent plus one voxel), or None."""
        ext = self.extent_mm() @ axes.T + offset  # grid frame, relative to grid centre
        lo = np.floor((ext.min(axis=0) - spacing_mm) / spacing_mm + (np.array(shape) - 1) / 2).astype(int)
        hi = np.ceil((ext.max(axis=0) + spacing_mm) / spacing_mm + (np.array(shape) - 1) / 2).astype(int) + 1
        lo, hi = np.clip(lo, 0, shape), np.clip(hi, 0, shape)
        if np.any(hi <= lo):
            return None
        return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi, strict=True))


def _orthonormal_axes(axes) -> np.ndarray:
    axes = np.asarray(axes, dtype=np.float64)
    if axes.shape != (3, 3) or not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6):
        raise ValueError(f"axes must be a (3, 3) orthonormal matrix (rows = grid axes), got {axes.tolist()}")
    return axes


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise ValueError(f"{what} must be a non-zero 3-vector, got {v.tolist()}")
    return v / np.linalg.norm(v)


DEVICES: dict[str, type[DeviceModel]] = {}


def register_device(cls: type[DeviceModel]) -> type[DeviceModel]:
    """Class decorator: make a device buildable by :func:`make_device` under ``cls.name``."""
    DEVICES[cls.name] = cls
    return cls


def make_device(name: str, **params) -> DeviceModel:
    """Build a registered device (``sphere``, ``needle``, ``file``) from keyword parameters.

    Raises
    ------
    ValueError
        An unknown device name or parameter (both named), or an invalid parameter value.
    """
    if name not in DEVICES:
        raise ValueError(f"unknown device {name!r}; known: {sorted(DEVICES)}")
    cls = DEVICES[name]
    import inspect

    accepted = set(inspect.signature(cls.__init__).parameters) - {"self"}
    unknown = sorted(set(params) - accepted)
    if unknown:
        raise ValueError(f"device {name!r} has no parameters {unknown}; it takes {sorted(accepted)}")
    return cls(**params)


@register_device
class Sphere(DeviceModel):
    """A solid sphere; the paper's markers are 0.5 mm stainless steel, estimated 5000 ppm."""

    name = "sphere"

    def __init__(self, radius_mm: float = 0.25, delta_chi_ppm: float = 5000.0):
        if not radius_mm > 0:
            raise ValueError(f"sphere radius_mm must be positive, got {radius_mm}")
        if not np.isfinite(delta_chi_ppm):
            raise ValueError(f"sphere delta_chi_ppm must be finite, got {delta_chi_ppm}")
        self.radius_mm = float(radius_mm)
        self.delta_chi_ppm = float(delta_chi_ppm)

    @property
    def params(self) -> dict:
        return {"radius_mm": self.radius_mm, "delta_chi_ppm": self.delta_chi_ppm}

    def materials(self) -> list[Material]:
        r = self.radius_mm
        return [Material("sphere", self.delta_chi_ppm * PPM, lambda p: np.linalg.norm(p, axis=-1) - r)]

    def extent_mm(self) -> np.ndarray:
        r = self.radius_mm
        return np.array([[sx, sy, sz] for sx in (-r, r) for sy in (-r, r) for sz in (-r, r)])

    def analytic_field_t(self, points_mm: np.ndarray, b0_t: float, b0_dir=(0.0, 0.0, 1.0)) -> np.ndarray:
        from .fieldshift import sphere_field_t

        return sphere_field_t(points_mm, (0.0, 0.0, 0.0), self.radius_mm, self.delta_chi_ppm * PPM, b0_t, b0_dir)


@register_device
class Needle(DeviceModel):
    """Tip of a 20 G biopsy needle: titanium cannula with a nitinol mandrin (MRI Chiba type).

    Paper: titanium 190 ppm, nitinol (estimated) 600 ppm. The needle points along ``direction`` (scanner
    unit vector, hub to tip); its shaft runs ``shaft_length_mm`` back from the tip. ``tip`` is ``"bevel"``
    (a plane cut at ``bevel_deg`` to the axis, the sharp edge towards ``bevel_dir``) or ``"cone"`` (a
    pencil point of half-angle ``cone_half_angle_deg``). The origin is the point on the axis level with
    the most distal point of the needle.
    """

    name = "needle"

    def __init__(
        self,
        direction=(0.0, 0.0, 1.0),
        tip: str = "bevel",
        outer_diameter_mm: float = NEEDLE_20G_OUTER_MM,
        inner_diameter_mm: float = NEEDLE_20G_INNER_MM,
        cannula_ppm: float = 190.0,
        mandrin_ppm: float = 600.0,
        bevel_deg: float = 25.0,
        bevel_dir=None,
        cone_half_angle_deg: float = 15.0,
        shaft_length_mm: float = 60.0,
    ):
        self.direction = _unit(direction, "needle direction")
        if tip not in ("bevel", "cone"):
            raise ValueError(f"needle tip must be 'bevel' or 'cone', got {tip!r}")
        if not 0 < inner_diameter_mm < outer_diameter_mm:
            raise ValueError(
                f"needle diameters must satisfy 0 < inner < outer, got {inner_diameter_mm}, {outer_diameter_mm}"
            )
        if not 0 < bevel_deg < 90 or not 0 < cone_half_angle_deg < 90:
            raise ValueError(
                f"bevel_deg and cone_half_angle_deg must be in (0, 90), got {bevel_deg}, {cone_half_angle_deg}"
            )
        if not shaft_length_mm > 0:
            raise ValueError(f"shaft_length_mm must be positive, got {shaft_length_mm}")
        self.tip = tip
        self.outer_mm = float(outer_diameter_mm) / 2
        self.inner_mm = float(inner_diameter_mm) / 2
        self.cannula_ppm = float(cannula_ppm)
        self.mandrin_ppm = float(mandrin_ppm)
        self.bevel_deg = float(bevel_deg)
        self.cone_half_angle_deg = float(cone_half_angle_deg)
        self.shaft_length_mm = float(shaft_length_mm)
        if bevel_dir is None:
            # Perpendicular to the needle, as close to B0 x needle as possible (any choice is deterministic).
            trial = np.cross(self.direction, (0.0, 0.0, 1.0))
            if np.linalg.norm(trial) < 1e-6:
                trial = np.array([1.0, 0.0, 0.0])
            bevel_dir = trial
        b = _unit(bevel_dir, "needle bevel_dir")
        b = b - (b @ self.direction) * self.direction
        self.bevel_dir = _unit(b, "needle bevel_dir (perpendicular part)")

    @property
    def params(self) -> dict:
        return {
            "direction": [float(v) for v in self.direction],
            "tip": self.tip,
            "outer_diameter_mm": 2 * self.outer_mm,
            "inner_diameter_mm": 2 * self.inner_mm,
            "cannula_ppm": self.cannula_ppm,
            "mandrin_ppm": self.mandrin_ppm,
            "bevel_deg": self.bevel_deg,
            "bevel_dir": [float(v) for v in self.bevel_dir],
            "cone_half_angle_deg": self.cone_half_angle_deg,
            "shaft_length_mm": self.shaft_length_mm,
        }

    def _local(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, rho, q_b): distance behind the tip along the axis, radius, lateral coordinate along bevel_dir."""
        s = -(p @ self.direction)
        q = p + s[..., None] * self.direction
        return s, np.linalg.norm(q, axis=-1), q @ self.bevel_dir

    def _body_sdf(self, p: np.ndarray) -> np.ndarray:
        s, rho, qb = self._local(p)
        ro = self.outer_mm
        if self.tip == "bevel":
            b = np.deg2rad(self.bevel_deg)
            # Bevel plane through the distal edge (s=0, q_b=+ro), at bevel_deg to the axis.
            tip = ro * np.cos(b) - s * np.sin(b) - qb * np.cos(b)
        else:
            a = np.deg2rad(self.cone_half_angle_deg)
            tip = rho * np.cos(a) - s * np.sin(a)
        return np.maximum(np.maximum(rho - ro, tip), s - self.shaft_length_mm)

    def materials(self) -> list[Material]:
        ri = self.inner_mm

        def cannula(p):
            return np.maximum(self._body_sdf(p), ri - self._local(p)[1])

        def mandrin(p):
            return np.maximum(self._body_sdf(p), self._local(p)[1] - ri)

        return [
            Material("cannula", self.cannula_ppm * PPM, cannula),
            Material("mandrin", self.mandrin_ppm * PPM, mandrin),
        ]

    def extent_mm(self) -> np.ndarray:
        e1 = self.bevel_dir
        e2 = np.cross(self.direction, e1)
        r = self.outer_mm
        ends = [np.zeros(3), -self.shaft_length_mm * self.direction]
        return np.array([c + a * e1 * r + b * e2 * r for c in ends for a in (-1, 1) for b in (-1, 1)])


@register_device
class FileDevice(DeviceModel):
    """A voxelized susceptibility map from an ``.npz`` file.

    Keys: ``delta_chi_ppm`` ``(n0, n1, n2)``; ``spacing_mm`` (scalar); optional ``axes`` ``(3, 3)`` (map
    axes as scanner unit vectors, default identity), ``origin_index`` ``(3,)`` (voxel coordinate of the
    device origin, default the centre) and ``fraction`` ``(n0, n1, n2)`` (metal fraction, default
    ``delta_chi_ppm != 0``). The map is resampled trilinearly.
    """

    name = "file"

    def __init__(self, path: str):
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"device file {path!r} does not exist")
        with np.load(p, allow_pickle=False) as z:
            if "delta_chi_ppm" not in z or "spacing_mm" not in z:
                raise ValueError(
                    f"device file {path!r} needs keys 'delta_chi_ppm' and 'spacing_mm', has {sorted(z.files)}"
                )
            chi = np.asarray(z["delta_chi_ppm"], dtype=np.float64)
            if chi.ndim != 3:
                raise ValueError(f"device file {path!r}: delta_chi_ppm must be 3D, got shape {chi.shape}")
            self.spacing_mm = float(z["spacing_mm"])
            self.axes = _orthonormal_axes(z["axes"]) if "axes" in z else np.eye(3)
            self.origin_index = (
                np.asarray(z["origin_index"], dtype=np.float64).reshape(3)
                if "origin_index" in z
                else (np.array(chi.shape) - 1) / 2
            )
            frac = np.asarray(z["fraction"], dtype=np.float64) if "fraction" in z else (chi != 0).astype(float)
        if frac.shape != chi.shape:
            raise ValueError(f"device file {path!r}: fraction shape {frac.shape} != delta_chi_ppm {chi.shape}")
        if not self.spacing_mm > 0:
            raise ValueError(f"device file {path!r}: spacing_mm must be positive, got {self.spacing_mm}")
        self.path = str(p)
        self._chi = chi * PPM
        self._frac = frac

    @property
    def params(self) -> dict:
        return {"path": self.path}

    def _index(self, p: np.ndarray) -> np.ndarray:
        return (p @ self.axes.T) / self.spacing_mm + self.origin_index

    def _sample(self, arr: np.ndarray, p: np.ndarray) -> np.ndarray:
        idx = self._index(p.reshape(-1, 3)).T
        return ndimage.map_coordinates(arr, idx, order=1, mode="constant", cval=0.0).reshape(p.shape[:-1])

    def materials(self) -> list[Material]:
        return []  # a map has no analytic regions: materials_at and rasterize_materials resample it

    def materials_at(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._sample(self._chi, points_mm), self._sample(self._frac, points_mm) > 0.5

    def rasterize_materials(self, shape, spacing_mm, offset_mm=(0.0, 0.0, 0.0), axes=None, supersample=4):
        shape = tuple(int(n) for n in shape)
        axes = np.eye(3) if axes is None else _orthonormal_axes(axes)
        # Resample with enough sub-samples to average the source voxels inside a target voxel.
        ss = max(1, int(np.ceil(spacing_mm / self.spacing_mm)))
        sub = ((np.arange(ss) + 0.5) / ss - 0.5) * spacing_mm
        chi = np.zeros(shape, dtype=np.float64)
        frac = np.zeros(shape, dtype=np.float64)
        block = self._index_block(shape, spacing_mm, np.asarray(offset_mm, float), axes)
        if block is None:
            return chi.astype(np.float32), frac.astype(np.float32)
        p = grid_points_mm(shape, spacing_mm, offset_mm, axes, block)
        for du in sub:
            for dv in sub:
                for dw in sub:
                    q = p + du * axes[0] + dv * axes[1] + dw * axes[2]
                    chi[block] += self._sample(self._chi, q)
                    frac[block] += self._sample(self._frac, q)
        n = ss**3
        return (chi / n).astype(np.float32), np.clip(frac / n, 0, 1).astype(np.float32)

    def extent_mm(self) -> np.ndarray:
        n = np.array(self._chi.shape)
        corners = np.array(
            [[a, b, c] for a in (-0.5, n[0] - 0.5) for b in (-0.5, n[1] - 0.5) for c in (-0.5, n[2] - 0.5)]
        )
        return ((corners - self.origin_index) * self.spacing_mm) @ self.axes
