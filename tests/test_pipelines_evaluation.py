import numpy as np
import pytest

from smarttrack.pipelines.evaluation import evaluate_tracks, track_identity, tracking_lag
from smarttrack.protocol.messages import DeviceState

T, L = DeviceState.TRACKING, DeviceState.LOST


def test_evaluate_tracks_matches_identities_and_measures_errors():
    truth = np.array([[[0.0, 0.0], [10.0, 0.0]]] * 4)
    est = truth[:, ::-1] + np.array([0.1, 0.0])  # track 0 follows device 1, 0.1 mm off
    ev = evaluate_tracks(truth, est, np.full((4, 2), T), np.arange(4) * 0.1)
    assert ev.mean_mm == pytest.approx(0.1) and ev.max_mm == pytest.approx(0.1)
    assert ev.identity_swaps == 0 and ev.frames_lost == 0 and ev.loss_episodes == 0


def test_evaluate_tracks_counts_swaps_losses_and_reacquisition():
    n = 10
    truth = np.zeros((n, 2, 2))
    truth[:, 1, 0] = 10.0
    est = truth.copy()
    est[4:6] = truth[4:6, ::-1]  # identities swapped for two frames
    states = np.full((n, 2), T, dtype=object)
    est[7:9, 0] += 5.0  # device 0 off by 5 mm for frames 7, 8
    states[7, 0] = L
    ev = evaluate_tracks(truth, est, states, np.arange(n) * 0.1)
    assert ev.identity_swaps == 2  # both tracks sat on the other device
    assert ev.frames_lost == 4  # frames 4, 5, 7, 8
    assert ev.loss_episodes == 3 and ev.max_reacquire_frames == 2
    assert ev.max_reacquire_s == pytest.approx(0.2) and ev.unrecovered == 0
    assert "identity swaps 2" in ev.text()


def test_evaluate_tracks_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="frames, devices"):
        evaluate_tracks(np.zeros((3, 2, 2)), np.zeros((3, 1, 2)), np.full((3, 2), T), np.zeros(3))


def test_track_identity_pairs_tracks_with_the_nearest_devices_overall():
    truth = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    # Track 0 is nearest device 1 alone, but the total distance pairs it with device 0.
    est = np.array([[6.0, 0.0], [21.0, 0.0], [11.0, 0.0]])
    identity = track_identity(truth, est)
    np.testing.assert_array_equal(identity, [0, 2, 1])
    np.testing.assert_array_equal(est[np.argsort(identity)], est[[0, 2, 1]])  # tracks in device order
    with pytest.raises(ValueError, match="devices, d"):
        track_identity(truth, est[:2])


def _back_and_forth(t_s):
    """Two devices 20 mm apart moving back and forth along x (amplitude 15 mm, period 4 s): (n, 2, 2) mm."""
    x = 15.0 * np.sin(2 * np.pi * t_s / 4.0)
    return np.stack([np.stack([x, 0 * x], -1), np.stack([x + 20.0, 0 * x + 5.0], -1)], axis=1)


@pytest.mark.parametrize("delay_frames", [0.0, 1.5, -0.7, 3.0])
def test_tracking_lag_finds_the_delay_of_the_estimate_behind_the_truth(delay_frames):
    dt = 0.1
    t = np.arange(120) * dt
    truth = _back_and_forth(t)
    rng = np.random.default_rng(4)
    est = _back_and_forth(t - delay_frames * dt)[:, ::-1] + rng.normal(0, 0.1, truth.shape)  # tracks swapped order
    lag = tracking_lag(truth, est, t)
    assert lag.frame_s == pytest.approx(dt)
    assert lag.lag_frames == pytest.approx(delay_frames, abs=0.1)
    assert lag.lag_ms == pytest.approx(delay_frames * 100.0, abs=10.0)
    assert lag.correlation > 0.95 and lag.motion_mm > 5.0


def test_tracking_lag_is_undefined_at_rest():
    t = np.arange(32) * 0.1
    truth = np.broadcast_to(np.array([[0.0, 0.0], [10.0, 0.0]]), (32, 2, 2))
    est = truth + np.random.default_rng(2).normal(0, 0.1, truth.shape)
    lag = tracking_lag(truth, est, t)
    assert lag.motion_mm < 0.5 and np.isnan(lag.lag_frames) and np.isnan(lag.lag_ms)


def test_tracking_lag_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="do not match"):
        tracking_lag(np.zeros((4, 2, 2)), np.zeros((4, 2, 2)), np.zeros(3))


def test_tracking_lag_beyond_the_search_is_its_end():
    t = np.arange(80) * 0.1
    lag = tracking_lag(_back_and_forth(t), _back_and_forth(t - 0.5), t, max_lag_frames=3)
    assert lag.lag_frames == 3.0
