import numpy as np
import pytest

from smarttrack.forward.timing import sample_times_s, white_marker_kz_rad_per_mm
from smarttrack.protocol.messages import CORONAL, SAGITTAL
from smarttrack.protocol.trajectory import radial_angles
from smarttrack.simulation.sequence import frame_profiles, paper_header, small_header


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
