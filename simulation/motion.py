"""Rigid motion of a phantom and device paths over time, evaluated per readout.

All motions are functions of time arrays (seconds since the measurement start). The paper's motions:
markers moved along B0 (feet-head) at up to 40 mm/s, rotated in the coronal plane, moved and rotated with
abrupt velocity changes; a needle inserted and retracted along its axis at varying speeds.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .phantom import rotation_matrix

__all__ = ["RigidMotion", "bending_insertion", "sweep_phase", "insertion_path"]

Pose = tuple[np.ndarray, np.ndarray]  # rotations (n, 3, 3), translations (n, 3) mm


def sweep_phase(t_s: np.ndarray, omega_lo: float, omega_hi: float, period_s: float) -> np.ndarray:
    """Phase ``int omega dt`` of an oscillation whose angular rate sweeps ``omega_lo -> omega_hi -> omega_lo``.

    ``omega(t) = omega_lo + (omega_hi - omega_lo) (1 - cos(2 pi t / period)) / 2``: speeds vary smoothly,
    so one stream holds slow and fast motion. Returns radians, same shape as ``t_s``.
    """
    t = np.asarray(t_s, dtype=np.float64)
    mean = (omega_lo + omega_hi) / 2
    return mean * t - (omega_hi - omega_lo) / 2 * period_s / (2 * np.pi) * np.sin(2 * np.pi * t / period_s)


class RigidMotion:
    """A rigid pose over time about a pivot: ``x(t) = R(t) (x0 - pivot) + pivot + d(t)``."""

    def __init__(self, pose: Callable[[np.ndarray], Pose], pivot_mm=(0.0, 0.0, 0.0)):
        self._pose = pose
        self.pivot_mm = np.asarray(pivot_mm, dtype=np.float64)

    def pose_at(self, t_s: np.ndarray) -> Pose:
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        return self._pose(t)

    def apply(self, points_mm: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        """Body points ``(m, 3)`` at times ``(n,)`` -> ``(n, m, 3)`` scanner mm."""
        rot, trans = self.pose_at(t_s)
        p = np.asarray(points_mm, dtype=np.float64) - self.pivot_mm
        return np.einsum("nij,mj->nmi", rot, p) + self.pivot_mm + trans[:, None, :]

    @classmethod
    def stationary(cls, pivot_mm=(0.0, 0.0, 0.0)) -> RigidMotion:
        return cls(lambda t: (np.broadcast_to(np.eye(3), (t.size, 3, 3)), np.zeros((t.size, 3))), pivot_mm)

    @classmethod
    def linear(
        cls, axis, amplitude_mm: float, peak_speed_mm_s: float, period_s: float = 20.0, pivot_mm=(0.0, 0.0, 0.0)
    ) -> RigidMotion:
        """Back and forth along ``axis``, ``amplitude * sin(phase)``, peak speed ``peak_speed_mm_s``."""
        a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
        hi = peak_speed_mm_s / amplitude_mm
        lo = hi / 5

        def pose(t):
            s = amplitude_mm * np.sin(sweep_phase(t, lo, hi, period_s))
            return np.broadcast_to(np.eye(3), (t.size, 3, 3)), s[:, None] * a

        return cls(pose, pivot_mm)

    @classmethod
    def rotation(
        cls, axis, max_angle_deg: float, peak_rate_deg_s: float, period_s: float = 20.0, pivot_mm=(0.0, 0.0, 0.0)
    ) -> RigidMotion:
        """Rocking about ``axis`` through the pivot, ``max_angle * sin(phase)``."""
        hi = peak_rate_deg_s / max_angle_deg
        lo = hi / 5

        def pose(t):
            ang = np.deg2rad(max_angle_deg) * np.sin(sweep_phase(t, lo, hi, period_s))
            return rotation_matrix(axis, ang), np.zeros((t.size, 3))

        return cls(pose, pivot_mm)

    @classmethod
    def breathing(cls, axis, amplitude_mm: float, frequency_hz: float, pivot_mm=(0.0, 0.0, 0.0)) -> RigidMotion:
        """Respiratory translation along ``axis``: ``amplitude_mm sin(2 pi f t)`` (peak-to-peak twice it)."""
        a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)

        def pose(t):
            s = amplitude_mm * np.sin(2 * np.pi * frequency_hz * t)
            return np.broadcast_to(np.eye(3), (t.size, 3, 3)), s[:, None] * a

        return cls(pose, pivot_mm)

    @classmethod
    def chaos(
        cls,
        seed: int,
        duration_s: float,
        in_plane_axes,
        normal,
        *,
        max_speed_mm_s: float = 40.0,
        max_rate_deg_s: float = 90.0,
        bound_mm: float = 15.0,
        bound_deg: float = 40.0,
        segment_s=(0.3, 1.2),
        pivot_mm=(0.0, 0.0, 0.0),
    ) -> RigidMotion:
        """Translation in a plane plus rotation about its normal with piecewise-constant velocities.

        Each segment (random length in ``segment_s``) draws a new velocity and angular rate, so velocity
        changes abruptly; a component that would leave ``bound_mm`` / ``bound_deg`` is turned back.
        """
        rng = np.random.default_rng(seed)
        ax = np.asarray(in_plane_axes, dtype=np.float64)  # (2, 3)
        knots_t, knots_x, knots_a = [0.0], [np.zeros(2)], [0.0]
        while knots_t[-1] < duration_s + 1.0:
            dt = rng.uniform(*segment_s)
            v = rng.uniform(-1, 1, 2) * max_speed_mm_s / np.sqrt(2)
            w = rng.uniform(-1, 1) * max_rate_deg_s
            x_end, a_end = knots_x[-1] + v * dt, knots_a[-1] + w * dt
            v = np.where(np.abs(x_end) > bound_mm, -v, v)
            w = -w if abs(a_end) > bound_deg else w
            knots_t.append(knots_t[-1] + dt)
            knots_x.append(knots_x[-1] + v * dt)
            knots_a.append(knots_a[-1] + w * dt)
        kt, kx, ka = np.array(knots_t), np.array(knots_x), np.array(knots_a)

        def pose(t):
            x = np.stack([np.interp(t, kt, kx[:, i]) for i in range(2)], -1)
            ang = np.deg2rad(np.interp(t, kt, ka))
            return rotation_matrix(normal, ang), x @ ax

        return cls(pose, pivot_mm)


def insertion_path(tip0_mm, direction, depth_mm: float, peak_speed_mm_s: float, period_s: float = 20.0):
    """Needle tip ``tip0 + s(t) direction`` inserted to ``depth_mm`` and retracted, ``s = depth (1 - cos) / 2``.

    Returns ``f(t) -> (n, 3)``.
    """
    d = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    tip0 = np.asarray(tip0_mm, dtype=np.float64)
    hi = 2 * peak_speed_mm_s / depth_mm
    lo = hi / 5

    def path(t):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = depth_mm * (1 - np.cos(sweep_phase(t, lo, hi, period_s))) / 2
        return tip0 + s[:, None] * d

    return path


def bending_insertion(
    tip0_mm, direction, bend_dir, speed_mm_s: float, bend_radius_mm: float, duration_s: float, motion: RigidMotion
):
    """A needle tip advanced at constant ``speed_mm_s`` for ``duration_s`` (then held) along a circular arc.

    The arc starts at ``tip0_mm`` along ``direction`` and curves towards ``bend_dir`` (made orthogonal to it)
    with radius ``bend_radius_mm``: after a path length ``s`` the tip has deviated by about ``s^2 / (2 R)``.
    The tissue's ``motion`` (breathing) is applied on top. Returns ``f(t) -> (n, 3)``.
    """
    d = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    b = np.asarray(bend_dir, dtype=np.float64)
    b = b - (b @ d) * d
    b /= np.linalg.norm(b)
    tip0 = np.asarray(tip0_mm, dtype=np.float64)

    def path(t):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = speed_mm_s * np.clip(t, 0.0, duration_s)
        phi = s / bend_radius_mm
        body = tip0 + bend_radius_mm * (np.sin(phi)[:, None] * d + (1 - np.cos(phi))[:, None] * b)
        rot, trans = motion.pose_at(t)
        return np.einsum("nij,nj->ni", rot, body - motion.pivot_mm) + motion.pivot_mm + trans

    return path
