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
    "all_finite_nonzero",
    "combine",
    "inv2",
    "kf_correct",
    "kf_predict",
    "kf_update",
    "transition_operator",
    "likelihood",
    "log_likelihood2",
    "mode_posterior",
    "imm_predict",
    "imm_update",
    "mix",
]


_SIGNS = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _t(a: np.ndarray) -> np.ndarray:
    """The stacked matrices' transposes (``.mT`` of numpy >= 2)."""
    return a.swapaxes(-1, -2)


def _mv(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Stacked matrix-vector products ``a (..., i, j) @ v (..., j) -> (..., i)``."""
    return (a @ v[..., None])[..., 0]


def all_finite_nonzero(a: np.ndarray) -> bool:
    """Whether every element of ``a`` is finite and not zero (``np.isfinite(a).all() and a.all()``; counting
    costs a fraction of numpy's reductions on arrays this small)."""
    return np.count_nonzero(np.isfinite(a)) == a.size and np.count_nonzero(a) == a.size


def inv2(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of stacked 2 x 2 matrices ``(..., 2, 2)`` in closed form.

    A singular or non-finite matrix raises ``numpy.linalg.LinAlgError`` (as ``np.linalg.inv`` does), so a
    broken covariance fails loudly instead of propagating infinities.
    """
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    if not all_finite_nonzero(det):
        raise np.linalg.LinAlgError("singular innovation covariance")
    # The adjugate [[d, -b], [-c, a]]: the matrix reversed along both axes, transposed, signs flipped.
    return _t(s[..., ::-1, ::-1]) * _SIGNS / det[..., None, None], det


def log_likelihood2(y: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``log N(y; 0, S)`` of stacked 2-element innovations ``y (..., 2)``, ``S (..., 2, 2)``; ``-inf`` where S
    is not positive definite (the closed form of :func:`~smarttrack.pipelines.tracking.gaussian_log_likelihood`)."""
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    y0, y1 = y[..., 0], y[..., 1]
    quad = s[..., 1, 1] * y0**2 - (s[..., 0, 1] + s[..., 1, 0]) * y0 * y1 + s[..., 0, 0] * y1**2
    if (det > 0).all():
        return -0.5 * (quad / det + np.log((2 * np.pi) ** 2 * det))
    with np.errstate(divide="ignore", invalid="ignore"):
        out = -0.5 * (quad / det + np.log((2 * np.pi) ** 2 * det))
    return np.where(det > 0, out, -np.inf)


def kf_predict(
    x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray, ff: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``x = F x``, ``P = F P F^T + Q`` (filterpy ``KalmanFilter.predict``); ``f (..., n, n)`` and ``q`` broadcast.

    ``ff``: :func:`transition_operator` of a single ``f (n, n)``, if at hand: ``F P F^T`` of every covariance
    of the stack is then one matrix product of the flattened covariances (two stacked products of small
    matrices cost several times more in numpy's dispatch).
    """
    if ff is None:
        return _mv(f, x), f @ p @ _t(f) + q
    n = x.shape[-1]
    return x @ f.T, (p.reshape(-1, n * n) @ ff).reshape(p.shape) + q


def transition_operator(f: np.ndarray) -> np.ndarray:
    """``(n^2, n^2)`` the matrix of ``P -> F P F^T`` on row-major flattened covariances (``kron(F, F)^T``),
    for :func:`kf_predict`."""
    return np.kron(f, f).T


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
    r : (2, 2) or (..., 2, 2)
        Measurement noise covariance: one for all, or each measurement's own (broadcast against ``x``).

    Returns
    -------
    x, p, y, s : the posterior states and covariances, the innovations (..., 2) and their covariances.
    """
    y = z - _mv(h, x)
    pht = p @ _t(h)
    s = h @ pht + r
    si, _ = inv2(s)
    x, p = kf_correct(x, p, y, pht, si, h, r)
    return x, p, y, s


def kf_correct(
    x: np.ndarray, p: np.ndarray, y: np.ndarray, pht: np.ndarray, si: np.ndarray, h: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The second half of :func:`kf_update`, given the innovation ``y``, ``P H^T`` and ``S^-1`` (a caller that
    computed them for its gate does not compute them again)."""
    k = pht @ si
    x = x + _mv(k, y)
    i_kh = _eye(x.shape[-1]) - k @ h
    return x, i_kh @ p @ _t(i_kh) + k @ r @ _t(k)


def mode_posterior(mu: np.ndarray, trans: np.ndarray, like: np.ndarray) -> np.ndarray:
    """The IMM's mode probabilities ``(N, M)`` after an update with each model's likelihood ``like``."""
    if mu.shape[1] == 1:
        return mu
    post = (mu @ trans) * like
    return post / post.sum(axis=1, keepdims=True)


def likelihood(log_like: np.ndarray) -> np.ndarray:
    """``exp`` of log likelihoods; one that underflows counts as the smallest float (as filterpy's)."""
    like = np.exp(log_like)
    like[like == 0.0] = sys.float_info.min
    return like


_EYES: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    eye = _EYES.get(n)
    if eye is None:
        eye = _EYES[n] = np.eye(n)
        eye.setflags(write=False)
    return eye


def _weighted(w: np.ndarray, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Moment matching of stacked Gaussian mixtures: ``w (N, J, I)`` weights of components ``x (N, I, n)``,
    ``p (N, I, n, n)``; returns each mixture's mean ``(N, J, n)`` and covariance
    ``sum_i w_ji (P_i + (x_i - m_j)(x_i - m_j)^T)`` ``(N, J, n, n)``."""
    n_, m_, k = p.shape[:3]
    mean = w @ x
    d = x[:, None, :, :] - mean[:, :, None, :]  # (N, J, I, n)
    spread = _t(d * w[..., None]) @ d
    cov = (w @ p.reshape(n_, m_, k * k)).reshape(n_, w.shape[1], k, k) + spread
    return mean, cov


def mix(x: np.ndarray, p: np.ndarray, mu: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The IMM's mixed initial conditions of each model (filterpy ``IMMEstimator.predict``, first half).

    ``cbar = mu trans`` are the predicted mode probabilities and ``omega[i, j] = trans[i, j] mu_i / cbar_j``
    the weight of model ``i`` in model ``j``'s starting point; returns ``x0 (N, M, n)``, ``p0 (N, M, n, n)``.
    """
    cbar = mu @ trans
    omega = trans[None] * mu[:, :, None] / cbar[:, None, :]  # (N, i, j)
    return _weighted(_t(omega), x, p)


def combine(x: np.ndarray, p: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mixture's state ``(N, n)`` and covariance ``(N, n, n)`` (filterpy ``_compute_state_estimate``)."""
    mean, cov = _weighted(mu[:, None, :], x, p)
    return mean[:, 0], cov[:, 0]


def imm_predict(
    x: np.ndarray,
    p: np.ndarray,
    mu: np.ndarray,
    trans: np.ndarray,
    f: np.ndarray,
    q: np.ndarray,
    ff: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Mix, then predict every model: ``f`` (n, n) or (N, 1, n, n), ``q`` (M, n, n) or (N, M, n, n); ``ff``
    :func:`transition_operator` of a single ``f``, if at hand (:func:`kf_predict`).

    The mode probabilities stay ``mu`` until the update (the mixture after the prediction is
    :func:`combine` with ``mu``, as filterpy's ``IMMEstimator``). One model (``M = 1``) needs no mixing.
    """
    if x.shape[1] > 1:
        x, p = mix(x, p, mu, trans)
    return kf_predict(x, p, f, q, ff)


def imm_update(
    x: np.ndarray, p: np.ndarray, mu: np.ndarray, trans: np.ndarray, z: np.ndarray, h: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Update every model with its track's measurement ``z (N, 2)`` through ``h`` (2, n) or (N, 2, n), of
    covariance ``r`` (2, 2), or (N, 2, 2): each measurement its own.

    Returns the posterior ``x``, ``p``, mode probabilities ``mu (N, M)`` and each model's likelihood
    ``(N, M)`` (``exp`` of :func:`log_likelihood2`; one that underflows counts as the smallest float, as
    filterpy's does).
    """
    if h.ndim == 3:
        h = h[:, None]
    if r.ndim == 3:
        r = r[:, None]
    x, p, y, s = kf_update(x, p, z[:, None, :], h, r)
    like = likelihood(log_likelihood2(y, s))
    return x, p, mode_posterior(mu, trans, like), like
