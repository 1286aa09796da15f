"""Off-resonance at the devices: their frequency from the echoes, the field's in-plane gradient, its template.

The template is simulated on resonance. The background field of a real bore (the shim's residual, the
patient's own susceptibility) adds, at a device at ``r_d``, ``f(r) = f_d + g . (r - r_d)``:

- ``f_d`` turns each echo's signal by ``exp(-2 pi i f_d TE_e)`` (the fitted amplitudes take that) and each
  sample within the readout by ``exp(-2 pi i f_d tau)``: along a radial spoke a shift of ``f_d`` over the
  pixel bandwidth, which the frame's opposite spokes cancel to first order;
- ``g`` across the device's own dipole pattern moves its k-space: the device's signal at ``k`` is the
  template at ``k + g t`` (``g`` in Hz/pixel, ``t`` the sample's time since the excitation). With the
  pattern's asymmetry that reads as a shift of the position, the same for every device (0.40 mm along phase
  at 1 ppm/cm, pipelines/README.md).

:func:`off_resonance_hz` estimates ``f_d`` from the amplitudes; :class:`FieldGradient` fits ``f_d = f_0 + g .
r_d`` across the devices of every frame of a plane (the field is static, the devices spread); and
:func:`template_k_gradient` gives the template's derivative in k, so that ``T(k + g t) ~ T(k) + t g .
grad_k T(k)`` is formed per frame without simulating a template for each estimate of ``g``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["FieldGradient", "off_resonance_hz", "spoke_derivatives_by_differences", "template_k_gradient"]

_TWO_PI = 2 * np.pi


def off_resonance_hz(amplitudes: np.ndarray, echo_times_s: np.ndarray) -> np.ndarray:
    """Each device's off-resonance from the phase of its fitted amplitudes across the echoes.

    The template holds the device's own field; a further frequency ``f`` (the background's B0 offset and
    gradient at the device, the shim's residual) turns each echo's amplitude by ``exp(-2 pi i f TE_e)``.
    Products of echoes summed over coils, ``z = sum_c a_(e+m)c conj(a_ec)``, give phase steps, and ``f`` is
    their least-squares slope against the TE steps, each weighted by ``|z|``. Consecutive echoes (``m = 1``)
    give ``f`` within ``+-1 / (2 dTE)``; with three echoes or more, echoes two apart (``m = 2``, the same
    readout direction) then refine it: a phase error that alternates with a bipolar readout's direction
    cancels there, where it would bias the consecutive steps.

    Parameters
    ----------
    amplitudes : (E, C, D) complex
        Fitted amplitudes per echo, coil and device (:attr:`~smarttrack.pipelines.ml_refinement.MlFit.amplitudes`).
    echo_times_s : (E,) float
        The echoes' TE, s.

    Returns
    -------
    (D,) float64 Hz; 0 where the amplitudes say nothing (one echo, or zero).
    """
    a = np.asarray(amplitudes, dtype=np.complex128)
    te = np.asarray(echo_times_s, dtype=np.float64)
    if a.shape[0] < 2:
        return np.zeros(a.shape[2])
    f = _phase_slope_hz(a, te, 1, np.zeros(a.shape[2]))
    return f if a.shape[0] < 3 else _phase_slope_hz(a, te, 2, f)


def _phase_slope_hz(a: np.ndarray, te: np.ndarray, m: int, around_hz: np.ndarray) -> np.ndarray:
    """``around_hz`` (D,) plus the weighted slope of the phase steps of echoes ``m`` apart, after removing it."""
    dte = (te[m:] - te[:-m])[:, None]  # (E - m, 1)
    z = np.sum(a[m:] * np.conj(a[:-m]), axis=1) * np.exp(_TWO_PI * 1j * around_hz[None, :] * dte)  # (E - m, D)
    w = np.abs(z)
    den = _TWO_PI * np.sum(w * dte**2, axis=0)
    num = -np.sum(w * np.angle(z) * dte, axis=0)
    return around_hz + np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


class FieldGradient:
    """Running weighted least-squares fit of ``f_d = f_0 + g . r_d`` over the devices of the frames of one plane.

    Each frame adds its devices' (position, frequency, weight) to the normal equations, the earlier frames'
    weighted by ``memory`` (the field is static; the memory lets the fit follow a reshim or a moved patient).
    The weights need only be proportional to each frequency's precision (a device's likelihood ratio): the
    scatter of the frequencies about the plane gives the scale, so the gradient's covariance comes from the
    data, bias and noise alike. The gradient given is shrunk towards zero by its own uncertainty (``g (1 -
    tr Cov(g) / |g|^2)``, none once it is well determined), so that noisy frequencies (a low SNR, a few
    frames) cannot move the template by a gradient the data do not support; and none at all until the
    positions seen span ``min_spread_px`` in both directions (a single device, or devices on a line, say
    nothing about the gradient across it).

    Parameters
    ----------
    memory : float
        Weight of the earlier frames at each new one, in [0, 1).
    min_spread_px : float
        Smallest standard deviation of the positions seen along the fit's weaker direction, pixels.
    """

    def __init__(self, memory: float = 0.98, min_spread_px: float = 4.0):
        if not 0 <= memory < 1:
            raise ValueError(f"memory must be in [0, 1), got {memory}")
        self.memory = memory
        self.min_spread_px = min_spread_px
        self._a = np.zeros((3, 3))  # sum w [1, x, y]^T [1, x, y]
        self._b = np.zeros(3)  # sum w f [1, x, y]
        self._ff = 0.0  # sum w f^2
        self._w2 = 0.0  # sum w^2 (the effective number of samples, (sum w)^2 / sum w^2)

    def add(self, positions_px: np.ndarray, freq_hz: np.ndarray, weights: np.ndarray | None = None) -> None:
        """Add one frame's devices: ``positions_px`` (D, 2) (read, phase) pixels, ``freq_hz`` (D,), ``weights``
        (D,) proportional to each frequency's precision (None: alike)."""
        pos = np.asarray(positions_px, dtype=np.float64).reshape(-1, 2)
        f = np.asarray(freq_hz, dtype=np.float64).reshape(-1)
        w = np.ones(f.shape) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
        ok = np.all(np.isfinite(pos), axis=1) & np.isfinite(f) & np.isfinite(w) & (w > 0)
        pos, f, w = pos[ok], f[ok], w[ok]
        x = np.concatenate([np.ones((f.size, 1)), pos], axis=1)
        m = self.memory
        self._a = m * self._a + (x * w[:, None]).T @ x
        self._b = m * self._b + x.T @ (w * f)
        self._ff = m * self._ff + float(w @ (f * f))
        self._w2 = m * m * self._w2 + float(w @ w)

    def fit(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``g`` (2,) Hz/pixel (read, phase) by least squares and its covariance (2, 2), or None while the
        positions do not span the plane (or too few devices were seen for a scatter)."""
        sw = self._a[0, 0]
        if sw <= 0:
            return None
        mean = self._a[0, 1:] / sw
        spread = self._a[1:, 1:] / sw - np.outer(mean, mean)
        n_eff = sw * sw / self._w2
        if n_eff <= 4 or np.linalg.eigvalsh(spread)[0] < self.min_spread_px**2:
            return None
        inv = np.linalg.inv(self._a)
        theta = inv @ self._b
        scatter = max(self._ff - float(theta @ self._b), 0.0) / sw * n_eff / (n_eff - 3)  # per unit weight
        return theta[1:], scatter * sw / n_eff * inv[1:, 1:]

    def gradient_hz_per_px(self) -> np.ndarray | None:
        """(2,) float64 ``g`` (read, phase) Hz/pixel shrunk by its uncertainty (class doc), or None."""
        got = self.fit()
        if got is None:
            return None
        g, cov = got
        power = float(g @ g)
        return g * max(0.0, 1.0 - float(np.trace(cov)) / power) if power > 0 else g


def spoke_derivatives_by_differences(
    spokes: Callable[[np.ndarray, np.ndarray], np.ndarray],
    angles_rad: np.ndarray,
    centers_raw: np.ndarray,
    d_angle_rad: float = 1e-3,
    d_center: float = 0.25,
) -> np.ndarray:
    """A template's derivatives in each spoke's angle and k = 0 sample, by central differences, for a
    provider that has only ``spokes(angles (P,), centers (E, P))`` (the forward model's own provider
    differentiates its interpolant directly,
    :meth:`~smarttrack.forward.provider.TemplateProvider.spoke_derivatives`, and measures the same within
    1.3e-4 of the largest value, at a fifth of the cost).

    Returns
    -------
    (2, E, P, S) complex ``[d/d angle (per rad), d/d centre (per raw sample)]``.
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    centers = np.asarray(centers_raw, dtype=np.float64)
    # The four displaced sets of spokes in one call: a provider's cost is mostly per call, not per spoke.
    n_p = angles.size
    displaced = np.asarray(
        spokes(
            np.concatenate([angles + d_angle_rad, angles - d_angle_rad, angles, angles]),
            np.concatenate([centers, centers, centers + d_center, centers - d_center], axis=1),
        )
    )
    ahead, behind, later, earlier = (displaced[:, i * n_p : (i + 1) * n_p] for i in range(4))
    return np.stack([(ahead - behind) / (2 * d_angle_rad), (later - earlier) / (2 * d_center)])


def template_k_gradient(
    derivatives: np.ndarray, angles_rad: np.ndarray, centers_raw: np.ndarray, n_raw: int
) -> np.ndarray:
    """The template's derivative in k at each sample of a set of spokes, from its derivatives in the spokes'
    angle and centre.

    ``derivatives`` (2, E, P, S): ``d/d angle`` (per rad) and ``d/d centre`` (per raw sample) of the template
    on the raw readout (:func:`spoke_derivatives_by_differences`, or a provider's own). A spoke's sample
    ``s`` is at ``k = r u``, ``r = (s - c) / n_raw`` cycles/pixel and ``u = (cos, sin)(angle)``, at its own
    acquisition time. Moving the centre by ``+d`` samples the template at ``r - d / n_raw`` (the radial
    derivative); turning the angle samples along ``u_perp = (-sin, cos)`` (``dT/dtheta = r dT/dk_perp``,
    which says nothing at ``r = 0``: taken as 0 there).

    Returns
    -------
    (2, E, P, S) complex64 ``dT/dk`` (read, phase) per cycle/pixel on the raw readout (a linear readout
    transform, the oversampling's removal, commutes with it).
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    centers = np.asarray(centers_raw, dtype=np.float64)
    d_theta, d_center = derivatives[0], derivatives[1]
    d_r = -n_raw * d_center
    r = (np.arange(d_r.shape[-1])[None, None, :] - centers[:, :, None]) / n_raw  # (E, P, S) cycles/pixel
    safe = np.where(np.abs(r) > 0.5 / n_raw, r, np.inf)
    d_perp = d_theta / safe
    cos, sin = np.cos(angles)[None, :, None], np.sin(angles)[None, :, None]
    out = np.stack([cos * d_r - sin * d_perp, sin * d_r + cos * d_perp])
    return out.astype(np.complex64)
