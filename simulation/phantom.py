"""Analytic background: ellipsoid phantoms, coil maps as plane waves, a linear B0 field, a slice profile.

Everything here has closed-form k-space, so the background is exact on any trajectory:

- an imaging plane sees the section of each ellipsoid through the plane centre, extruded through the slab
  (an ellipse; its 2D transform is a Bessel ``J1``);
- a coil sensitivity ``sum_m a_m exp(2 pi i q_m . x)`` multiplies by plane waves, which shift k;
- a linear off-resonance ``f0 + G . x`` adds ``G t`` to k in plane and to the slice dephasing moment;
- the excited slab is a boxcar ``slice_scale`` times the nominal thickness, so the white-marker echoes
  keep a residual ``sinc`` of the background (incomplete dephasing, as the paper observed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import j1

from smarttrack.protocol.messages import PlaneGeometry

__all__ = ["Ellipsoid", "Phantom", "CoilModel", "FieldModel", "slab_factor", "rotation_matrix"]


def rotation_matrix(axis, angle_rad: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about ``axis`` (Rodrigues): ``(3, 3)`` or ``(n, 3, 3)`` for an array of angles."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    ang = np.asarray(angle_rad, dtype=np.float64)
    c, s = np.cos(ang)[..., None, None], np.sin(ang)[..., None, None]
    kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


@dataclass(frozen=True)
class Ellipsoid:
    """A uniform ellipsoid: ``centre_mm`` (3), ``semi_axes_mm`` (3) along the columns of ``rotation``."""

    centre_mm: tuple[float, float, float]
    semi_axes_mm: tuple[float, float, float]
    density: float
    t2star_ms: float
    rotation: tuple[tuple[float, ...], ...] = ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0))

    def quadric(self) -> np.ndarray:
        r = np.asarray(self.rotation, dtype=np.float64)
        return r @ np.diag(1.0 / np.asarray(self.semi_axes_mm, dtype=np.float64) ** 2) @ r.T


@dataclass(frozen=True)
class Phantom:
    """Ellipsoids whose densities add (Shepp-Logan style), moving rigidly about ``pivot_mm``."""

    ellipsoids: tuple[Ellipsoid, ...]
    pivot_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def sections(self, plane: PlaneGeometry, pixel_mm, rot: np.ndarray, trans: np.ndarray):
        """Ellipses cut by ``plane`` for ``n`` poses: centre ``(n, e, 2)`` px, ``L`` ``(n, e, 2, 2)``, mask.

        The ellipse is ``centre + L y`` for ``|y| <= 1`` in pixels; ``valid`` ``(n, e)`` is False where the
        plane misses the ellipsoid. ``rot`` ``(n, 3, 3)``, ``trans`` ``(n, 3)``: the pose (about the pivot).
        """
        rot = np.asarray(rot, dtype=np.float64).reshape(-1, 3, 3)
        trans = np.asarray(trans, dtype=np.float64).reshape(-1, 3)
        pivot = np.asarray(self.pivot_mm)
        u = np.array([plane.read_dir, plane.phase_dir], dtype=np.float64).T  # (3, 2)
        p0 = np.asarray(plane.position_mm, dtype=np.float64)
        px = np.diag(np.asarray(pixel_mm, dtype=np.float64))
        c0 = np.array([e.centre_mm for e in self.ellipsoids], dtype=np.float64)  # (e, 3)
        q0 = np.array([e.quadric() for e in self.ellipsoids])  # (e, 3, 3)
        centres = np.einsum("nij,ej->nei", rot, c0 - pivot) + pivot + trans[:, None, :]  # (n, e, 3)
        q = np.einsum("nij,ejk,nlk->neil", rot, q0, rot)  # R Q R^T
        a = np.einsum("ip,neij,jq->nepq", u, q, u)  # (n, e, 2, 2)
        d = p0 - centres
        b = np.einsum("ip,neij,nej->nep", u, q, d)
        a_inv = np.linalg.inv(a)
        s0 = -np.einsum("nepq,neq->nep", a_inv, b)
        gamma = 1 - np.einsum("nei,neij,nej->ne", d, q, d) + np.einsum("nep,nepq,neq->ne", b, a_inv, b)
        valid = gamma > 0
        # (s - s0)^T (A / gamma) (s - s0) <= 1 in mm; in pixels E = P A P / gamma; L = E^(-1/2).
        e_px = np.einsum("pq,neqr,rs->neps", px, a, px) / np.where(valid, gamma, 1.0)[..., None, None]
        w, v = np.linalg.eigh(e_px)
        lmat = np.einsum("neij,nej,nekj->neik", v, 1.0 / np.sqrt(np.maximum(w, 1e-30)), v)
        centre_px = s0 / np.asarray(pixel_mm, dtype=np.float64)
        return centre_px, lmat, valid

    def kspace(self, plane, pixel_mm, rot, trans, k: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """In-plane spectrum of the sections with T2* decay: ``k`` ``(n, S, 2)``, ``t_s`` ``(n, S)`` -> ``(n, S)``.

        Pose ``n`` applies to row ``n`` of ``k``.
        """
        return self.kspaces(plane, pixel_mm, rot, trans, k, np.zeros((1, 2)), t_s)[0]

    def kspaces(self, plane, pixel_mm, rot, trans, k: np.ndarray, shifts: np.ndarray, t_s: np.ndarray) -> list:
        """:meth:`kspace` at ``k - shifts[m]`` for each in-plane shift ``(m, 2)`` (the coil plane waves), which
        share poses, times and all but a per-line factor of the position phase."""
        centre, lmat, valid = self.sections(plane, pixel_mm, rot, trans)
        shifts = np.asarray(shifts, dtype=np.float64).reshape(-1, 2)
        outs = [np.zeros(k.shape[:-1], dtype=np.complex128) for _ in shifts]
        k0, k1 = k[..., 0], k[..., 1]
        for i, e in enumerate(self.ellipsoids):
            ok = valid[:, i]
            if not ok.any():
                continue
            lm = lmat[:, i, :, :, None]  # (n, 2, 2, 1) broadcasts over samples
            c = centre[:, i]
            scale = e.density * np.abs(lm[:, 0, 0] * lm[:, 1, 1] - lm[:, 0, 1] * lm[:, 1, 0]) * ok[:, None]
            base = scale * np.exp(-t_s / (e.t2star_ms * 1e-3)) * np.exp(-2j * np.pi * (k0 * c[:, :1] + k1 * c[:, 1:]))
            for g, out in zip(shifts, outs, strict=True):
                s0, s1 = k0 - g[0], k1 - g[1]
                q = np.hypot(lm[:, 0, 0] * s0 + lm[:, 0, 1] * s1, lm[:, 1, 0] * s0 + lm[:, 1, 1] * s1)
                small = q < 1e-9
                jinc = j1(2 * np.pi * q) / np.where(small, 1.0, q)
                jinc[small] = np.pi
                out += (base * np.exp(2j * np.pi * (c @ g))[:, None]) * jinc
        return outs

    def density_at(self, plane, pixel_mm, rot, trans, points_px: np.ndarray) -> tuple[np.ndarray, float]:
        """Density of the sections at in-plane points ``(m, 2)`` px for one pose, and the T2* (ms) of the
        last ellipsoid that contains the first point (the device's local tissue)."""
        centre, lmat, valid = self.sections(plane, pixel_mm, rot, trans)
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        rho = np.zeros(pts.shape[0])
        t2 = self.ellipsoids[0].t2star_ms
        for i, e in enumerate(self.ellipsoids):
            if not valid[0, i]:
                continue
            y = np.linalg.solve(lmat[0, i], (pts - centre[0, i]).T).T
            inside = np.sum(y * y, axis=-1) <= 1
            rho += e.density * inside
            if inside[0]:
                t2 = e.t2star_ms
        return rho, t2


@dataclass(frozen=True)
class CoilModel:
    """Receive sensitivities ``c_j(x) = sum_m amplitudes[j, m] exp(2 pi i wavevectors[m] . x)``, x in mm."""

    amplitudes: np.ndarray  # (n_coils, n_waves) complex
    wavevectors_per_mm: np.ndarray  # (n_waves, 3) cycles/mm

    @property
    def n_coils(self) -> int:
        return int(np.asarray(self.amplitudes).shape[0])

    def at(self, points_mm: np.ndarray) -> np.ndarray:
        """Sensitivities ``(..., n_coils)`` at scanner points ``(..., 3)``."""
        ph = np.exp(2j * np.pi * np.asarray(points_mm) @ np.asarray(self.wavevectors_per_mm).T)
        return ph @ np.asarray(self.amplitudes).T

    @classmethod
    def default(cls, n_coils: int) -> CoilModel:
        """A smooth, distinct, complex sensitivity per coil (a surface-coil-like tilt per channel)."""
        rng = np.random.default_rng(12345)  # fixed: the coil set is part of the simulated scanner
        waves = np.array([[0.0, 0.0, 0.0], [0.0025, 0.0012, 0.0015], [-0.0015, 0.002, -0.0022]])
        amps = np.empty((n_coils, 3), dtype=np.complex128)
        for j in range(n_coils):
            mag = np.array([1.0, 0.35, 0.25]) * (1 - 0.1 * j)
            amps[j] = mag * np.exp(1j * rng.uniform(-np.pi, np.pi, 3))
        return cls(amps, waves)


@dataclass(frozen=True)
class FieldModel:
    """Background off-resonance ``f0_hz + gradient_hz_per_mm . x`` (shim residual, B0 inhomogeneity)."""

    f0_hz: float = 12.0
    gradient_hz_per_mm: tuple[float, float, float] = (0.05, 0.08, 0.12)

    def at(self, points_mm: np.ndarray) -> np.ndarray:
        return self.f0_hz + np.asarray(points_mm) @ np.asarray(self.gradient_hz_per_mm)


def slab_factor(kappa_rad_per_mm: np.ndarray, slice_mm: float, slice_scale: float) -> np.ndarray:
    """Through-slice integral of a boxcar slab ``slice_scale * slice_mm`` thick, relative to ``slice_mm``.

    ``(1 / slice_mm) int exp(i kappa z) dz`` over the slab: ``slice_scale * sinc(kappa * thickness / 2 pi)``.
    """
    thick = slice_mm * slice_scale
    return slice_scale * np.sinc(np.asarray(kappa_rad_per_mm) * thick / (2 * np.pi))


@dataclass
class Background:
    """Everything of the simulated scanner and object that is not a device."""

    phantom: Phantom
    coils: CoilModel
    offres: FieldModel = field(default_factory=FieldModel)
    slice_scale: float = 1.05  # excited slab vs nominal thickness
