"""The Cramér-Rao lower bound on a device's in-plane position from one undersampled frame, and its ML estimate.

Signal model of one frame (raw forward-order samples, every echo ``e``, coil ``c``, sample ``j`` of its
spokes): ``s_ecj = a_ec T_ej exp(-2 pi i k_ej . r) + n_ecj``, ``n`` circular complex white Gaussian noise of
variance ``sigma_c^2`` (``E|n|^2``, real and imaginary parts ``sigma_c^2 / 2`` each), ``T_ej`` the template
(the device at the FOV centre, :class:`~smarttrack.forward.provider.TemplateProvider`), ``k_ej`` in
cycles/pixel at the frame's own spokes and echo centres, ``r`` in pixels from the FOV centre. The complex
amplitudes ``a_ec`` (coil sensitivity, proton density, template scale and phase) and ``sigma_c`` are unknown.

With ``m_e(r) = T_e * exp(-2 pi i k_e . r)`` and the amplitude eliminated (Schur complement of the Fisher
matrix, or the projected derivative ``P_m^perp dm/dr``), the Fisher information in ``r`` is

    J = 8 pi^2 sum_ec |a_ec|^2 / sigma_c^2 * W_e * Cov_e(k),   W_e = sum_j |T_ej|^2,

``Cov_e(k)`` the 2 x 2 covariance of the k positions weighted by ``|T_ej|^2``: not the second moment, the
mean is subtracted, which is what the unknown phase of ``a_ec`` costs. ``sigma_c`` costs nothing (the Fisher
matrix of a Gaussian is block diagonal between mean and variance parameters). The derivation is in
pipelines/README.md ("Cramér-Rao bound"). ``J`` does not depend on ``r`` nor on the template's phase: a shift
only changes phases. In mm: ``J_mm = diag(1/px) J diag(1/px)``, ``px = header.pixel_mm``; the bound is
``J_mm^-1``.

:func:`ml_position` is the maximum-likelihood estimate under the same model (the amplitudes solved in closed
form, Newton steps on the concentrated likelihood): the reference the bound is checked against
(tests/test_pipelines_crlb.py) and the best a detector on raw k-space can do at high SNR.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from smarttrack.protocol.messages import SequenceHeader

__all__ = [
    "PositionBound",
    "frame_spokes",
    "spoke_k_cycles",
    "position_fisher_px",
    "template_spread",
    "position_crlb",
    "bound_from_fisher",
    "fit_amplitudes",
    "concentrated_log_likelihood",
    "ml_position",
]


@dataclass(frozen=True)
class PositionBound:
    """The bound of one device in one frame.

    Attributes
    ----------
    cov_mm2 : (2, 2) float64
        Lower bound on the covariance of any unbiased (u, v) estimate, mm^2.
    sd_mm : (2,) float64
        Per-axis bound on the standard deviation, ``sqrt(diag(cov_mm2))``, mm.
    fisher_px : (2, 2) float64
        Fisher information in pixels^-2 (read, phase).
    """

    cov_mm2: np.ndarray
    sd_mm: np.ndarray
    fisher_px: np.ndarray

    @property
    def rms_mm(self) -> float:
        """Bound on the root-mean-square radial error ``sqrt(trace(cov_mm2))``, mm."""
        return float(np.sqrt(np.trace(self.cov_mm2)))


def frame_spokes(
    header: SequenceHeader, profiles: np.ndarray, centers: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Angles ``(P,)`` rad and centres ``(n_echoes, P)`` raw samples of a frame's profiles.

    ``centers`` None: every echo at ``header.echo_center(e)`` (what the simulator and a header-only stream
    have); a frame's own ``Frame.centers`` may be passed instead.
    """
    idx = np.asarray(profiles, dtype=np.int64)
    angles = np.asarray(header.angles_rad, dtype=np.float64)[idx]
    if centers is None:
        centers = np.repeat([[header.echo_center(e)] for e in range(header.n_echoes)], idx.size, axis=1)
    return angles, np.asarray(centers, dtype=np.float64)


