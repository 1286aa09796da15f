import numpy as np
import pytest

from smarttrack.forward.timing import sample_times_s, white_marker_kz_rad_per_mm
from smarttrack.protocol.messages import CORONAL, SAGITTAL
from smarttrack.protocol.trajectory import radial_angles
from smarttrack.simulation.sequence import (
    GOLDEN_ANGLE_RAD,
    frame_profiles,
    golden_angle_header,
    golden_angles,
    offcentre_reversed_echoes,
    paper_header,
    small_header,
)


def test_paper_header_matches_paper_protocol():
    h = paper_header()
    assert h.matrix == (192, 192) and h.fov_mm == (230.0, 230.0) and h.slice_thickness_mm == 15.0
    assert h.te_ms == (1.73, 3.18, 4.62, 6.07) and h.tr_ms == 8.46 and h.field_strength_t == 1.5
    assert h.n_samples == 384 and h.oversampling == 2 and h.n_profiles == 192 and h.acceleration == 16
    assert h.profiles_per_frame == 12 and h.n_coils == 2 and h.white_marker_first_echo == 1
    np.testing.assert_allclose(h.angles_rad, radial_angles(192, 16))
    # one undersampled frame takes about 0.1 s (paper)
    assert abs(h.profiles_per_frame * h.tr_ms - 101.5) < 0.1


def test_paper_header_overrides_recompute_angles_and_reject_unknown():
    h = paper_header(planes=(CORONAL, SAGITTAL), n_profiles=64, acceleration=8, n_samples=128, sample_time_us=9.0)
    assert len(h.angles_rad) == 64 and h.planes == (CORONAL, SAGITTAL)
    with pytest.raises(ValueError, match="unknown SequenceHeader fields"):
        paper_header(n_echos=3)
    with pytest.raises(ValueError, match="multiple of acceleration"):
        paper_header(n_profiles=100)


def test_paper_header_rejects_overlapping_readouts():
    with pytest.raises(ValueError, match="overlap"):
        paper_header(sample_time_us=4.0)


def test_sample_times_reverse_odd_echoes_and_hit_te_at_k0():
    h = small_header()
    t = sample_times_s(h)
    c = h.readout_center
    np.testing.assert_allclose(t[:, c], np.array(h.te_ms) * 1e-3)
    assert t[0, c + 1] > t[0, c] and t[1, c + 1] < t[1, c]
    assert np.all(t.max(axis=1)[:-1] < t.min(axis=1)[1:])


def test_white_marker_kz_is_one_cycle_over_the_slice_from_echo_two():
    kz = white_marker_kz_rad_per_mm(paper_header())
    np.testing.assert_allclose(kz, [0, 2 * np.pi / 15, 2 * np.pi / 15, 2 * np.pi / 15])


def test_frame_profiles_follow_repetition_modulo_acceleration():
    h = paper_header()
    np.testing.assert_array_equal(frame_profiles(h, 0), np.arange(12))
    np.testing.assert_array_equal(frame_profiles(h, 17), np.arange(12, 24))


def test_golden_angle_header_gives_every_frame_new_angles():
    h = golden_angle_header(128)
    assert np.degrees(GOLDEN_ANGLE_RAD) == pytest.approx(111.246, abs=1e-3)
    assert h.n_profiles == 128 * 12 and h.acceleration == 128 and h.profiles_per_frame == 12
    step = np.diff(np.unwrap(np.asarray(h.angles_rad)))
    np.testing.assert_allclose(np.mod(step, 2 * np.pi), GOLDEN_ANGLE_RAD, atol=1e-12)
    half_turn = np.mod(h.angles_rad, np.pi)
    assert len(np.unique(np.round(half_turn, 9))) == h.n_profiles  # no spoke repeats
    seen = np.concatenate([frame_profiles(h, r) for r in range(128)])
    np.testing.assert_array_equal(seen, np.arange(h.n_profiles))
    # One frame's 12 spokes cover the half circle with gaps of at most ~2x the even spacing (golden ratio).
    gaps = np.diff(np.sort(np.concatenate([half_turn[:12], half_turn[:1] + np.pi])))
    assert gaps.max() < 2.7 * np.pi / 12
    small = golden_angle_header(16, small_header(), measurement_uid="g")
    assert small.n_profiles == 128 and small.acceleration == 16 and small.measurement_uid == "g"
    assert small.matrix == (64, 64)
    np.testing.assert_allclose(small.angles_rad, golden_angles(128))


def test_golden_angle_header_rejects_what_it_sets_and_too_many_profiles():
    with pytest.raises(ValueError, match="sets .*acceleration"):
        golden_angle_header(8, acceleration=2)
    with pytest.raises(ValueError, match="unknown SequenceHeader fields"):
        golden_angle_header(8, n_echos=3)
    with pytest.raises(ValueError, match="65536"):
        golden_angle_header(6000)


def test_offcentre_reversed_echoes_reach_past_half_a_cycle():
    h = offcentre_reversed_echoes(paper_header())
    assert h.echo_center_samples == (192.0, 193.0, 192.0, 193.0)
    kmin = [(0 - h.echo_center(e)) / h.n_samples for e in range(h.n_echoes)]
    assert kmin[1] == pytest.approx(-0.5026, abs=1e-4) and kmin[0] == -0.5
    t = sample_times_s(h)
    np.testing.assert_allclose(t[1, 193], h.te_ms[1] * 1e-3)  # k = 0 is sampled at TE
    with pytest.raises(ValueError, match="outside the readout"):
        offcentre_reversed_echoes(small_header(), shift_samples=100.0)
