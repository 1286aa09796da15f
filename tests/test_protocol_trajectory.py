"""Radial trajectory conventions: bit-reversed interleaving, k range, reversal, finufft axis order."""

from __future__ import annotations

import finufft
import numpy as np
import pytest

from smarttrack.protocol.trajectory import (
    bit_reversed_frame_offsets,
    forward_order,
    radial_angles,
    radial_profile_k,
    radial_trajectory,
    to_finufft_points,
)


def test_bit_reversed_offsets_of_16_frames():
    expected = [0, 8, 4, 12, 2, 10, 6, 14, 1, 9, 5, 13, 3, 11, 7, 15]
    assert np.array_equal(bit_reversed_frame_offsets(16) * 16, expected)
    assert np.array_equal(bit_reversed_frame_offsets(1), [0.0])


@pytest.mark.parametrize("acceleration", [0, 3, 12, -4])
def test_bit_reversed_offsets_need_a_power_of_two(acceleration):
    with pytest.raises(ValueError, match="power of two"):
        bit_reversed_frame_offsets(acceleration)


def _orientations(angles: np.ndarray) -> np.ndarray:
    """Line orientations in [0, pi): a profile and its reverse (angle + pi) sample the same line."""
    o = np.sort(np.mod(angles, np.pi))
    return np.where(np.isclose(o, np.pi), 0.0, o)


@pytest.mark.parametrize("n_profiles, acceleration", [(192, 16), (64, 8), (32, 4)])
def test_aligned_runs_of_2_to_the_m_frames_interleave_evenly(n_profiles, acceleration):
    """Frames f0 .. f0 + 2**m - 1 with f0 a multiple of 2**m together sample evenly spaced orientations."""
    angles = radial_angles(n_profiles, acceleration)
    per_frame = n_profiles // acceleration
    frames = angles.reshape(acceleration, per_frame)
    m = 0
    while 2**m <= acceleration:
        run = 2**m
        for f0 in range(0, acceleration, run):
            o = _orientations(frames[f0 : f0 + run].ravel())
            steps = np.diff(np.concatenate([o, [o[0] + np.pi]]))
            np.testing.assert_allclose(
                steps, np.pi / (per_frame * run), atol=1e-12, err_msg=f"frames {f0}..{f0 + run - 1}"
            )
        m += 1


def test_a_full_sweep_covers_every_orientation_once():
    angles = radial_angles(192, 16)
    np.testing.assert_allclose(_orientations(angles), np.pi * np.arange(192) / 192, atol=1e-12)


def test_radial_angles_range_and_alternation():
    angles = radial_angles(192, 16)
    assert angles.shape == (192,) and angles.dtype == np.float64
    assert angles.min() >= 0 and angles.max() < 2 * np.pi
    frame0 = angles[:12]
    np.testing.assert_allclose(frame0[1] - frame0[0], np.pi + np.pi / 12, atol=1e-12)  # odd profiles reversed
    plain = radial_angles(192, 16, alternate=False)
    assert plain.max() < np.pi
    np.testing.assert_allclose(np.sin(angles - plain), 0.0, atol=1e-12)  # same line, maybe reversed


def test_radial_angles_refuse_a_partial_last_frame():
    with pytest.raises(ValueError, match="multiple"):
        radial_angles(190, 16)