def spoke_k_cycles(n_samples: int, angles_rad: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Raw forward-order k of radial spokes: ``(n_echoes, P, n_samples, 2)`` cycles/pixel (read, phase).

    Sample ``s`` of echo ``e`` on spoke ``p`` is at ``(s - centers[e, p]) / n_samples * (cos, sin)(angle_p)``
    (the oversampled readout: ``n_samples`` raw samples span one cycle/pixel).
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    s = np.arange(n_samples, dtype=np.float64)
    rho = (s[None, None, :] - np.asarray(centers, dtype=np.float64)[:, :, None]) / n_samples
    return np.stack([rho * np.cos(angles)[None, :, None], rho * np.sin(angles)[None, :, None]], axis=-1)


def _per_coil(sigma: float | np.ndarray, n_coils: int) -> np.ndarray:
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (n_coils,))
    if not np.all(s > 0):
        raise ValueError(f"sigma must be positive, got {s}")
    return s


def position_fisher_px(
    template: np.ndarray, k: np.ndarray, amplitude: np.ndarray, sigma: float | np.ndarray
) -> np.ndarray:
    """Fisher information of the in-plane position with the complex amplitudes eliminated, pixels^-2.

    Parameters
    ----------
    template : (n_echoes, ...) complex
        Template samples ``T_e`` at the frame's k (any trailing shape, e.g. ``(P, n_samples)``).
    k : (n_echoes, ..., 2) float
        Their k positions, cycles/pixel (read, phase).
    amplitude : (n_echoes, n_coils) complex or float
        ``a_ec``; only ``|a_ec|`` enters.
    sigma : float or (n_coils,)
        Complex noise standard deviation per sample (``E|n|^2 = sigma^2``), per coil.

    Returns
    -------
    (2, 2) float64
        ``8 pi^2 sum_ec |a_ec|^2 / sigma_c^2 W_e Cov_e(k)`` (module docstring).
    """
    t = np.asarray(template)
    kk = np.asarray(k, dtype=np.float64)
    a2 = np.abs(np.asarray(amplitude)) ** 2
    n_e = t.shape[0]
    if kk.shape != (*t.shape, 2):
        raise ValueError(f"k must be template.shape + (2,) = {(*t.shape, 2)}, got {kk.shape}")
    if a2.ndim != 2 or a2.shape[0] != n_e:
        raise ValueError(f"amplitude must be (n_echoes, n_coils) = ({n_e}, C), got {a2.shape}")
    s = _per_coil(sigma, a2.shape[1])
    snr2 = a2 / s[None, :] ** 2  # (E, C)
    return 8 * np.pi**2 * np.einsum("e,eab->ab", snr2.sum(axis=1), template_spread(t, kk))


