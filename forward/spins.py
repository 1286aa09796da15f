"""The simulation grid of spins around a device in an imaging plane, and its field.

The grid is aligned with the plane: axis 0 along ``read_dir``, axis 1 along ``phase_dir``, axis 2 along
``slice_dir``, centred on the plane centre (in the slice) and on a chosen in-plane point. Paper: 0.15 mm
isotropic over 25 x 25 x 15 mm (the slice), 6400 spins per 1.2 mm pixel column.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from smarttrack.protocol.messages import PlaneGeometry, SequenceHeader

from .fieldshift import device_field_t
from .timing import GAMMA_BAR_HZ_PER_T

__all__ = ["SimulationGrid", "DeviceSpins", "plane_axes", "device_spins"]


@dataclass(frozen=True)
class SimulationGrid:
    """Spin grid settings.

    Parameters
    ----------
    spacing_mm : float
        Isotropic spin spacing.
    box_mm : (2,) float
        In-plane extent (read, phase); the slice direction spans the slice thickness.
    coarse_factor : int
        Coarse-grid factor of the alias-subtracted field computation.
    supersample : int
        Partial-volume sub-samples per axis at material boundaries.
    """

    spacing_mm: float = 0.15
    box_mm: tuple[float, float] = (25.0, 25.0)
    coarse_factor: int = 4
    supersample: int = 4

    def __post_init__(self):
        if not self.spacing_mm > 0 or min(self.box_mm) <= 0:
            raise ValueError(f"SimulationGrid needs positive spacing and box, got {self.spacing_mm}, {self.box_mm}")

    def shape(self, slice_mm: float) -> tuple[int, int, int]:
        """Grid size ``(n_read, n_phase, n_slice)`` for a slab ``slice_mm`` thick."""
        return (
            max(1, int(round(self.box_mm[0] / self.spacing_mm))),
            max(1, int(round(self.box_mm[1] / self.spacing_mm))),
            max(1, int(round(slice_mm / self.spacing_mm))),
        )

    def to_dict(self) -> dict:
        d = asdict(self)
        d["box_mm"] = list(d["box_mm"])
        return d


def plane_axes(plane: PlaneGeometry) -> np.ndarray:
    """``(3, 3)`` rows read_dir, phase_dir, slice_dir (scanner unit vectors)."""
    return np.array([plane.read_dir, plane.phase_dir, plane.slice_dir], dtype=np.float64)


@dataclass
class DeviceSpins:
    """Spins of a device neighbourhood on a plane-aligned grid.

    Attributes
    ----------
    offres_hz : (n_u, n_v, n_w) float64
        Device field shift as frequency, ``gamma_bar * dB0``.
    fraction : (n_u, n_v, n_w) float32
        Metal volume fraction (no signal there).
    u_px, v_px : (n_u,), (n_v,) float64
        In-plane spin positions, pixels from the FOV centre (read, phase).
    z_mm : (n_w,) float64
        Slice positions, mm from the plane centre.
    weight : float
        Weight of one spin of unit density: its share of a pixel column through the slice.
    """

    offres_hz: np.ndarray
    fraction: np.ndarray
    u_px: np.ndarray
    v_px: np.ndarray
    z_mm: np.ndarray
    weight: float

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.offres_hz.shape

    def positions_px(self) -> np.ndarray:
        """``(n_u, n_v, n_w, 2)`` in-plane positions of every spin."""
        u, v = np.meshgrid(self.u_px, self.v_px, indexing="ij")
        return np.broadcast_to(np.stack([u, v], -1)[:, :, None, :], (*self.shape, 2))


def device_spins(
    device,
    header: SequenceHeader,
    plane: int = 0,
    grid: SimulationGrid | None = None,
    *,
    centre_px: tuple[float, float] = (0.0, 0.0),
    device_offset_mm=(0.0, 0.0, 0.0),
    grid_phase=(0.0, 0.0, 0.0),
    slice_mm: float | None = None,
    analytic_field: bool = False,
) -> DeviceSpins:
    """Spins around a device and its field in plane ``plane`` of ``header``.

    Parameters
    ----------
    device : DeviceModel
    header : SequenceHeader
    plane : int
        Index into ``header.planes``.
    grid : SimulationGrid
    centre_px : (2,) float
        In-plane grid centre, pixels from the FOV centre (read, phase).
    device_offset_mm : (3,) float
        Device origin relative to the grid centre in the plane frame (read, phase, slice) mm; the slice
        component is the through-slice position.
    grid_phase : (3,) float
        Shift of the spin lattice in units of the spacing (so a stream lattice need not line up with a
        template's).
    slice_mm : float, optional
        Slab thickness the spins fill (default the header's slice thickness).
    analytic_field : bool
        Use the device's closed-form field (and point-sampled metal) where it has one, instead of the
        Fourier method on the voxelized device.
    """
    if not 0 <= plane < len(header.planes):
        raise ValueError(f"plane {plane} out of range for {len(header.planes)} planes")
    grid = grid or SimulationGrid()
    geom = header.planes[plane]
    axes = plane_axes(geom)
    b0_grid = axes @ np.asarray(header.b0_dir, dtype=np.float64)
    slab = header.slice_thickness_mm if slice_mm is None else float(slice_mm)
    shape = grid.shape(slab)
    h = grid.spacing_mm
    gp = np.asarray(grid_phase, dtype=np.float64)
    offset = np.asarray(device_offset_mm, dtype=np.float64) - gp * h  # device relative to the shifted lattice
    px_r, px_p = header.pixel_mm
    if analytic_field and device.analytic_field_t(np.zeros((1, 3)), 1.0, (0.0, 0.0, 1.0)) is not None:
        from .devices import grid_points_mm

        p = grid_points_mm(shape, h, offset, axes)
        field = device.analytic_field_t(p, header.field_strength_t, header.b0_dir)
        _, metal = device.materials_at(p)
        frac = metal.astype(np.float32)
    else:
        field, frac = device_field_t(
            device,
            shape,
            h,
            header.field_strength_t,
            b0_grid,
            offset_mm=offset,
            axes=axes,
            coarse_factor=grid.coarse_factor,
            supersample=grid.supersample,
        )
    centres = [(np.arange(n) - (n - 1) / 2 + g) * h for n, g in zip(shape, gp, strict=True)]
    return DeviceSpins(
        offres_hz=GAMMA_BAR_HZ_PER_T * field,
        fraction=frac,
        u_px=centres[0] / px_r + centre_px[0],
        v_px=centres[1] / px_p + centre_px[1],
        z_mm=centres[2],
        weight=h**3 / (px_r * px_p * header.slice_thickness_mm),
    )
