import numpy as np
import pytest

from smarttrack.pipelines.evaluation import evaluate_tracks, track_identity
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
