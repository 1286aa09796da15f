"""Exact references for the pipelines tests: a brute-force NUDFT and small synthetic objects."""

from __future__ import annotations

import numpy as np


def nudft_forward(traj: np.ndarray, image: np.ndarray) -> np.ndarray:
    """``s(k) = sum_r image(r) exp(-2 pi i k . r)``, r in pixels from the FOV centre (protocol convention)."""
    ny, nx = image.shape
    y, x = np.mgrid[:ny, :nx]
    x = (x - nx // 2).ravel()
    y = (y - ny // 2).ravel()
    k = traj.reshape(-1, 2)
    phase = np.exp(-2j * np.pi * (np.outer(k[:, 0], x) + np.outer(k[:, 1], y)))
    return (phase @ image.ravel()).reshape(traj.shape[:-1])


def nudft_adjoint(traj: np.ndarray, data: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``a(r) = sum_j data_j exp(+2 pi i k_j . r)`` on the (ny, nx) grid."""
    ny, nx = shape
    y, x = np.mgrid[:ny, :nx]
    x = (x - nx // 2).ravel()
    y = (y - ny // 2).ravel()
    k = traj.reshape(-1, 2)
    phase = np.exp(2j * np.pi * (np.outer(x, k[:, 0]) + np.outer(y, k[:, 1])))
    return (phase @ data.ravel()).reshape(shape)


def gaussian_blobs(shape: tuple[int, int], centres_px: np.ndarray, sigma_px: float,
                   amplitudes: np.ndarray | None = None) -> np.ndarray:
    """Sum of Gaussian blobs at ``centres_px: (n, 2)`` (x_read, y_phase) pixels from the FOV centre."""
    ny, nx = shape
    y, x = np.mgrid[:ny, :nx]
    x = x - nx // 2
    y = y - ny // 2
    amplitudes = np.ones(len(centres_px)) if amplitudes is None else amplitudes
    img = np.zeros(shape)
    for (cx, cy), a in zip(centres_px, amplitudes, strict=True):
        img += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma_px**2))
    return img


def blob_kspace(traj: np.ndarray, centres_px: np.ndarray, sigma_px: float,
                amplitudes: np.ndarray | None = None) -> np.ndarray:
    """Analytic (continuous) spectrum of :func:`gaussian_blobs` at ``traj`` (exact for sigma >= 1 px)."""
    k = np.asarray(traj, dtype=np.float64)
    amplitudes = np.ones(len(centres_px)) if amplitudes is None else amplitudes
    env = 2 * np.pi * sigma_px**2 * np.exp(-2 * np.pi**2 * sigma_px**2 * (k[..., 0] ** 2 + k[..., 1] ** 2))
    out = np.zeros(k.shape[:-1], dtype=np.complex128)
    for (cx, cy), a in zip(centres_px, amplitudes, strict=True):
        out += a * env * np.exp(-2j * np.pi * (k[..., 0] * cx + k[..., 1] * cy))
    return out


class BlobTemplate:
    """A template stand-in with the simulator's layout: ``kspace (n_echoes, n_profiles, n_samples)`` complex64,
    forward order at the header's raw sample positions, device at the FOV centre. The 'device' of each echo
    is a few blobs of random complex amplitude (a compact, echo-dependent artefact)."""

    def __init__(self, header, seed: int = 0, sigma_px: float = 1.2):
        from smarttrack.protocol.trajectory import radial_trajectory

        rng = np.random.default_rng(seed)
        self.sigma_px = sigma_px
        self.blobs = [
            (rng.uniform(-2.0, 2.0, size=(4, 2)), rng.standard_normal(4) + 1j * rng.standard_normal(4))
            for _ in range(header.n_echoes)
        ]
        traj = radial_trajectory(np.asarray(header.angles_rad), header.n_samples, header.readout_center)
        self.kspace = np.stack([self.echo_kspace(e, traj) for e in range(header.n_echoes)]).astype(np.complex64)

    def echo_kspace(self, echo: int, traj: np.ndarray, offset_px=(0.0, 0.0)) -> np.ndarray:
        centres, amps = self.blobs[echo]
        return blob_kspace(traj, centres + np.asarray(offset_px), self.sigma_px, amps)


def synthetic_frames(header, template: BlobTemplate, positions_px, n_frames: int, noise: float = 0.02,
                     seed: int = 1, plane: int = 0):
    """Frames of devices that move: ``positions_px(t_s) -> (n_devices, 2)`` (x_read, y_phase) px.

    Each profile sees the devices where they are at its own acquisition time (TR per profile); echo 0 also
    holds a smooth 'anatomy'. Odd echoes are stored reversed, as acquired. Yields ``(Frame, truth_px)`` with
    the truth at the frame's mid-time.
    """
    from smarttrack.pipelines.frame import Frame
    from smarttrack.protocol.trajectory import radial_trajectory

    rng = np.random.default_rng(seed)
    p = header.profiles_per_frame
    tr_s = header.tr_ms / 1000
    coil = np.exp(1j * np.linspace(0, 2, header.n_coils)) * np.linspace(1, 0.6, header.n_coils)
    scale = np.abs(template.kspace).mean()
    for r in range(n_frames):
        seg = r % header.acceleration
        profiles = np.arange(seg * p, (seg + 1) * p)
        traj = radial_trajectory(np.asarray(header.angles_rad)[profiles], header.n_samples, header.readout_center)
        k = np.zeros((header.n_echoes, header.n_coils, p, header.n_samples), np.complex128)
        for j in range(p):
            t = (r * p + j) * tr_s
            for e in range(header.n_echoes):
                s = sum(template.echo_kspace(e, traj[j], d) for d in positions_px(t))
                if e == 0:
                    s = s + 3 * blob_kspace(traj[j], np.array([[4.0, -3.0]]), 6.0)
                k[e, :, j] = coil[:, None] * s[None, :]
        k += noise * scale * (rng.standard_normal(k.shape) + 1j * rng.standard_normal(k.shape))
        rev = np.zeros((header.n_echoes, p), bool)
        rev[1::2] = True
        k[1::2] = k[1::2, ..., ::-1]
        t_mid = (r * p + (p - 1) / 2) * tr_s
        frame = Frame(header=header, frame=r, plane=plane, profiles=profiles, kspace=k.astype(np.complex64),
                      reversed=rev, received=np.ones((header.n_echoes, p), bool), traj=None, time_s=t_mid,
                      first_line_ns=0, last_line_ns=0)
        yield frame, np.asarray(positions_px(t_mid))
