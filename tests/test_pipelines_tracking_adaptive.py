"""The tracker at rest and in motion: the IMM's third model, the NIS test against the best-fitting filter,
the adaptive measurement-noise scale, and re-acquisition after a loss with the shipped spheres settings."""

import numpy as np
import pytest

from smarttrack.pipelines.chain import load_chain
from smarttrack.pipelines.registry import ParamError
from smarttrack.pipelines.tracking import Tracker, TrackerSettings
from smarttrack.protocol.messages import CORONAL, DeviceState


def _rest_then_move(settings: TrackerSettings, noise_mm: float = 0.05, seed: int = 3):
    """Two devices 30 mm apart at rest for 2 s, then at 50 mm/s from one frame to the next (a jerk, as the
    chaos scenario's) for 2 s: (event codes, the tracker, its errors at the end in mm)."""
    tracker = Tracker(settings, 2, pixel_mm=1.2)
    pos = np.array([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0]])
    tracker.initialize(pos, np.ones(2), 0.0)
    rng = np.random.default_rng(seed)
    codes = []
    for i in range(1, 41):
        pos = pos + (np.array([0.0, 0.0, 50.0]) if i > 20 else 0.0) * 0.1
        cand = CORONAL.to_plane_mm(pos) + rng.normal(0, noise_mm, (2, 2))
        codes += [e.code for e in tracker.step(0.1 * i, CORONAL, cand, np.ones(2))]
    err = np.linalg.norm(np.array([t.position_mm for t in tracker.tracks]) - pos, axis=1)
    return codes, tracker, err


def test_nis_against_the_best_filter_keeps_a_device_that_starts_to_move():
    """At rest the mixture is the resting model: the jerk's first innovations fail its NIS test, and the
    devices are lost at once; judged by the best-fitting (manoeuvre) filter they are followed."""
    settings = dict(meas_std_mm=0.10, accel_mid_std_mm_s2=30.0)
    codes, _, _ = _rest_then_move(TrackerSettings(**settings, nis_model="mixture"))
    assert "track_diverged" in codes
    codes, tracker, err = _rest_then_move(TrackerSettings(**settings, nis_model="best"))
    assert codes == [] and all(t.state == DeviceState.TRACKING for t in tracker.tracks)
    assert err.max() < 0.15


def test_measurement_scale_follows_the_innovations():
    """Measurements 4x noisier than R says raise the scale of R (toward 16); as noisy as R says, it stays
    near 1; off (memory 0), it is 1."""
    settings = dict(meas_std_mm=0.10, accel_mid_std_mm_s2=30.0, nis_model="best")
    _, noisy, _ = _rest_then_move(TrackerSettings(**settings, meas_scale_memory=0.8), noise_mm=0.4)
    _, right, _ = _rest_then_move(TrackerSettings(**settings, meas_scale_memory=0.8), noise_mm=0.05)
    _, off, _ = _rest_then_move(TrackerSettings(**settings), noise_mm=0.4)
    assert noisy.meas_scale > 4 and right.meas_scale < 1.5 and off.meas_scale == 1.0
    assert Tracker(noisy.settings, 2, 1.2).meas_scale == 1.0
    fresh = Tracker(noisy.settings, 2, 1.2)
    fresh.restore(noisy.to_dict())
    assert fresh.meas_scale == noisy.meas_scale  # a checkpoint keeps it


def test_spheres_tracker_reacquires_within_three_frames():
    """With the shipped spheres chain's tracker settings: two devices, one hidden for four frames, is lost
    and re-acquired in the first frame it is seen again (<= 3 frames of the issue's goal), the other kept."""
    params = dict(load_chain("spheres").stages)["tracker"]
    settings = TrackerSettings(**{k: getattr(params, k) for k in TrackerSettings.__dataclass_fields__})
    assert settings.accel_mid_std_mm_s2 > 0 and settings.nis_model == "best"  # the chain's adaptive IMM
    tracker = Tracker(settings, 2, pixel_mm=1.2)
    pos = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    tracker.initialize(pos, np.ones(2), 0.0)
    cands = CORONAL.to_plane_mm(pos)
    for i in range(1, 6):
        tracker.step(0.1 * i, CORONAL, cands, np.ones(2))
    states = []
    for i in range(6, 10):  # device 1 hidden
        tracker.step(0.1 * i, CORONAL, cands[:1], np.ones(1))
        states.append(tracker.tracks[1].state)
    assert states[-1] == DeviceState.LOST and DeviceState.COASTING in states
    events = tracker.step(1.0, CORONAL, cands, np.ones(2))
    assert tracker.tracks[1].state == DeviceState.REACQUIRED and "identity_reset" in [e.code for e in events]
    assert tracker.tracks[0].state == DeviceState.TRACKING and tracker.tracks[0].id == 0
    np.testing.assert_allclose(tracker.tracks[1].position_mm, pos[1], atol=1e-6)


def test_adaptive_settings_name_the_bad_key():
    with pytest.raises(ParamError, match="nis_model"):
        TrackerSettings(nis_model="worst")
    with pytest.raises(ParamError, match="meas_scale_memory"):
        TrackerSettings(meas_scale_memory=1.0)
    with pytest.raises(ParamError, match="accel_mid_std_mm_s2"):
        TrackerSettings(accel_mid_std_mm_s2=-1.0)