@pytest.mark.parametrize("n_samples", [192, 384, 65])
def test_radial_profile_k_spans_minus_half_to_half(n_samples):
    k = radial_profile_k(n_samples)
    assert k.shape == (n_samples,)
    assert k[n_samples // 2] == 0.0
    np.testing.assert_allclose(np.diff(k), 1.0 / n_samples)
    assert k.min() >= -0.5 and k.max() < 0.5
    if n_samples % 2 == 0:
        assert k[0] == -0.5  # [-0.5, 0.5): the even readout starts at -0.5 exactly


def test_oversampled_readout_has_the_same_range_and_half_the_step():
    k192, k384 = radial_profile_k(192), radial_profile_k(384)
    assert k192[0] == k384[0] == -0.5
    np.testing.assert_allclose(k384[::2], k192)


def test_radial_profile_k_with_explicit_center():
    k = radial_profile_k(64, center_sample=30)
    assert k[30] == 0.0 and k[0] == -30 / 64


def test_radial_trajectory_points_along_each_angle():
    angles = np.array([0.0, np.pi / 2, np.pi / 3, 1.25 * np.pi])
    k = radial_trajectory(angles, 64)
    assert k.shape == (4, 64, 2) and k.dtype == np.float64
    np.testing.assert_allclose(k[:, 32], 0.0)
    np.testing.assert_allclose(np.linalg.norm(k, axis=-1).max(axis=1), 0.5)
    np.testing.assert_allclose(k[0, -1], [31 / 64, 0.0], atol=1e-15)  # angle 0: along read_dir
    np.testing.assert_allclose(k[1, -1], [0.0, 31 / 64], atol=1e-15)  # pi/2: along phase_dir
    np.testing.assert_allclose(np.arctan2(k[2, 40, 1], k[2, 40, 0]), np.pi / 3)


def test_forward_order_flips_reversed_lines_only():
    k_forward = radial_profile_k(8)
    acquired = k_forward[::-1].copy()  # a reversed line carries its samples in time order
    np.testing.assert_array_equal(forward_order(acquired, True), k_forward)
    np.testing.assert_array_equal(forward_order(k_forward, False), k_forward)
    data = np.arange(2 * 8).reshape(2, 8)
    np.testing.assert_array_equal(forward_order(forward_order(data, True), True), data)
    np.testing.assert_array_equal(forward_order(data, True)[:, 0], data[:, -1])


def test_to_finufft_points_order_and_dtype():
    k = np.array([[[0.25, -0.125], [0.5, 0.0]]])
    x_phase, x_read = to_finufft_points(k, np.float32)
    assert x_phase.dtype == x_read.dtype == np.float32
    assert x_phase.flags.c_contiguous and x_read.flags.c_contiguous
    np.testing.assert_allclose(x_read, 2 * np.pi * np.array([0.25, 0.5]), rtol=1e-6)
    np.testing.assert_allclose(x_phase, 2 * np.pi * np.array([-0.125, 0.0]), atol=1e-7)
    with pytest.raises(ValueError, match="axis of 2"):
        to_finufft_points(np.zeros((4, 3)))


@pytest.mark.parametrize("u, v", [(5, -9), (-14, 3), (0, 11)])
def test_point_source_lands_at_its_pixel_with_phase_first(u, v):
    """s(k) = exp(-2 pi i k.r) for a point at (u, v) pixels; the finufft adjoint peaks at data[v + ny/2, u + nx/2]."""
    ny, nx = 48, 64  # not square, so a swapped axis order cannot pass
    angles = radial_angles(256, 16)
    k = radial_trajectory(angles, 2 * nx)  # oversampled readout, fully sampled
    signal = np.exp(-2j * np.pi * (k[..., 0] * u + k[..., 1] * v)).astype(np.complex64).ravel()
    x_phase, x_read = to_finufft_points(k, np.float32)
    image = finufft.nufft2d1(x_phase, x_read, signal, (ny, nx), isign=1, eps=1e-6)
    assert image.shape == (ny, nx)
    iy, ix = np.unravel_index(np.argmax(np.abs(image)), image.shape)
    assert (iy, ix) == (v + ny // 2, u + nx // 2)
    # finufft (modeord 0) against the sum it defines: f[iy, ix] = sum_j c_j exp(+i ((iy - ny/2) x_j + (ix - nx/2) y_j))
    kp, kr = k[..., 1].ravel(), k[..., 0].ravel()
    for jy, jx in [(iy, ix), (3, 60), (40, 7)]:
        direct = np.sum(signal * np.exp(2j * np.pi * ((jy - ny // 2) * kp + (jx - nx // 2) * kr)))
        np.testing.assert_allclose(image[jy, jx], direct, rtol=1e-4, atol=1e-3 * abs(image[iy, ix]))


def test_fit_radial_line_recovers_angle_and_off_centre_echo():
    from smarttrack.protocol.trajectory import RADIAL_FIT_TOLERANCE, fit_radial_line

    n = 384
    for angle in (0.0, 0.3, 2.0, 3.9, 6.1):
        for center in (192.0, 193.0, 191.4):
            k = radial_trajectory(np.array([angle]), n)[0] + (n // 2 - center) / n * np.array(
                [np.cos(angle), np.sin(angle)]
            )
            fit = fit_radial_line(k.astype(np.float32))
            assert fit.angle_rad == pytest.approx(angle, abs=1e-5)
            assert fit.center == pytest.approx(center, abs=1e-3)
            assert fit.residual < RADIAL_FIT_TOLERANCE
    bent = radial_trajectory(np.array([0.5]), n)[0]
    bent[:, 1] += 0.01 * np.sin(np.linspace(0, np.pi, n))
    assert fit_radial_line(bent).residual > RADIAL_FIT_TOLERANCE
