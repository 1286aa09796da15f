"""Maximum-likelihood refinement of device positions on the raw k-space, and the covariance it gives.

The model is the Cramér-Rao bound's (:mod:`smarttrack.pipelines.crlb`) with every device of the frame in it:
``s_ec = sum_d a_ecd T_e exp(-2 pi i k_e . r_d) + background + noise`` on the working readout's samples of
the echoes used. Starting from the PC peaks, each iteration

1. fits the complex amplitudes ``a_ecd`` of all modelled devices jointly at their current positions by
   least squares (per echo and coil: the other devices' modelled signal is what is subtracted from each
   device's data, whatever their distance; far devices cost nothing extra);
2. takes one Gauss-Newton step per device on its concentrated log likelihood ``sum_ec |m_e(r)^H y_ecd|^2 /
   (sigma_c^2 W_e)``, ``y_d`` the data less the other devices' model (the likelihood of
   :func:`~smarttrack.pipelines.crlb.ml_position`, all devices at once): the gradient is also the joint
   likelihood's (envelope theorem), the Hessian minus the bound's Fisher information (exact Newton on
   request). The least-squares residual is orthogonal to every device's model, so ``m_d^H y_d = a_d W``
   needs no sum over the samples; only two derivative correlations of the residual do (five for Newton).
   Steps that lower the joint likelihood are halved.

The background (the anatomy) is handled twice. Echo 1 is not white-marker dephased and is nearly all
background; the dephasing gradient scales the slab's signal in each later echo by one complex factor per
echo and coil, so by default (``background_echo = 0``) echo 1's data times those factors, fitted by least
squares jointly with the devices' amplitudes at their PC peaks, is subtracted from the echoes used
(:func:`refine_ml`'s ``reference``; it took the background's part of the noise-free floor from 0.024
to 0.002 mm, pipelines/README.md). What is left is the frame's lowest spatial frequencies: the samples
nearer the k-space centre than ``background_k_min`` are left out of the likelihood, the limit of a free
nuisance value per low-k sample. They carry little of the position information (the bound weights a
sample by its distance from the weighted mean k), so the cost in the bound is small. Echo 1 itself is
left out (measured before the reference echo: echoes 2-4 with ``k >= 0.04`` cycles/pixel give 1.1x the
all-echo bound at SNR 20; echo 1 added at ``k >= 0.25`` the same).

The bore's own field is estimated from the data (:mod:`.off_resonance`, ``off_resonance = "field"``): each
device's frequency from its amplitudes across the echoes, the in-plane gradient from a plane through them
over the frames, and the template moved in k by that gradient (it otherwise reads as a shift of every
device alike).

The Fisher information at the estimate (the bound's closed form with the fitted amplitudes and the
frame's noise sigma, :func:`~smarttrack.pipelines.crlb.template_spread`) is the measurement covariance the
tracker can take per frame instead of a fixed constant.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.stats import chi2

from smarttrack.forward.forecast import plane_gradient
from smarttrack.protocol.messages import Level

from .frame import Frame
from .incremental import LineState
from .noise import estimate_noise_sigma, margin_power, sigma_from_power
from .off_resonance import FieldGradient, off_resonance_hz, spoke_derivatives_by_differences, template_k_gradient
from .patterns import Pattern
from .peaks import Candidates
from .registry import ChainContext, Stage, check, event, param, register_stage
from .tracking_stages import pixels_to_plane_mm

__all__ = [
    "LikelihoodModel",
    "MlFit",
    "MlRefinement",
    "NoiseEstimation",
    "false_alarm_log_lr",
    "likelihood_model",
    "refine_ml",
    "subtract_reference_background",
]

_TWO_PI = 2 * np.pi
# off_resonance: a pattern's model is rebuilt when the gradient estimate moved by more than this fraction of
# it (half the gradient in the template left a floor of 0.0102 mm against 0.0079 with all of it, pipelines/README.md)
_FIELD_TOLERANCE = 0.1
# ... and not built for a gradient below this (Hz/pixel): it moves the template by under 5e-5 cycles/pixel over
# the echoes, where the paper stream's 0.15 Hz/pixel moved the devices by 0.006 mm
_FIELD_MIN_HZ_PER_PX = 0.005
_FRAMES_KEPT = 8  # frames whose lines noise_estimation holds at once (a frame's lines, then the next's)


@dataclass(frozen=True)
class LikelihoodModel:
    """What the refinement computes once per sampling pattern and plane.

    Attributes
    ----------
    template : (E, N) complex64
        Template samples of the echoes used, zero at the samples left out (background, missing lines).
    k : (E, N, 2) float32
        Their k, cycles/pixel (read, phase).
    energy : (E,) float64
        ``W_e = sum |T_e|^2``.
    factors : (E, 5, N) float32
        ``2 pi k_x, 2 pi k_y, (2 pi)^2 k_x^2, (2 pi)^2 k_x k_y, (2 pi)^2 k_y^2``: the derivative weights.
    moments : (E, 5) float64
        ``sum_j |T_ej|^2 factors[e, :, j]``.
    weights : (E, 6, N) complex64
        ``|T_ej|^2 [1, factors[e, :, j]]`` (real values; complex so that the products with the phase ramps
        need no conversion).
    conj_template_factors : (E, 6, N) complex64
        ``conj(T_ej) [1, factors[e, :, j]]``: the data's products with it are correlated with the ramps.
    spread : (E, 2, 2) float64
        ``W_e Cov_e(k)`` (:func:`~smarttrack.pipelines.crlb.template_spread`).
    used : (E, N) bool
        The samples the likelihood uses (the template's non-zero ones).
    shared_k : bool
        Every echo samples the same k (one echo group): the phase ramps are computed once.
    readout_time_s : (E, N) float32 or None
        Each sample's time from its echo's k = 0 (negative before it; reversed echoes run backwards): where
        a device's off-resonance turns into phase within the readout. None: off-resonance not modelled.
    """

    template: np.ndarray
    k: np.ndarray
    energy: np.ndarray
    factors: np.ndarray
    moments: np.ndarray
    weights: np.ndarray
    conj_template_factors: np.ndarray
    spread: np.ndarray
    used: np.ndarray
    shared_k: bool
    readout_time_s: np.ndarray | None = None


def likelihood_model(
    template: np.ndarray,
    k: np.ndarray,
    keep: np.ndarray | None = None,
    readout_time_s: np.ndarray | None = None,
) -> LikelihoodModel:
    """The :class:`LikelihoodModel` of template samples ``(E, ...)`` at k ``(E, ..., 2)``; ``keep`` (E, ...) bool
    marks the samples the likelihood uses (None: all); ``readout_time_s`` (E, ...) each sample's time from its
    echo's k = 0, for the devices' off-resonance (None: not modelled)."""
    n_e = template.shape[0]
    t = np.asarray(template, dtype=np.complex64).reshape(n_e, -1)
    kk = np.asarray(k, dtype=np.float64).reshape(n_e, -1, 2)
    if kk.shape[1] != t.shape[1]:
        raise ValueError(f"template {template.shape} and k {k.shape} do not describe the same samples")
    if keep is not None:
        t = np.where(np.asarray(keep, dtype=bool).reshape(n_e, -1), t, 0).astype(np.complex64)
    w = t.real.astype(np.float64) ** 2 + t.imag.astype(np.float64) ** 2
    kx, ky = kk[..., 0], kk[..., 1]
    tau2 = _TWO_PI**2
    with_one = np.empty((n_e, 6, t.shape[1]))  # [1, factors]
    with_one[:, 0] = 1.0
    with_one[:, 1], with_one[:, 2] = _TWO_PI * kx, _TWO_PI * ky
    with_one[:, 3], with_one[:, 4], with_one[:, 5] = tau2 * kx * kx, tau2 * kx * ky, tau2 * ky * ky
    factors = with_one[:, 1:]
    energy = w.sum(axis=1)
    moments = np.einsum("en,efn->ef", w, factors)
    # W Cov(k) = sum w k k^T - (sum w k)(sum w k)^T / W, from the moments (crlb.template_spread's value)
    first = moments[:, :2] / _TWO_PI
    second = moments[:, [2, 3, 3, 4]].reshape(n_e, 2, 2) / tau2
    spread = second - first[:, :, None] * first[:, None, :] / np.where(energy > 0, energy, 1.0)[:, None, None]
    return LikelihoodModel(
        template=np.ascontiguousarray(t),
        k=kk.astype(np.float32),
        energy=energy,
        factors=factors.astype(np.float32),
        moments=moments,
        weights=(w[:, None] * with_one).astype(np.complex64),
        conj_template_factors=(np.conj(t)[:, None] * with_one).astype(np.complex64),
        spread=np.where(energy[:, None, None] > 0, spread, 0.0),
        used=t != 0,
        shared_k=bool(np.all(kk == kk[:1])),
        readout_time_s=None if readout_time_s is None else np.asarray(readout_time_s, np.float32).reshape(n_e, -1),
    )


@dataclass(frozen=True)
class MlFit:
    """The result of :func:`refine_ml` for ``D`` devices.

    ``positions_px`` (D, 2) float64 (read, phase) pixels from the FOV centre; ``amplitudes`` (E, C, D) complex128;
    ``fisher_px`` (D, 2, 2) float64, pixels^-2 (with the ``sigma`` given: in units of it squared when 1);
    ``log_lr`` (D,) float64 ``sum_ec |a_ecd|^2 W_e / sigma_c^2``: the log likelihood ratio of each device against
    its absence (twice it is chi-square with ``2 E C`` degrees of freedom where there is none);
    ``off_resonance_hz`` (D,) float64 each device's off-resonance from its amplitudes (None: no echo times given);
    ``background_scale`` (E, C) complex128 the reference's fitted multiples, removed (None: no reference given).
    """

    positions_px: np.ndarray
    amplitudes: np.ndarray
    fisher_px: np.ndarray
    log_lr: np.ndarray
    off_resonance_hz: np.ndarray | None = None
    background_scale: np.ndarray | None = None


def _ramps(model: LikelihoodModel, pos: np.ndarray, freq_hz: np.ndarray | None = None) -> np.ndarray:
    """(E or 1, D, N) complex64 ``exp(-2 pi i (k . r_d + f_d t))``: each device's shift, and with ``freq_hz``
    (D,) its off-resonance over the samples' readout times (then always one ramp per echo)."""
    shared = model.shared_k and freq_hz is None
    k = model.k[:1] if shared else model.k
    phase = k @ (-_TWO_PI * pos.T).astype(np.float32)  # (E or 1, N, D) rad
    if freq_hz is not None:
        if model.readout_time_s is None:
            raise ValueError("the model has no readout times: build it with readout_time_s to model off-resonance")
        phase = phase + model.readout_time_s[:, :, None] * (-_TWO_PI * freq_hz).astype(np.float32)
    phase = phase.transpose(0, 2, 1)  # (E or 1, D, N)
    out = np.empty(phase.shape, np.complex64)
    out.real = np.cos(phase)  # float32 cos and sin: several times cheaper than a complex exp
    out.imag = np.sin(phase)
    return out


def _fisher(model: LikelihoodModel, amps: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """(D, 2, 2) ``8 pi^2 sum_ec |a_ecd|^2 / sigma_c^2 W_e Cov_e(k)`` (the bound's closed form)."""
    a2 = np.abs(amps) ** 2 / sigma[None, :, None] ** 2  # (E, C, D)
    return 8 * np.pi**2 * np.einsum("ed,eab->dab", a2.sum(axis=1), model.spread)


@functools.lru_cache(maxsize=32)
def _pair_index(n_d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The device pairs ``i < j`` of ``n_d`` devices (n_pairs,) int64 each, and ``arange(n_d)`` (the
    diagonal); cached, as ``triu_indices`` costs more than the products it indexes."""
    i, j = np.triu_indices(n_d, 1)
    return i, j, np.arange(n_d)


def _data_correlands(model: LikelihoodModel, data: np.ndarray, n_f: int) -> np.ndarray:
    """(E, C * (1 + n_f), N) complex64 ``s_ec conj(T_e) [1, factors_1..n_f]``: what every evaluation correlates
    with the devices' conjugate ramps (the data's part of the normal equations and of the residual's
    derivative correlations), computed once per frame instead of once per evaluation."""
    n_e, n_c, n = data.shape
    out = np.empty((n_e, n_c, 1 + n_f, n), np.complex64)
    np.multiply(data[:, :, None, :], model.conj_template_factors[:, None, : 1 + n_f, :], out=out)
    return out.reshape(n_e, n_c * (1 + n_f), n)


def _correlate(correlands: np.ndarray, conj_ramps: np.ndarray) -> np.ndarray:
    """(E, rows, D) complex128: ``correlands`` (E, rows, N) summed against the devices' conjugate phase
    ramps ``conj(R_d)`` (Ek, D, N), one matrix product (Ek = 1: one ramp serves every echo)."""
    n_e, _, n = correlands.shape
    if conj_ramps.shape[0] == 1:
        dc = (correlands.reshape(-1, n) @ conj_ramps[0].T).reshape(n_e, -1, conj_ramps.shape[1])
    else:
        dc = correlands @ conj_ramps.transpose(0, 2, 1)
    return dc.astype(np.complex128)


def _weight_products(model: LikelihoodModel, ramps: np.ndarray, conj_ramps: np.ndarray, n_f: int) -> np.ndarray:
    """(E, 1 + n_f, D, D) complex128 ``sum_n W[e, f, n] conj(R_dn) R_d'n``, ``W = |T|^2 [1, factors]``: the
    Gram matrix of the devices' models (``f = 0``) and the model's part of the residual's correlations; the
    diagonal is the pattern's constant ``energy`` and ``moments``, the pairs one matrix product."""
    n_e, n = model.template.shape
    n_d = ramps.shape[1]
    i, j, idx = _pair_index(n_d)
    h = np.empty((n_e, 1 + n_f, n_d, n_d), np.complex128)
    diag = np.concatenate([model.energy[:, None], model.moments[:, :n_f]], axis=1)  # (E, 1 + n_f)
    h[:, :, idx, idx] = diag[:, :, None]
    if n_d > 1:
        pairs = conj_ramps[:, i] * ramps[:, j]  # (Ek, n_pairs, N): conj(R_i) R_j
        w = model.weights[:, : 1 + n_f]  # (E, 1 + n_f, N) complex64
        if ramps.shape[0] == 1:
            hp = (w.reshape(-1, n) @ pairs[0].T).reshape(n_e, 1 + n_f, -1)
        else:
            hp = w @ pairs.transpose(0, 2, 1)
        hp = hp.astype(np.complex128)
        h[:, :, i, j] = hp
        h[:, :, j, i] = np.conj(hp)
    return h


def _evaluate(
    model: LikelihoodModel,
    dc: np.ndarray,
    h: np.ndarray,
    scale: np.ndarray,
    sigma: np.ndarray,
    newton: bool,
):
    """Joint amplitudes, the joint concentrated log likelihood, each device's gradient and Hessian from the
    data's correlations with the devices' ramps ``dc`` (E, C x (1 + n_f), D) (:func:`_correlate` of
    :func:`_data_correlands`) and the template weights' ``h`` (:func:`_weight_products`) at their positions
    (``newton`` False: the Hessian is minus the Fisher information, Gauss-Newton / Fisher scoring, which
    needs two correlations of the residual instead of five).

    Every sum over the samples is in those two: the residual ``s - sum_d a_d b_d`` itself is never formed.
    With the devices' off-resonance in their ramps, the derivative weights in ``k`` are unchanged by it.
    """
    n_f = h.shape[1] - 1
    n_e, n_d = dc.shape[0], dc.shape[2]
    n_c = dc.shape[1] // (1 + n_f)
    dc = dc.reshape(n_e, n_c, 1 + n_f, n_d)
    gram = h[:, 0]  # (E, D, D): [d, d'] = b_d^H b_d'
    rhs = dc[:, :, 0]  # (E, C, D): b_d^H s_c
    # the normal equations per echo, every coil a right-hand side
    amps = np.linalg.solve(gram, rhs.transpose(0, 2, 1)).transpose(0, 2, 1)  # (E, C, D)
    # Correlations of the residual with f * conj(b_d): the data's less the modelled devices'.
    model_part = (h[:, None, 1:] @ amps[:, :, None, :, None])[..., 0]  # (E, C, n_f, D)
    corr = (dc[:, :, 1:] - model_part).transpose(0, 1, 3, 2)  # (E, C, D, n_f)
    w_e = model.energy[:, None, None]
    z = amps * w_e  # m_d^H y_d = a_d W
    mom = model.moments[:, None, None, :]  # (E, 1, 1, 5)
    dz = 1j * (corr[..., :2] + amps[..., None] * mom[..., :2])  # (E, C, D, 2)
    sc = scale[:, :, None]  # (E, C, 1)
    # The joint concentrated log likelihood sum_ec s^H P s / sigma_c^2 (P the projection on all devices'
    # models): its gradient in r_d is each device's own (envelope theorem), the Hessian's diagonal blocks
    # are the per-device ones used for the steps.
    total = float(np.sum(sc * w_e * (rhs.real * amps.real + rhs.imag * amps.imag)))
    grad = 2 * np.einsum("ecd,ecd,ecda->da", sc, np.conj(z), dz).real
    if not newton:
        return amps, total, grad, -_fisher(model, amps, sigma)
    d2 = -(corr[..., 2:] + amps[..., None] * mom[..., 2:])  # xx, xy, yy
    d2z = np.stack([np.stack([d2[..., 0], d2[..., 1]], -1), np.stack([d2[..., 1], d2[..., 2]], -1)], -2)
    hess = (
        2
        * (
            np.einsum("ecd,ecda,ecdb->dab", sc, np.conj(dz), dz) + np.einsum("ecd,ecd,ecdab->dab", sc, np.conj(z), d2z)
        ).real
    )
    return amps, total, grad, hess


def refine_ml(
    data: np.ndarray,
    model: LikelihoodModel,
    start_px: np.ndarray,
    sigma: float | np.ndarray = 1.0,
    *,
    reference: np.ndarray | None = None,
    n_iter: int = 3,
    max_step_px: float = 0.5,
    newton: bool = False,
    echo_times_s: np.ndarray | None = None,
    readout_off_resonance: bool = False,
) -> MlFit:
    """Joint ML positions of ``D`` devices near ``start_px``: Newton steps with the amplitudes solved (module doc).

    Parameters
    ----------
    data : (E, C, N) complex64
        The frame's samples of the model's echoes, in the model's order (zeros where left out is fine).
    model : LikelihoodModel
        Template and k of the same samples.
    start_px : (D, 2)
        Starting positions (read, phase) pixels from the FOV centre (the PC peaks).
    sigma : float or (C,)
        Complex noise std per sample of ``data``, per coil (weights the coils; the Fisher is in its units).
    reference : (E, C, N) or (C, N) complex, optional
        The background's shape in the data, per coil (the undephased echo 1, moved as ``data`` was; one for
        every echo, or one per echo): the data's background is taken to be a complex multiple of it per echo
        and coil, fitted by least squares on the model's samples jointly with the devices' amplitudes at
        ``start_px`` (the devices' own low-k signal then does not leak into it), and removed before the
        steps (:attr:`MlFit.background_scale`; module docstring). The fit shares the first evaluation's
        products with the devices' ramps.
    n_iter : int
        Newton steps (each device's own 2 x 2 block of the Hessian). Steps that lower the joint likelihood
        are halved at the next evaluation, which then counts as one of the ``n_iter``.
    max_step_px : float
        Longest step.
    newton : bool
        Steps with the exact Hessian; False (default): Gauss-Newton, minus the Fisher information (measured:
        as accurate from a PC peak, and cheaper).
    echo_times_s : (E,) float, optional
        The echoes' TE: each device's off-resonance is estimated from its amplitudes' phase across the echoes
        (:func:`~smarttrack.pipelines.off_resonance.off_resonance_hz`), :attr:`MlFit.off_resonance_hz`.
    readout_off_resonance : bool
        With ``echo_times_s`` and the model's ``readout_time_s``: the estimate after each evaluation is
        modelled within the readout at the next (each device's ramp carries it).

    Returns
    -------
    MlFit
    """
    s = np.asarray(data, dtype=np.complex64)
    n_e, n_c, _ = s.shape
    if model.template.shape != (n_e, s.shape[2]):
        raise ValueError(f"data {s.shape} and template {model.template.shape} do not describe the same samples")
    s = np.ascontiguousarray(s)
    sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (n_c,))
    if not np.all(sig > 0):
        raise ValueError(f"sigma must be positive, got {sig}")
    scale = 1.0 / (np.maximum(model.energy, 1e-300)[:, None] * sig[None, :] ** 2)  # (E, C)
    pos = np.array(start_px, dtype=np.float64).reshape(-1, 2)
    n_d = pos.shape[0]
    if n_d == 0:
        return MlFit(pos, np.zeros((n_e, n_c, 0), complex), np.zeros((0, 2, 2)), np.zeros(0))
    best_pos = pos.copy()
    best_f = -np.inf
    best_amps = np.zeros((n_e, n_c, n_d), complex)
    step = np.zeros_like(pos)
    n_f = 5 if newton else 2
    if reference is not None:
        r = np.asarray(reference, dtype=np.complex64)
        if r.shape not in (s.shape, s.shape[1:]):
            raise ValueError(f"reference {r.shape} and data {s.shape} do not describe the same coils and samples")
        reference = np.broadcast_to(r, s.shape)
    beta = None
    correlands = None  # the data's, once the reference is out
    te = None if echo_times_s is None else np.asarray(echo_times_s, dtype=np.float64).reshape(n_e)
    in_readout = readout_off_resonance and te is not None
    if in_readout and model.readout_time_s is None:
        raise ValueError("readout_off_resonance needs a model built with readout_time_s")
    freq = None  # in the readout: the devices' off-resonance (Hz) from the first evaluation on
    for it in range(n_iter + 1):
        ramps = _ramps(model, pos, freq)  # (Ek, D, N), Ek = 1 (shared k) or E
        conj_r = np.conj(ramps)
        h = _weight_products(model, ramps, conj_r, n_f)
        if correlands is None:
            if reference is not None:
                # At the start, with the first evaluation's ramps and Gram matrix.
                conj_t = model.conj_template_factors[:, None, 0]  # (E, 1, N) conj(T)
                bsu = _correlate(np.concatenate([s * conj_t, reference * conj_t], axis=1), conj_r)
                beta = _background_scale(model, s, reference, bsu[:, :n_c], bsu[:, n_c:], h[:, 0])
                s = (s - beta[:, :, None] * reference).astype(np.complex64)
            correlands = _data_correlands(model, s, n_f)
        amps, f, grad, hess = _evaluate(model, _correlate(correlands, conj_r), h, scale, sig, newton)
        if f < best_f:
            # The last steps lowered the likelihood: go back halfway (and never return worse than the best).
            step = step / 2
            pos = best_pos + step
            continue
        best_pos, best_f, best_amps = pos, f, amps
        if in_readout and te is not None:
            freq = off_resonance_hz(amps, te)
        if it == n_iter:
            break
        tr = hess[:, 0, 0] + hess[:, 1, 1]
        det = hess[:, 0, 0] * hess[:, 1, 1] - hess[:, 0, 1] * hess[:, 1, 0]
        concave = (tr < 0) & (det > 0)
        safe_det = np.where(concave, det, 1.0)
        # Newton -H^-1 g in closed form (2 x 2); not concave (far from a peak): ascent scaled by the curvature.
        gx, gy = grad[:, 0], grad[:, 1]
        newton_step = (
            -np.stack([hess[:, 1, 1] * gx - hess[:, 0, 1] * gy, -hess[:, 1, 0] * gx + hess[:, 0, 0] * gy], -1)
            / safe_det[:, None]
        )
        curv = np.maximum(np.sqrt(np.sum(hess**2, axis=(1, 2))), 1e-30)
        new_step = np.where(concave[:, None], newton_step, grad / curv[:, None])
        norm = np.linalg.norm(new_step, axis=1)
        step = new_step * np.minimum(1.0, max_step_px / np.maximum(norm, 1e-30))[:, None]
        pos = best_pos + step
    fisher = _fisher(model, best_amps, sig)
    log_lr = np.einsum("ecd,e->d", np.abs(best_amps) ** 2 / sig[None, :, None] ** 2, model.energy)
    return MlFit(best_pos, best_amps, fisher, log_lr, None if te is None else off_resonance_hz(best_amps, te), beta)


def _background_scale(
    model: LikelihoodModel, data: np.ndarray, reference: np.ndarray, bs: np.ndarray, bu: np.ndarray, gram: np.ndarray
) -> np.ndarray:
    """(E, C) complex128 least-squares multiples of ``reference`` (E, C, N) in ``data`` (E, C, N) on the
    model's samples, jointly with the devices' amplitudes: the Schur complement of the devices' block, from
    their correlations with the data ``bs`` and with the reference ``bu`` (E, C, D) and their Gram matrix
    (E, D, D). A coil with no reference signal gets none."""
    used = model.used[:, None, :]  # (E, 1, N)
    u = np.where(used, reference, 0)
    cross = np.einsum("ecn,ecn->ec", np.conj(u), data).astype(np.complex128)
    power = np.einsum("ecn,ecn->ec", np.conj(u), u).real.astype(np.float64)
    # G^-1 [b^H s, b^H u] for every coil at once
    solved = np.linalg.solve(gram, np.concatenate([bs, bu], axis=1).transpose(0, 2, 1))  # (E, D, 2C)
    n_c = bs.shape[1]
    cross -= np.einsum("ecd,edc->ec", np.conj(bu), solved[:, :, :n_c])
    power -= np.einsum("ecd,edc->ec", np.conj(bu), solved[:, :, n_c:]).real
    return np.where(power > 0, cross / np.where(power > 0, power, 1.0), 0.0)


def subtract_reference_background(data: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The echoes' background as complex multiples of a reference echo's data, fitted by least squares of
    each echo and coil on the reference over all samples, and removed.

    The white-marker dephasing gradient of echoes 2-4 scales the slab's whole signal by one complex factor
    per echo (the through-slice integral at that echo's dephasing, with its T2* decay and off-resonance
    phase; per coil, as the coils see the slab differently), so the background left in an echo is, to a few
    per cent of its power, ``beta_ec`` times the undephased echo 1's, sample by sample on the same k
    (pipelines/README.md, "The ML refinement's noise-free floor"). Echo 1 is nearly all background, so
    ``beta_ec`` times its data is subtracted; the devices' echo-1 signal and noise come along scaled by
    ``|beta|`` (a few per cent). The stage fits the multiples jointly with the devices' amplitudes instead
    (:func:`refine_ml`'s ``reference``), so that the devices' own low-k signal does not leak into them; this
    plain fit is the variant it was measured against.

    Parameters
    ----------
    data : (E, C, N) complex
        The echoes to clean, on the same samples as ``reference``.
    reference : (C, N) complex
        The reference echo's data per coil (the undephased echo 1).

    Returns
    -------
    cleaned : (E, C, N) complex64
    beta : (E, C) complex128
    """
    s = np.asarray(data)
    ref = np.asarray(reference)
    if s.ndim != 3 or ref.shape != s.shape[1:]:
        raise ValueError(f"data {s.shape} and reference {ref.shape} do not describe the same coils and samples")
    r = ref.astype(np.complex128)
    power = np.broadcast_to(np.sum(np.abs(r) ** 2, axis=1), s.shape[:2])  # (E, C)
    cross = np.einsum("cn,ecn->ec", np.conj(r), s)
    beta = np.where(power > 0, cross / np.where(power > 0, power, 1.0), 0.0)  # a coil with no signal: none
    out = (s - beta[:, :, None] * ref[None]).astype(np.complex64)
    return out, beta


@register_stage("noise_estimation")
class NoiseEstimation(Stage):
    """Thermal noise sigma per coil from each frame's oversampled readout margin (:mod:`~smarttrack.pipelines.noise`),
    averaged over frames: ``outputs["noise_sigma"]`` (n_coils,) float64, complex std per raw sample."""

    consumes: ClassVar[tuple[str, ...]] = ()
    produces: ClassVar[tuple[str, ...]] = ("noise_sigma",)

    @dataclass(frozen=True)
    class Params:
        memory: float = param(0.9, "weight of the past frames in the running mean of sigma^2, in [0, 1)")
        echo: int = param(
            -1, "the echo whose readouts are used (-1: the last; the noise is every echo's, one costs a quarter)"
        )

        def __post_init__(self) -> None:
            check(0 <= self.memory < 1, "memory", f"must be in [0, 1), got {self.memory}")

    def configure(self, ctx: ChainContext) -> None:
        if ctx.header.oversampling < 2:
            raise ValueError(
                f"stage {self.name!r}: needs readout oversampling >= 2, the header has {ctx.header.oversampling}"
            )
        n_e = ctx.header.n_echoes
        if not -n_e <= self.params.echo < n_e:
            raise ValueError(f"stage {self.name!r}: echo {self.params.echo} but the header has {n_e} echoes")
        self._echo = self.params.echo % n_e
        self._oversampling = ctx.header.oversampling
        self._var: np.ndarray | None = None
        # Margin powers (n_coils, B) of each line of the echo as it arrived, by frame: the frame's end then
        # only takes their medians (the same numbers as from the whole frame, margin_power).
        self._lines: dict[tuple[int, int], list[np.ndarray]] = {}
        self.frames_unknown = 0  # counter: frames whose sigma is not known for every coil

    def on_line(self, state: LineState, ctx: ChainContext) -> None:
        if state.echo != self._echo:
            return
        lines = self._lines.setdefault(state.key, [])
        lines.append(margin_power(state.line.data, self._oversampling))  # the raw line, as Frame.kspace holds it
        while len(self._lines) > _FRAMES_KEPT:  # frames that never completed
            self._lines.pop(next(iter(self._lines)))

    def _sigma(self, frame: Frame) -> np.ndarray:
        """(n_coils,) from the frame's lines' margin powers when every received line of the echo was seen
        as it arrived, else from the frame's readouts (the whole-frame path, the reference)."""
        e = slice(self._echo, self._echo + 1)
        seen = self._lines.pop((frame.plane, frame.frame), None)
        if seen is not None and len(seen) == int(np.count_nonzero(frame.received[e])):
            return sigma_from_power(np.stack(seen))
        return estimate_noise_sigma(frame.kspace[e], self._oversampling, frame.received[e])

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        var = self._sigma(frame) ** 2
        if self._var is None:
            self._var = var
        else:
            # A coil with no line in this frame (NaN) keeps its mean; one seen for the first time starts it.
            m = self.params.memory
            mixed = m * self._var + (1 - m) * var
            self._var = np.where(np.isnan(var), self._var, np.where(np.isnan(self._var), var, mixed))
        frame.outputs["noise_sigma"] = np.sqrt(self._var)
        if np.isnan(self._var).any():
            # No received line of a coil yet: the refinement weighs coils alike and gives no covariance.
            self.frames_unknown += 1
            events = frame.outputs.setdefault("events", [])
            events.append(
                event(
                    Level.WARNING,
                    "noise_unknown",
                    f"no noise estimate yet for coils {np.flatnonzero(np.isnan(self._var)).tolist()}",
                    frame=frame.frame,
                    plane=frame.plane,
                    frames_unknown=self.frames_unknown,
                )
            )


@functools.lru_cache(maxsize=64)  # every frame asks it again; chi2.isf takes 0.2 ms
def false_alarm_log_lr(p: float, n_echoes: int, n_coils: int) -> float:
    """The log likelihood ratio (:attr:`MlFit.log_lr`) that noise alone exceeds with probability ``p``.

    Where there is no device, twice the log likelihood ratio of a fitted one (its ``E x C`` complex
    amplitudes free) is chi-square with ``2 E C`` degrees of freedom: the threshold is half its ``1 - p``
    quantile. It holds at a given position; the fit's search over position raises the false alarms (2.6 p at
    p = 0.1 in ``tests/test_pipelines_ml_refinement.py``).

    Parameters
    ----------
    p : float
        False-alarm probability per candidate, in (0, 1).
    n_echoes, n_coils : int
        Echoes and coils in the likelihood.
    """
    if not 0 < p < 1:
        raise ValueError(f"p must be in (0, 1), got {p}")
    return 0.5 * float(chi2.isf(p, 2 * n_echoes * n_coils))


@register_stage("ml_refinement")
class MlRefinement(Stage):
    """Joint maximum-likelihood positions of the strongest candidates on the working k-space (module docstring).

    Replaces the first ``n_devices + n_extra`` candidates' positions; a fit that moves farther than
    ``max_shift_px`` from its peak keeps the peak (a weak or false candidate). With ``noise_sigma`` in the
    frame (stage ``noise_estimation`` earlier), ``candidates_cov_mm2`` holds each refined candidate's
    inverse Fisher information (NaN for the others), the tracker's measurement covariance.
    """

    consumes: ClassVar[tuple[str, ...]] = (
        "kspace",
        "pattern",
        "pc_template",
        "candidates",
    )
    # Without them: no motion shift; sigma 1, which leaves the positions as they are but not the covariances.
    consumes_optional: ClassVar[tuple[str, ...]] = ("motion_compensation_mm_s", "noise_sigma")
    produces: ClassVar[tuple[str, ...]] = (
        "candidates",
        "candidates_mm",
        "candidates_cov_mm2",
        "ml_log_lr",
        "ml_background_scale",
        "ml_off_resonance_hz",
        "ml_field_gradient_hz_per_mm",
        "candidates_vetted",
    )

    @dataclass(frozen=True)
    class Params:
        echoes: tuple[int, ...] = param((1, 2, 3), "0-based echoes in the likelihood; empty: all")
        background_k_min: tuple[float, ...] = param(
            (0.04,), "samples with |k| below this (cycles/pixel) are left out: one value, or one per echo used"
        )
        n_iter: int = param(2, "Newton steps (measured: 2 reach the bound as 3 and 5 do)")
        step: str = param("gauss_newton", "'gauss_newton' (the Fisher as the Hessian) or 'newton' (exact Hessian)")
        n_extra: int = param(0, "candidates beyond n_devices that the model holds")
        max_step_px: float = param(0.5, "longest Newton step (pixels)")
        max_shift_px: float = param(1.0, "a fit farther than this from its peak keeps the peak (pixels)")
        cov_floor_mm: float = param(0.0, "added to the covariance's diagonal as a std (mm): model mismatch")
        background_echo: int = param(
            0,
            "0-based echo whose data, scaled per echo and coil (least squares, jointly with the devices at their "
            "peaks), is subtracted from the echoes used as their background: the undephased echo 1 "
            "(refine_ml's reference); -1: none",
        )
        off_resonance: str = param(
            "field",
            "the background field the template leaves out (off_resonance.py): 'field' estimates each device's "
            "frequency from its amplitudes' phase across the echoes, fits the in-plane gradient across the devices "
            "over the frames and moves the template in k by it; 'field+readout' also models each device's frequency "
            "within the readout; 'none'",
        )
        field_memory: float = param(0.98, "off_resonance 'field': weight of the earlier frames in the gradient fit")
        false_alarm_p: float = param(
            0.0,
            "detection from the noise: a refined candidate whose likelihood ratio noise alone exceeds with this "
            "probability is dropped, with the candidates beyond the refined ones that are no stronger in the PC "
            "(needs noise_sigma; 0: off)",
        )

        def __post_init__(self) -> None:
            check(all(e >= 0 for e in self.echoes), "echoes", f"must be >= 0, got {self.echoes}")
            check(len(set(self.echoes)) == len(self.echoes), "echoes", f"repeats an echo: {self.echoes}")
            check(len(self.background_k_min) >= 1, "background_k_min", "needs at least one value")
            check(
                all(0 <= v < 0.5 for v in self.background_k_min),
                "background_k_min",
                f"must be in [0, 0.5), got {self.background_k_min}",
            )
            check(1 <= self.n_iter <= 20, "n_iter", f"must be in [1, 20], got {self.n_iter}")
            steps = ("gauss_newton", "newton")
            check(self.step in steps, "step", f"must be 'gauss_newton' or 'newton', got {self.step!r}")
            check(0 <= self.n_extra <= 20, "n_extra", f"must be in [0, 20], got {self.n_extra}")
            check(self.max_step_px > 0, "max_step_px", f"must be positive, got {self.max_step_px}")
            check(self.max_shift_px > 0, "max_shift_px", f"must be positive, got {self.max_shift_px}")
            check(self.cov_floor_mm >= 0, "cov_floor_mm", f"must be >= 0, got {self.cov_floor_mm}")
            check(self.background_echo >= -1, "background_echo", f"must be >= -1, got {self.background_echo}")
            check(
                self.background_echo not in self.echoes,
                "background_echo",
                f"is one of the echoes used ({self.background_echo} in {self.echoes}): set it to -1 to use that echo",
            )
            check(0 <= self.false_alarm_p < 1, "false_alarm_p", f"must be in [0, 1), got {self.false_alarm_p}")
            modes = ("none", "field", "field+readout")
            check(self.off_resonance in modes, "off_resonance", f"must be one of {modes}, got {self.off_resonance!r}")
            check(0 <= self.field_memory < 1, "field_memory", f"must be in [0, 1), got {self.field_memory}")

    def configure(self, ctx: ChainContext) -> None:
        for need in ("phase_correlation", "peak_refinement"):
            if need not in ctx.configured:
                raise ValueError(f"stage {self.name!r}: needs {need} earlier in the chain")
        n_e = ctx.header.n_echoes
        p = self.params
        if p.background_echo >= n_e:
            raise ValueError(
                f"stage {self.name!r}: background_echo {p.background_echo} but the header has {n_e} echoes"
            )
        # Empty echoes: all but the background's.
        self._echoes = list(p.echoes) if p.echoes else [e for e in range(n_e) if e != p.background_echo]
        bad = [e for e in self._echoes if e >= n_e]
        if bad:
            raise ValueError(f"stage {self.name!r}: echoes {bad} but the header has {n_e} echoes")
        if len(p.background_k_min) not in (1, len(self._echoes)):
            raise ValueError(
                f"stage {self.name!r}: background_k_min has {len(p.background_k_min)} values for "
                f"{len(self._echoes)} echoes (give one, or one per echo)"
            )
        self._k_min = np.broadcast_to(np.asarray(p.background_k_min, dtype=np.float64), (len(self._echoes),))
        self._n_model = ctx.n_devices + p.n_extra
        # Raw-sample noise becomes sigma / sqrt(decimation) per working sample: the crop keeps 1/decimation
        # of the readout's unitary spectrum.
        self._noise_scale = 1.0 / np.sqrt(ctx.decimation)
        header = ctx.header
        self._te_s = np.array([header.te_ms[e] for e in self._echoes]) * 1e-3
        # A working sample spans `decimation` raw dwells; a reversed echo's forward-order samples run back in time.
        step_s = ctx.decimation * header.sample_time_us * 1e-6
        self._sample_step_s = np.array([-step_s if header.is_echo_reversed(e) else step_s for e in self._echoes])
        self._with_freq = p.off_resonance != "none"
        if self._with_freq and len(self._echoes) < 2:
            raise ValueError(f"stage {self.name!r}: off_resonance needs at least two echoes, got {self._echoes}")
        self._fields: dict[int, FieldGradient] = {}  # per plane
        self._gradients: dict[int, np.ndarray] = {}  # per plane, each field's gradient once it has one
        if self._with_freq:
            if ctx.templates is None:
                raise ValueError(f"stage {self.name!r}: off_resonance 'field' needs the template provider")
            self._templates = ctx.templates
            self._transform = ctx.transform_samples
            self._decimation = ctx.decimation
        self.failures = 0  # counter: candidates whose fit wandered and kept their PC peak

    def field_gradient_hz_per_px(self, plane: int) -> np.ndarray | None:
        """(2,) the in-plane background gradient (read, phase) Hz/pixel learnt on ``plane`` (None: not yet)."""
        return self._gradients.get(plane)

    def _model(self, frame: Frame, pattern: Pattern) -> LikelihoodModel:
        """The likelihood model of this frame: once per pattern and plane (a frame with missing lines: its own,
        its zeros left out), with the template moved by the learnt field when there is one."""
        received = frame.received[self._echoes]
        full = bool(received.all())

        def template() -> np.ndarray:  # (E, P, n): taken only when a model is built (a fancy-index copy)
            return frame.outputs["pc_template"][self._echoes]

        g_px = self._model_gradient_px(frame)
        if g_px is None:
            if full:
                return pattern.memo(
                    ("ml_refinement", frame.plane, self._with_freq), lambda: self._build(pattern, template())
                )
            return self._build(pattern, template(), received)
        held = pattern.memo(("ml_refinement_field", frame.plane), dict)  # the last model built, and its g
        moved = np.linalg.norm(held["g_px"] - g_px) if "g_px" in held else np.inf
        if full and moved <= _FIELD_TOLERANCE * np.linalg.norm(g_px):
            return held["model"]
        moved_template = self._field_template(frame, pattern, template(), g_px)
        model = self._build(pattern, moved_template, None if full else received)
        if full:
            held["g_px"], held["model"] = g_px, model
        return model

    def _build(self, pattern: Pattern, template: np.ndarray, received: np.ndarray | None = None) -> LikelihoodModel:
        """:func:`likelihood_model` of ``template`` (E, P, n) at the pattern's k, the low k and the lines not
        ``received`` (E, P) left out."""
        k = np.stack([pattern.group_of(e).k for e in self._echoes])  # (E, P, n, 2)
        keep = np.linalg.norm(k, axis=-1) >= self._k_min[:, None, None]
        if received is not None:
            keep &= received[:, :, None]
        return likelihood_model(template, k, keep, self._readout_time_s(pattern, k.shape[2]))

    def _model_gradient_px(self, frame: Frame) -> np.ndarray | None:
        """(2,) Hz/pixel the model moves the template by: the learnt field less the template's own (None: none
        learnt, or too small to matter)."""
        learnt = self.field_gradient_hz_per_px(frame.plane)
        if learnt is None:
            return None
        g_px = learnt - self._template_gradient_px(frame)
        return g_px if np.linalg.norm(g_px) >= _FIELD_MIN_HZ_PER_PX else None

    def _template_gradient_px(self, frame: Frame) -> np.ndarray:
        """(2,) the in-plane gradient (read, phase) Hz/pixel the template was simulated in (``[template]
        b0_gradient_hz_per_mm``, a site's B0 map): the learnt field less it is what the model adds."""
        tables = getattr(self._templates, "tables", None)
        gradient = tables[frame.plane].settings.get("b0_gradient_hz_per_mm") if tables else None
        if not gradient:
            return np.zeros(2)
        return np.asarray(
            plane_gradient(frame.geometry, self._templates.header.pixel_mm, gradient)[0], dtype=np.float64
        )

    def _field_template(self, frame: Frame, pattern: Pattern, template: np.ndarray, g_px: np.ndarray) -> np.ndarray:
        """``template`` (E, P, n) at ``k + g t`` to first order (module :mod:`.off_resonance`), ``g_px`` (2,)
        Hz/pixel; the template's k-derivative is taken once per pattern and plane."""

        def derivative() -> np.ndarray:
            plane, templates = frame.plane, self._templates
            angles, centers_raw = pattern.angles_rad, pattern.centers * self._decimation
            own = getattr(templates, "spoke_derivatives", None)  # the forward model's provider has its own
            if own is not None:
                d_spoke = own(plane, angles, centers_raw, self._echoes)
            else:
                d_spoke = spoke_derivatives_by_differences(
                    lambda a, c: templates.spokes(plane, a, c), angles, centers_raw
                )[:, self._echoes]
            d = template_k_gradient(d_spoke, angles, centers_raw[self._echoes], self._templates.header.n_samples)
            return self._transform(d)  # (2, E, P, n)

        d_t = pattern.memo(("ml_refinement_dk", frame.plane), derivative)
        tau = self._readout_time_s(pattern, template.shape[-1])
        assert tau is not None  # 'field' models the devices' frequencies too
        t_abs = self._te_s[:, None, None] + tau
        return template + t_abs * (g_px[0] * d_t[0] + g_px[1] * d_t[1])

    def _readout_time_s(self, pattern: Pattern, n_samples: int) -> np.ndarray | None:
        """(E, P, n) float64 each working sample's time from its echo's k = 0, once per pattern (None:
        off-resonance off)."""
        if not self._with_freq:
            return None

        def build() -> np.ndarray:
            centers = np.stack([pattern.group_of(e).centers for e in self._echoes])  # (E, P)
            offset = np.arange(n_samples, dtype=np.float64)[None, None, :] - centers[:, :, None]
            return offset * self._sample_step_s[:, None, None]

        return pattern.memo(("ml_refinement_readout_time", tuple(self._echoes), n_samples), build)

    def _k_tau(self, pattern: Pattern) -> np.ndarray:
        """(E, N, 2) float32 ``2 pi k tau`` of the echoes' samples, profile-major as the frame's k-space (rad
        per pixel/s): the motion shift's phase per unit velocity, once per pattern."""

        def build() -> np.ndarray:
            k = np.stack([pattern.group_of(e).k for e in self._echoes])  # (E, P, n, 2)
            kt = _TWO_PI * k * pattern.tau_s[None, :, None, None]
            return kt.reshape(k.shape[0], -1, 2).astype(np.float32)

        return pattern.memo(("ml_refinement_k_tau", tuple(self._echoes)), build)

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        cands: Candidates = frame.outputs["candidates"]
        n = min(self._n_model, len(cands))
        nx, ny = ctx.header.matrix
        cov = np.full((len(cands), 2, 2), np.nan)
        frame.outputs["candidates_cov_mm2"] = cov
        if n == 0:
            frame.outputs["ml_log_lr"] = np.zeros(0)
            if self.params.false_alarm_p > 0:
                frame.outputs["candidates_vetted"] = True  # none to pass the test
            return
        pattern: Pattern = frame.outputs["pattern"]
        model = self._model(frame, pattern)
        kspace = frame.outputs["kspace"]
        k = kspace[self._echoes]  # a copy (fancy index), changed in place below
        data = k.reshape(k.shape[0], k.shape[1], -1)  # (E, C, N) profile-major, as the model's samples
        start = np.stack([cands.cols[:n] - nx // 2, cands.rows[:n] - ny // 2], axis=-1)
        ref = None
        if self.params.background_echo >= 0:
            ref = kspace[self.params.background_echo].reshape(k.shape[1], -1)  # (C, N)
        velocity = frame.outputs.get("motion_compensation_mm_s")
        if velocity is not None:
            # The same shift to mid-frame as the PC's: the tracker's motion coupling then applies alike.
            geometry = frame.geometry
            v_px = np.array([geometry.read_dir, geometry.phase_dir]) @ velocity / np.array(ctx.header.pixel_mm)
            phase = self._k_tau(pattern) @ v_px.astype(np.float32)  # (E, N) rad
            shift = np.empty(phase.shape, np.complex64)
            shift.real = np.cos(phase)  # float32 cos and sin: several times cheaper than a complex exp
            shift.imag = np.sin(phase)
            data *= shift[:, None, :]
            if ref is not None:
                ref = ref[None] * shift[:, None, :]  # the background moves as the data do: (E, C, N)
        sigma_raw = frame.outputs.get("noise_sigma")
        have_sigma = sigma_raw is not None and np.all(np.isfinite(sigma_raw)) and np.all(np.asarray(sigma_raw) > 0)
        sigma = np.asarray(sigma_raw) * self._noise_scale if have_sigma else 1.0
        fit = refine_ml(
            data,
            model,
            start,
            sigma,
            reference=ref,
            n_iter=self.params.n_iter,
            max_step_px=self.params.max_step_px,
            newton=self.params.step == "newton",
            echo_times_s=self._te_s if self._with_freq else None,
            readout_off_resonance=self.params.off_resonance == "field+readout",
        )
        if fit.background_scale is not None:
            frame.outputs["ml_background_scale"] = fit.background_scale
        pos = fit.positions_px
        keep = np.all(np.isfinite(pos), axis=1) & (np.linalg.norm(pos - start, axis=1) <= self.params.max_shift_px)
        if not keep.all():
            self.failures += int(np.count_nonzero(~keep))
            events = frame.outputs.setdefault("events", [])
            events.append(
                event(
                    Level.INFO,
                    "ml_refinement_kept_peak",
                    f"{int(np.count_nonzero(~keep))} of {n} candidates moved more than "
                    f"{self.params.max_shift_px} px in the ML fit and keep their PC peak",
                    frame=frame.frame,
                    plane=frame.plane,
                    count=int(np.count_nonzero(~keep)),
                )
            )
        pos = np.where(keep[:, None], pos, start)  # counter: self.failures
        if fit.off_resonance_hz is not None:
            frame.outputs["ml_off_resonance_hz"] = np.where(keep, fit.off_resonance_hz, np.nan)
            field = self._fields.setdefault(frame.plane, FieldGradient(self.params.field_memory))
            field.add(pos[keep], fit.off_resonance_hz[keep], fit.log_lr[keep])  # weights: each one's precision
            g_px = field.gradient_hz_per_px()
            if g_px is not None:
                self._gradients[frame.plane] = g_px
                frame.outputs["ml_field_gradient_hz_per_mm"] = g_px / np.asarray(ctx.header.pixel_mm)
        cols, rows = cands.cols.copy(), cands.rows.copy()
        cols[:n] = pos[:, 0] + nx // 2
        rows[:n] = pos[:, 1] + ny // 2
        refined = Candidates(rows, cols, cands.values)
        frame.outputs["candidates"] = refined
        frame.outputs["candidates_mm"] = pixels_to_plane_mm(ctx.header, rows, cols)
        frame.outputs["ml_log_lr"] = fit.log_lr
        if have_sigma:
            px = np.asarray(ctx.header.pixel_mm, dtype=np.float64)
            fisher_mm = fit.fisher_px / (px[:, None] * px[None, :])
            det = fisher_mm[:, 0, 0] * fisher_mm[:, 1, 1] - fisher_mm[:, 0, 1] ** 2
            good = keep & (det > 0)
            inv = (
                np.stack(
                    [
                        np.stack([fisher_mm[:, 1, 1], -fisher_mm[:, 0, 1]], -1),
                        np.stack([-fisher_mm[:, 1, 0], fisher_mm[:, 0, 0]], -1),
                    ],
                    -2,
                )
                / np.where(good, det, 1.0)[:, None, None]
            )
            inv += np.eye(2) * self.params.cov_floor_mm**2
            cov[:n][good] = inv[good]
            if self.params.false_alarm_p > 0:
                self._drop_noise(frame, fit.log_lr, k.shape[0], k.shape[1])
                frame.outputs["candidates_vetted"] = True

    def _drop_noise(self, frame: Frame, log_lr: np.ndarray, n_echoes: int, n_coils: int) -> None:
        """Leave out the refined candidates whose likelihood ratio noise alone reaches with probability
        ``false_alarm_p`` (:func:`false_alarm_log_lr`), and the candidates beyond the refined ones whose PC
        value is no higher than such a one's: weaker than a peak the likelihood found to be noise, they are
        noise as far as the frame can tell (on a stream of noise alone they fed the tracker 64 `tracking`
        poses in 64 frames, with every refined candidate dropped). With every refined one a device, the
        candidates beyond them stay."""
        weak = log_lr < false_alarm_log_lr(self.params.false_alarm_p, n_echoes, n_coils)
        if not weak.any():
            return
        out = frame.outputs
        cands: Candidates = out["candidates"]
        keep = np.ones(len(cands), bool)
        keep[: len(weak)] = ~weak
        noise_value = float(np.max(cands.values[: len(weak)][weak]))
        keep[len(weak) :] = cands.values[len(weak) :] > noise_value
        out["candidates"] = Candidates(cands.rows[keep], cands.cols[keep], cands.values[keep])
        out["candidates_mm"] = out["candidates_mm"][keep]
        out["candidates_cov_mm2"] = out["candidates_cov_mm2"][keep]
        out["ml_log_lr"] = log_lr[~weak]
