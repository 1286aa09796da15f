"""Kalman and interacting-multiple-model (IMM) steps on stacked arrays: every device and every model at once.

The tracker keeps ``n_devices`` tracks of ``n_models`` constant-velocity filters each. One filterpy
``KalmanFilter`` per model and device costs ~20 small numpy calls per step and device in Python; these
functions do the same steps on ``(n_tracks, n_models, ...)`` stacks with one numpy call per formula, so a
frame's predict and update cost the same for one device or five. The formulas are filterpy's
(``KalmanFilter.predict`` / ``update`` with the Joseph form, ``IMMEstimator``'s mixing and combination), and
the tests run both on the same measurements (``tests/test_pipelines_kalman.py``).

Shapes: ``x (N, M, n)`` states, ``p (N, M, n, n)`` covariances, ``mu (N, M)`` mode probabilities,
``trans (M, M)`` the Markov switching matrix (``trans[i, j]`` = P(model j next | model i now)); ``N``
tracks, ``M`` models, ``n`` state elements. A single filter is the case ``M = 1`` (``trans = [[1]]``), where
the mixing is the identity and the steps are the plain Kalman filter's.
"""

from __future__ import annotations

import sys

import numpy as np

__all__ = [
    "combine",
    "inv2",
    "kf_predict",
    "kf_update",
    "log_likelihood2",
    "imm_predict",
    "imm_update",
    "mix",
]


def inv2(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of stacked 2 x 2 matrices ``(..., 2, 2)`` in closed form.

    A singular or non-finite matrix raises ``numpy.linalg.LinAlgError`` (as ``np.linalg.inv`` does), so a
    broken covariance fails loudly instead of propagating infinities.
    """
    a, b, c, d = s[..., 0, 0], s[..., 0, 1], s[..., 1, 0], s[..., 1, 1]
    det = a * d - b * c
    if not np.all(np.isfinite(det)) or np.any(det == 0):
        raise np.linalg.LinAlgError("singular innovation covariance")
    out = np.empty_like(s)
    out[..., 0, 0] = d
    out[..., 0, 1] = -b
    out[..., 1, 0] = -c
    out[..., 1, 1] = a
    return out / det[..., None, None], det


def log_likelihood2(y: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``log N(y; 0, S)`` of stacked 2-element innovations ``y (..., 2)``, ``S (..., 2, 2)``; ``-inf`` where S
    is not positive definite (the closed form of :func:`~smarttrack.pipelines.tracking.gaussian_log_likelihood`)."""
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    quad = s[..., 1, 1] * y[..., 0] ** 2 - (s[..., 0, 1] + s[..., 1, 0]) * y[..., 0] * y[..., 1]
    quad = quad + s[..., 0, 0] * y[..., 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        out = -0.5 * (quad / det + np.log((2 * np.pi) ** 2 * det))
    return np.where(det > 0, out, -np.inf)


def kf_predict(x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x = F x``, ``P = F P F^T + Q`` (filterpy ``KalmanFilter.predict``); ``f (..., n, n)`` and ``q`` broadcast."""
    x = np.einsum("...ij,...j->...i", f, x)
    p = f @ p @ np.swapaxes(f, -1, -2) + q
    return x, p


def kf_update(
    x: np.ndarray, p: np.ndarray, z: np.ndarray, h: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One measurement update of stacked filters (filterpy ``KalmanFilter.update``, Joseph form).

    Parameters
    ----------
    x, p : (..., n), (..., n, n)
        Predicted states and covariances.
    z : (..., 2)
        Measurements.
    h : (..., 2, n)
        Measurement matrices (broadcast against ``x``).
    r : (2, 2)
        Measurement noise covariance.

    Returns
    -------
    x, p, y, s : the posterior states and covariances, the innovations (..., 2) and their covariances.
    """
    ht = np.swapaxes(h, -1, -2)
    y = z - np.einsum("...ij,...j->...i", h, x)
    pht = p @ ht
    s = h @ pht + r
    si, _ = inv2(s)
    k = pht @ si
    x = x + np.einsum("...ij,...j->...i", k, y)
    i_kh = np.eye(x.shape[-1]) - k @ h
    p = i_kh @ p @ np.swapaxes(i_kh, -1, -2) + k @ r @ np.swapaxes(k, -1, -2)
    return x, p, y, s


def mix(x: np.ndarray, p: np.ndarray, mu: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The IMM's mixed initial conditions of each model (filterpy ``IMMEstimator.predict``, first half).

    ``cbar = mu trans`` are the predicted mode probabilities and ``omega[i, j] = trans[i, j] mu_i / cbar_j``
    the weight of model ``i`` in model ``j``'s starting point; returns ``x0 (N, M, n)``, ``p0 (N, M, n, n)``.
    """
    cbar = mu @ trans
    omega = trans[None] * mu[:, :, None] / cbar[:, None, :]  # (N, i, j)
    x0 = np.einsum("nij,nik->njk", omega, x)
    d = x[:, None, :, :] - x0[:, :, None, :]  # (N, j, i, n): model i's state about model j's mixed one
    spread = d[..., :, None] * d[..., None, :] + p[:, None]
    p0 = np.einsum("nij,njikl->njkl", omega, spread)
    return x0, p0


def combine(x: np.ndarray, p: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mixture's state ``(N, n)`` and covariance ``(N, n, n)`` (filterpy ``_compute_state_estimate``)."""
    xc = np.einsum("nm,nmk->nk", mu, x)
    d = x - xc[:, None, :]
    pc = np.einsum("nm,nmkl->nkl", mu, d[..., :, None] * d[..., None, :] + p)
    return xc, pc


def imm_predict(
    x: np.ndarray, p: np.ndarray, mu: np.ndarray, trans: np.ndarray, f: np.ndarray, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mix, then predict every model: ``f`` (n, n) or (N, 1, n, n), ``q`` (M, n, n) or (N, M, n, n).

    The mode probabilities stay ``mu`` until the update (the mixture after the prediction is
    :func:`combine` with ``mu``, as filterpy's ``IMMEstimator``).
    """
    x0, p0 = mix(x, p, mu, trans)
    return kf_predict(x0, p0, f, q)


def imm_update(
    x: np.ndarray, p: np.ndarray, mu: np.ndarray, trans: np.ndarray, z: np.ndarray, h: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Update every model with its track's measurement ``z (N, 2)`` through ``h`` (2, n) or (N, 2, n).

    Returns the posterior ``x``, ``p``, mode probabilities ``mu (N, M)`` and each model's likelihood
    ``(N, M)`` (``exp`` of :func:`log_likelihood2`; one that underflows counts as the smallest float, as
    filterpy's does).
    """
    if h.ndim == 3:
        h = h[:, None]
    x, p, y, s = kf_update(x, p, z[:, None, :], h, r)
    like = np.exp(log_likelihood2(y, s))
    like = np.where(like == 0.0, sys.float_info.min, like)
    post = (mu @ trans) * like
    return x, p, post / post.sum(axis=1, keepdims=True), like
