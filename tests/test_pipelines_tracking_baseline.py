"""The tracker against the revision before its filters moved into one stack (``client/tracker_bench.py``): the
same candidates give the same events, ids, states, positions, velocities and standard deviations."""

import numpy as np
import pytest

from smarttrack.client import tracker_bench
from smarttrack.pipelines.tracking import Tracker, TrackerSettings
from smarttrack.protocol.messages import CORONAL

# The last revision of the per-track estimators (each Track's own arrays, stacked per frame and written back).
BASELINE = "991f002"
SPHERES = {"meas_std_mm": 0.15, "accel_low_std_mm_s2": 2.0, "accel_mid_std_mm_s2": 30.0, "nis_model": "best"}
# The tracker's settings added since, at what the baseline did.
AFTER_BASELINE = {k: v for k, v in tracker_bench.AS_BEFORE.items() if k in TrackerSettings.__dataclass_fields__}


def _close(v):
    return pytest.approx(v, rel=0, abs=1e-9) if isinstance(v, float) else v


@pytest.fixture(scope="module")
def baseline():
    try:
        return tracker_bench.load_baseline(BASELINE, "tracking")
    except RuntimeError as exc:  # a checkout without that history (an exported tree, a shallow clone)
        pytest.skip(str(exc))


def _candidates(rng, frame, start, velocity):
    """Five devices' (u, v) mm in the coronal plane with noise, misses, clutter, a gap and a rigid jump."""
    time_s = 0.1 * frame
    uv = (start + velocity * time_s)[:, [0, 2]] + rng.normal(0, 0.15, (len(start), 2))
    if frame >= 40:  # the whole constellation jumped by 12 mm (the phantom moved)
        uv = uv + np.array([12.0, 3.0])
    keep = [n for n in range(len(start)) if not (n == 3 and 10 <= frame < 14) and not (n == 1 and frame % 7 == 0)]
    clutter = rng.uniform(-40, 40, (2, 2))
    cand = np.vstack([uv[keep], clutter])
    scores = np.concatenate([rng.uniform(0.8, 1.0, len(keep)), [0.1, 0.3]])
    return cand, scores


@pytest.mark.parametrize("per_measurement", [False, True], ids=["fixed_r", "per_candidate_r"])
def test_stacked_tracker_matches_the_per_track_baseline(baseline, per_measurement):
    start = np.array([[-30.0, 0, -20], [-15, 0, 20], [0, 0, -20], [15, 0, 20], [30, 0, -20]])
    velocity = np.array([[20.0, 0, 0], [0, 0, -15], [-10, 0, 10], [5, 0, 0], [0, 0, 0]])
    # The rule added after that revision (a coasting device needs a device-like candidate) off: the stack is
    # what is compared.
    trackers = [
        mod.Tracker(mod.TrackerSettings(**settings), 5, 1.2, fov_mm=(120.0, 120.0), slice_thickness_mm=5.0)
        for mod, settings in (
            (baseline, SPHERES),
            (__import__("smarttrack.pipelines.tracking", fromlist=["Tracker"]), {**SPHERES, **AFTER_BASELINE}),
        )
    ]
    assert isinstance(trackers[1], Tracker) and trackers[1].settings == TrackerSettings(**SPHERES, **AFTER_BASELINE)
    for t in trackers:
        t.initialize(start, np.ones(5), 0.0)
    rng = np.random.default_rng(4)
    codes = set()
    for frame in [*range(1, 30), *range(33, 60)]:  # frames 30-32 dropped: a gap
        cand, scores = _candidates(rng, frame, start, velocity)
        cov = None
        if per_measurement:
            a = rng.uniform(0.01, 0.05, len(cand))
            cov = np.zeros((len(cand), 2, 2))
            cov[:, 0, 0], cov[:, 1, 1], cov[:, 0, 1], cov[:, 1, 0] = a, 1.5 * a, 0.3 * a, 0.3 * a
            cov[frame % len(cand)] = np.nan  # one candidate without its own: the constant
        coupling = np.array([[0.004, -0.002], [0.001, 0.003]])
        old, new = (t.step(0.1 * frame, CORONAL, cand, scores, coupling, cov) for t in trackers)
        assert [(e.code, e.track_id, e.message) for e in new] == [(e.code, e.track_id, e.message) for e in old]
        for e, f in zip(new, old, strict=True):  # numbers within rounding (F P F^T is summed in another order)
            assert e.context == {k: _close(v) for k, v in f.context.items()}
        codes |= {e.code for e in new}
        a, b = trackers
        assert [(t.id, t.state, t.n_missed, t.score) for t in b.tracks] == [
            (t.id, t.state, t.n_missed, t.score) for t in a.tracks
        ]
        for ta, tb in zip(a.tracks, b.tracks, strict=True):
            np.testing.assert_allclose(tb.kf.x, ta.kf.x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(tb.kf.mu, ta.kf.mu, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b.position_sds_mm(0.1 * frame), a.position_sds_mm(0.1 * frame), rtol=0, atol=1e-9)
    # The sequence went through the paths beyond the usual frame (a divergence, a loss, a jump, resets).
    assert {"track_lost", "track_diverged", "identity_reset", "constellation_jump"} <= codes