def template_spread(template: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``W_e Cov_e(k) = sum_j w_j (k_j - kbar)(k_j - kbar)^T``, ``w = |T_ej|^2``, per echo: (n_echoes, 2, 2) float64.

    The amplitude-free part of the Fisher information (:func:`position_fisher_px`): ``template`` (n_echoes, ...)
    at ``k`` (n_echoes, ..., 2) cycles/pixel; an echo without template energy gives zeros.
    """
    t = np.asarray(template)
    n_e = t.shape[0]
    kk = np.asarray(k, dtype=np.float64).reshape(n_e, -1, 2)
    out = np.zeros((n_e, 2, 2))
    for e in range(n_e):
        w = (np.abs(t[e]) ** 2).ravel().astype(np.float64)
        total = w.sum()
        if total <= 0:
            continue
        d = kk[e] - w @ kk[e] / total
        out[e] = (d.T * w) @ d
    return out


def bound_from_fisher(fisher_px: np.ndarray, pixel_mm: tuple[float, float]) -> PositionBound:
    """The bound in mm of a Fisher matrix in pixels^-2 (``r_mm = r_px * pixel_mm`` per axis)."""
    scale = np.diag(1.0 / np.asarray(pixel_mm, dtype=np.float64))
    fisher_mm = scale @ fisher_px @ scale
    cov = np.linalg.inv(fisher_mm)
    cov = (cov + cov.T) / 2
    return PositionBound(cov, np.sqrt(np.diag(cov)), np.asarray(fisher_px, dtype=np.float64))


def position_crlb(
    header: SequenceHeader,
    templates,
    plane: int,
    profiles: np.ndarray,
    amplitude: np.ndarray,
    sigma: float | np.ndarray,
    *,
    centers: np.ndarray | None = None,
    echoes: tuple[int, ...] | None = None,
) -> PositionBound:
    """Cramér-Rao bound on a device's in-plane (u, v) position from one frame.

    Parameters
    ----------
    header : SequenceHeader
        Angles, echo centres, readout length and pixel size.
    templates : TemplateProvider
        ``spokes(plane, angles_rad, centers) -> (n_echoes, P, n_samples)`` raw template samples.
    plane : int
        Index into ``header.planes``.
    profiles : (P,) int
        The frame's profile numbers (``frame_profiles(header, repetition)``, ``Frame.profiles``).
    amplitude : (n_echoes, n_coils) complex or float
        The device's amplitude ``a_ec`` relative to the template, per echo and coil.
    sigma : float or (n_coils,)
        Complex noise std per raw sample, per coil (:func:`smarttrack.simulation.stream.noise_sigma`).
    centers : (n_echoes, P) float, optional
        Each spoke's k = 0 raw sample (default: the header's echo centres).
    echoes : tuple of int, optional
        Only these echoes carry information (e.g. those of the echo product); default all.

    Returns
    -------
    PositionBound
        ``cov_mm2`` (2, 2) mm^2, ``sd_mm`` (2,) mm, ``fisher_px``.
    """
    angles, cen = frame_spokes(header, profiles, centers)
    t = np.asarray(templates.spokes(plane, angles, cen))
    k = spoke_k_cycles(header.n_samples, angles, cen)
    a = np.asarray(amplitude)
    if echoes is not None:
        sel = list(echoes)
        t, k, a = t[sel], k[sel], a[sel]
    return bound_from_fisher(position_fisher_px(t, k, a, sigma), header.pixel_mm)


def _correlations(data: np.ndarray, template: np.ndarray, k: np.ndarray, r_px: np.ndarray, order: int):
    """``z_ec = m_e(r)^H s_ec`` and, for ``order`` >= 1 / 2, its first / second derivatives in r."""
    n_e = template.shape[0]
    t = template.reshape(n_e, -1)
    kk = k.reshape(n_e, -1, 2)
    s = data.reshape(n_e, data.shape[1], -1)
    g = np.conj(t) * np.exp(2j * np.pi * (kk @ np.asarray(r_px, dtype=np.float64)))  # (E, N)
    z = np.einsum("ecn,en->ec", s, g)
    if order == 0:
        return z, None, None
    gk = g[:, :, None] * (2j * np.pi * kk)  # (E, N, 2)
    dz = np.einsum("ecn,ena->eca", s, gk)
    if order == 1:
        return z, dz, None
    gkk = gk[:, :, :, None] * (2j * np.pi * kk)[:, :, None, :]  # (E, N, 2, 2)
    d2z = np.einsum("ecn,enab->ecab", s, gkk)
    return z, dz, d2z


def fit_amplitudes(data: np.ndarray, template: np.ndarray, k: np.ndarray, r_px: np.ndarray) -> np.ndarray:
    """Least-squares amplitudes ``a_ec = m_e^H s_ec / m_e^H m_e`` at position ``r_px``: ``(n_echoes, n_coils)``.

    ``data`` (n_echoes, n_coils, ...) raw samples; ``template`` (n_echoes, ...), ``k`` (n_echoes, ..., 2)
    cycles/pixel; ``r_px`` (2,) pixels from the FOV centre (read, phase).
    """
    z, _, _ = _correlations(data, template, k, r_px, 0)
    w = (np.abs(template.reshape(template.shape[0], -1)) ** 2).sum(axis=1)
    return z / w[:, None]


def concentrated_log_likelihood(
    data: np.ndarray, template: np.ndarray, k: np.ndarray, r_px: np.ndarray, sigma: float | np.ndarray = 1.0
) -> float:
    """``sum_ec |m_e(r)^H s_ec|^2 / (sigma_c^2 W_e)``: the log likelihood up to a constant, amplitudes solved."""
    z, _, _ = _correlations(data, template, k, r_px, 0)
    s = _per_coil(sigma, z.shape[1])
    w = (np.abs(template.reshape(template.shape[0], -1)) ** 2).sum(axis=1)
    return float(np.sum(np.abs(z) ** 2 / (w[:, None] * s[None, :] ** 2)))


def ml_position(
    data: np.ndarray,
    template: np.ndarray,
    k: np.ndarray,
    start_px: np.ndarray,
    sigma: float | np.ndarray = 1.0,
    *,
    n_iter: int = 8,
    max_step_px: float = 0.5,
    tol_px: float = 1e-6,
) -> np.ndarray:
    """Maximum-likelihood position (pixels, read / phase) near ``start_px``: Newton on the concentrated likelihood.

    Parameters
    ----------
    data : (n_echoes, n_coils, ...) complex
        Raw samples of one frame (forward order), the device alone or dominant near ``start_px``.
    template : (n_echoes, ...) complex
        Template samples at the same k.
    k : (n_echoes, ..., 2) float
        cycles/pixel.
    start_px : (2,)
        Start (a PC peak); the likelihood is maximised locally, steps capped at ``max_step_px``.
    sigma : float or (n_coils,)
        Per-coil noise std (weights the coils; a common scale does not move the estimate).

    Returns
    -------
    (2,) float64
        ``argmax_r sum_ec |m_e(r)^H s_ec|^2 / (sigma_c^2 W_e)``; a step that fails to raise the likelihood is
        halved (at most 4 times), so the result is never worse than the start.
    """
    n_e = template.shape[0]
    s = _per_coil(sigma, data.shape[1])
    w = (np.abs(template.reshape(n_e, -1)) ** 2).sum(axis=1)
    scale = 1.0 / (w[:, None] * s[None, :] ** 2)  # (E, C)
    r = np.asarray(start_px, dtype=np.float64).copy()
    f_r = concentrated_log_likelihood(data, template, k, r, s)
    for _ in range(n_iter):
        z, dz, d2z = _correlations(data, template, k, r, 2)
        # f = sum scale |z|^2: gradient 2 Re(conj(z) dz), Hessian 2 Re(conj(dz_a) dz_b + conj(z) d2z_ab)
        grad = 2 * np.einsum("ec,ec,eca->a", scale, np.conj(z), dz).real
        hess = (
            2
            * (
                np.einsum("ec,eca,ecb->ab", scale, np.conj(dz), dz)
                + np.einsum("ec,ec,ecab->ab", scale, np.conj(z), d2z)
            ).real
        )
        eig = np.linalg.eigvalsh(hess)
        if eig.max() < 0:  # concave here: Newton step towards the maximum
            step = -np.linalg.solve(hess, grad)
        else:  # not concave (far from a peak): gradient ascent scaled by the curvature's size
            step = grad / max(np.abs(eig).max(), 1e-12)
        norm = np.linalg.norm(step)
        if norm > max_step_px:
            step *= max_step_px / norm
        for _ in range(5):
            f_new = concentrated_log_likelihood(data, template, k, r + step, s)
            if f_new >= f_r:
                break
            step /= 2
        else:
            break
        r, f_r = r + step, f_new
        if np.linalg.norm(step) < tol_px:
            break
    return r
