"""The tracker's integrity checks: divergence tests, identity checks after gaps, uncertainty over time."""

import numpy as np
import pytest

from smarttrack.pipelines.tracking import Tracker, TrackerSettings
from smarttrack.protocol.messages import CORONAL, SAGITTAL, DeviceState
from smarttrack.simulation.sequence import small_header

DT_S = 0.1


def _tracker(n=1, positions=((0.0, 0.0, 0.0),), **settings):
    tracker = Tracker(
        TrackerSettings(**settings), n_devices=n, pixel_mm=1.2, fov_mm=(100.0, 100.0), slice_thickness_mm=5.0
    )
    tracker.initialize(np.asarray(positions, dtype=float), np.ones(n), 0.0)
    return tracker


def _follow(tracker, uv_of_t, times):
    """Step ``tracker`` with one candidate per device at ``uv_of_t(t)`` (K, 2); returns every event."""
    events = []
    for t in times:
        uv = np.atleast_2d(uv_of_t(t))
        events += tracker.step(t, CORONAL, uv, np.ones(len(uv)))
    return events


def _checks(events):
    return [e.context["check"] for e in events if e.code == "track_diverged"]


def test_a_steady_device_is_tracking_with_a_small_sd():
    tracker = _tracker()
    events = _follow(tracker, lambda t: [0.0, 0.0], DT_S * np.arange(1, 30))
    assert events == []
    t = tracker.tracks[0]
    assert t.state == DeviceState.TRACKING
    sd = tracker.position_sd_mm(t, 2.9)
    assert sd[0] < 0.25 and sd[2] < 0.25  # measured axes (x, z of a coronal plane)
    assert sd[1] > 1.0  # y is never measured in a coronal-only stream


def test_innovations_consistently_off_fail_the_windowed_nis_test():
    tracker = _tracker()
    _follow(tracker, lambda t: [0.0, 0.0], DT_S * np.arange(1, 30))
    # 1.5 mm either side, frame by frame: inside gate_min_mm (2 mm), so the gate takes each, but 6 sigma of
    # the 0.25 mm measurements the model expects.
    for t_s in DT_S * np.arange(30, 36):
        before = tracker.tracks[0].position_mm
        events = _follow(tracker, lambda t: [1.5 if round(t / DT_S) % 2 else -1.5, 0.0], [t_s])
        if events:
            break
    assert _checks(events) == ["nis"]
    t = tracker.tracks[0]
    assert t.state == DeviceState.LOST
    np.testing.assert_allclose(t.position_mm, before, atol=1e-9)  # back at its last good state


def test_a_device_faster_than_the_limit_is_lost_for_speed():
    tracker = _tracker(max_speed_mm_s=20.0)
    events = _follow(tracker, lambda t: [40.0 * t, 0.0], DT_S * np.arange(1, 20))
    assert _checks(events)[:1] == ["speed"]
    assert any(e.context["value"] > 20.0 for e in events if e.code == "track_diverged")


def test_a_sudden_reversal_fails_the_acceleration_limit():
    tracker = _tracker(max_accel_mm_s2=150.0, max_speed_mm_s=500.0, nis_p=1e-300)  # NIS off: it fires first
    # 30 mm/s for 1.5 s, then back at 30 mm/s: a 600 mm/s^2 reversal over one frame.
    u = lambda t: 30.0 * t if t <= 1.5 else 45.0 - 30.0 * (t - 1.5)  # noqa: E731
    events = _follow(tracker, lambda t: [u(t), 0.0], DT_S * np.arange(1, 15))
    assert events == []
    events = _follow(tracker, lambda t: [u(t), 0.0], DT_S * np.arange(15, 25))
    assert "acceleration" in _checks(events)


def test_a_coasting_device_predicted_out_of_the_fov_is_lost():
    tracker = _tracker(positions=((30.0, 0.0, 0.0),), max_coast_frames=50)
    _follow(tracker, lambda t: [30.0 + 40.0 * t, 0.0], DT_S * np.arange(1, 5))
    events = []
    for t in DT_S * np.arange(5, 20):  # no candidate: it coasts on at 40 mm/s towards the FOV edge at 50 mm
        events += tracker.step(t, CORONAL, np.zeros((0, 2)), np.zeros(0))
    assert _checks(events) == ["fov"]
    t = tracker.tracks[0]
    assert t.state == DeviceState.LOST and abs(t.position_mm[0]) <= 50.0


def test_a_device_far_from_the_plane_fails_the_slab_check():
    tracker = _tracker(positions=((0.0, 20.0, 0.0),))  # 20 mm off a 5 mm slab (margin 10 mm)
    events = _follow(tracker, lambda t: [0.0, 0.0], [DT_S])
    assert _checks(events) == ["slab"]


def test_a_gap_grows_the_uncertainty_with_its_duration():
    a, b = _tracker(), _tracker()
    _follow(a, lambda t: [0.0, 0.0], DT_S * np.arange(1, 20))
    _follow(b, lambda t: [0.0, 0.0], DT_S * np.arange(1, 20))
    a.tracks[0].predict(2.0)
    b.tracks[0].predict(4.0)
    assert b.tracks[0].position_sd_mm[0] > 2 * a.tracks[0].position_sd_mm[0]


def _two_devices(separation_mm):
    pos = ((0.0, 0.0, 0.0), (separation_mm, 0.0, 0.0))
    tracker = _tracker(n=2, positions=pos)
    uv = np.array([[0.0, 0.0], [separation_mm, 0.0]])
    _follow(tracker, lambda t: uv, DT_S * np.arange(1, 20))
    return tracker, uv


def test_identities_are_kept_at_frame_rate_and_reset_after_an_ambiguous_gap():
    tracker, uv = _two_devices(8.0)
    ids = [t.id for t in tracker.tracks]
    assert _follow(tracker, lambda t: uv, [2.0]) == []  # next frame: unambiguous
    assert [t.id for t in tracker.tracks] == ids
    # 3 s without a frame: either device could now be at either candidate.
    events = _follow(tracker, lambda t: uv, [5.0])
    resets = [e for e in events if e.code == "identity_reset"]
    assert len(resets) == 1
    new = [max(ids) + 1, max(ids) + 2]
    assert resets[0].context == {"old_ids": f"{ids[0]},{ids[1]}", "new_ids": f"{new[0]},{new[1]}"}
    assert [t.id for t in tracker.tracks] == new
    assert all(t.state == DeviceState.REACQUIRED for t in tracker.tracks)
    # Their estimates went on through the reset: the next frame is unambiguous again.
    assert _follow(tracker, lambda t: uv, [5.1]) == []
    assert all(t.state == DeviceState.TRACKING for t in tracker.tracks)


def test_a_gap_between_well_separated_devices_keeps_identities():
    tracker, uv = _two_devices(45.0)
    events = _follow(tracker, lambda t: uv, [2.15])  # 0.25 s: no manoeuvre covers 45 mm
    assert events == [] and [t.id for t in tracker.tracks] == [0, 1]
    assert all(t.state == DeviceState.TRACKING for t in tracker.tracks)


def test_a_device_back_out_of_reach_gets_a_new_id():
    tracker, uv = _two_devices(30.0)
    for t in DT_S * np.arange(20, 24):  # device 1 vanishes: coasting, then lost
        tracker.step(t, CORONAL, uv[:1], np.ones(1))
    assert tracker.tracks[1].state == DeviceState.LOST
    # 0.5 s after its last update a candidate 85 mm away: farther than max_speed_mm_s (150) allows.
    back = np.array([uv[0], [-45.0, 40.0]])
    events = tracker.step(2.4, CORONAL, back, np.ones(2))
    assert [e.code for e in events] == ["identity_reset"]
    assert events[0].context == {"old_ids": "1", "new_ids": "2"}
    assert tracker.tracks[1].id == 2 and tracker.tracks[1].state == DeviceState.REACQUIRED


def test_a_lone_device_back_within_reach_keeps_its_id_one_of_several_does_not():
    tracker = _tracker()
    _follow(tracker, lambda t: [0.0, 0.0], DT_S * np.arange(1, 20))
    for t in DT_S * np.arange(20, 24):
        tracker.step(t, CORONAL, np.zeros((0, 2)), np.zeros(0))
    assert tracker.tracks[0].state == DeviceState.LOST
    events = tracker.step(2.4, CORONAL, np.array([[3.0, 2.0]]), np.ones(1))
    assert [(e.code, e.track_id) for e in events] == [("track_reacquired", 0)]
    tracker, uv = _two_devices(30.0)
    for t in DT_S * np.arange(20, 24):
        tracker.step(t, CORONAL, uv[:1], np.ones(1))
    events = tracker.step(2.4, CORONAL, np.array([uv[0], [33.0, 2.0]]), np.ones(2))
    assert [e.code for e in events] == ["identity_reset"]


@pytest.mark.parametrize(
    "key, value",
    [("max_speed_mm_s", 0.0), ("nis_window", 0), ("nis_p", 0.6), ("identity_margin", -1.0), ("slab_margin_mm", -1.0)],
)
def test_integrity_settings_are_validated(key, value):
    from smarttrack.pipelines.registry import ParamError

    with pytest.raises(ParamError, match=key):
        TrackerSettings(**{key: value})


def test_a_restored_tracker_keeps_ids_and_grows_its_uncertainty_over_the_gap():
    import json

    tracker, uv = _two_devices(45.0)
    before = [t.position_sd_mm[0] for t in tracker.tracks]
    state = json.loads(json.dumps(tracker.to_dict()))  # through JSON, as the checkpoint file
    again = Tracker(TrackerSettings(), n_devices=2, pixel_mm=1.2, fov_mm=(100.0, 100.0), slice_thickness_mm=5.0)
    again.restore(state, shift_s=-1.0)  # the new session's clock starts 1 s earlier
    assert [t.id for t in again.tracks] == [t.id for t in tracker.tracks]
    assert all(t.state == DeviceState.COASTING for t in again.tracks)
    for t in again.tracks:
        t.predict(1.15)  # 0.25 s after the last update (1.9 s on the old clock)
    assert all(t.position_sd_mm[0] > 3 * b for t, b in zip(again.tracks, before, strict=True))
    events = again.step(1.15, CORONAL, uv, np.ones(2))
    assert events == [] and all(t.state == DeviceState.TRACKING for t in again.tracks)


def test_a_restored_state_must_have_as_many_devices():
    tracker, _ = _two_devices(45.0)
    with pytest.raises(ValueError, match="2 devices"):
        Tracker(TrackerSettings(), n_devices=3, pixel_mm=1.2).restore(tracker.to_dict())


def test_a_lost_device_does_not_take_the_candidate_a_coasting_one_could_own():
    tracker, uv = _two_devices(12.0)
    for t in DT_S * np.arange(20, 24):  # device 1 vanishes: coasting, then lost
        tracker.step(t, CORONAL, uv[:1], np.ones(1))
    assert tracker.tracks[1].state == DeviceState.LOST
    # Device 0 is missed in a frame with a candidate just past its gate: device 1 could not have reached its
    # old place's neighbour without device 0 coasting nearby, so the elimination fails: a new id.
    events = tracker.step(2.35, CORONAL, np.array([[6.0, 0.0]]), np.ones(1))
    assert tracker.tracks[0].state == DeviceState.COASTING
    assert [e.code for e in events] == ["identity_reset"]


# Three devices at irregular places; the jump puts device 1 where device 0 was.
_CONSTELLATION_UV = np.array([[0.0, 0.0], [12.0, 3.0], [31.0, -6.0]])
_JUMP_UV = _CONSTELLATION_UV[0] - _CONSTELLATION_UV[1]


def test_constellation_jump_finds_the_common_displacement_and_its_pairs():
    from smarttrack.pipelines.tracking import constellation_jump

    pred = _CONSTELLATION_UV
    rng = np.random.default_rng(3)
    cand = (pred + _JUMP_UV + rng.normal(0, 0.2, pred.shape))[[2, 0, 1]]  # candidates in another order
    shift, pairs = constellation_jump(pred, cand, min_jump_mm=5.0, tol_mm=2.0)
    np.testing.assert_allclose(shift, _JUMP_UV, atol=0.3)
    assert pairs == {0: 1, 1: 2, 2: 0}
    # Motion the tracks follow, one device missed, or the check off: no jump.
    assert constellation_jump(pred, pred + 0.5, 5.0, 2.0) is None
    assert constellation_jump(pred, pred[:2], 5.0, 2.0) is None
    assert constellation_jump(pred, cand, 0.0, 2.0) is None
    # A displacement supported by fewer tracks than stay put (one neighbour's spot) is no jump either.
    assert constellation_jump(pred, np.vstack([pred, pred[0] - _JUMP_UV]), 5.0, 2.0) is None


def _constellation_tracker(**settings):
    tracker = _tracker(n=3, positions=CORONAL.to_scanner_mm(_CONSTELLATION_UV), **settings)
    assert _follow(tracker, lambda t: _CONSTELLATION_UV, DT_S * np.arange(1, 15)) == []
    return tracker


def test_a_rigid_jump_of_every_device_resets_every_identity_with_an_event():
    # Without the check the jump is a silent swap: device 0's track stays `tracking` on device 1.
    unchecked = _constellation_tracker(constellation_jump_mm=0.0)
    assert _follow(unchecked, lambda t: _CONSTELLATION_UV + _JUMP_UV, [1.5]) == []
    t0 = unchecked.tracks[0]
    assert t0.id == 0 and t0.state == DeviceState.TRACKING
    np.testing.assert_allclose(CORONAL.to_plane_mm(t0.position_mm), _CONSTELLATION_UV[1] + _JUMP_UV, atol=0.1)

    tracker = _constellation_tracker()
    events = _follow(tracker, lambda t: _CONSTELLATION_UV + _JUMP_UV, [1.5])
    assert [e.code for e in events] == ["constellation_jump", "identity_reset"]
    jump = events[0].context
    assert jump["devices"] == 3 and jump["jump_mm"] == pytest.approx(np.linalg.norm(_JUMP_UV), abs=0.01)
    assert jump["gap_s"] == pytest.approx(DT_S) and jump["limit_mm"] == pytest.approx(5.0 + 0.5 * 200.0 * DT_S**2)
    assert events[1].context == {"old_ids": "0,1,2", "new_ids": "3,4,5"}
    assert all(t.state == DeviceState.REACQUIRED for t in tracker.tracks)
    got = np.stack([CORONAL.to_plane_mm(t.position_mm) for t in tracker.tracks])
    np.testing.assert_allclose(got, _CONSTELLATION_UV + _JUMP_UV, atol=1e-6)  # each on its own device
    # From there on the new identities track.
    assert _follow(tracker, lambda t: _CONSTELLATION_UV + _JUMP_UV, [1.6, 1.7]) == []
    assert all(t.state == DeviceState.TRACKING for t in tracker.tracks)


def test_rigid_motion_the_tracks_follow_is_no_jump_even_over_gaps():
    velocity = np.array([0.0, 20.0])  # mm/s, every device: a rigid motion
    moving = lambda t: _CONSTELLATION_UV + velocity * t  # noqa: E731
    tracker = Tracker(TrackerSettings(), n_devices=3, pixel_mm=1.2, fov_mm=(400.0, 400.0), slice_thickness_mm=5.0)
    tracker.initialize(CORONAL.to_scanner_mm(_CONSTELLATION_UV), np.ones(3), 0.0)
    # Every 6th frame from the start, as at 10x input: 12 mm per step, first from a standing start (no
    # velocity yet), then followed. The gates grow over the 12 mm between neighbours, so the identity check
    # may reset ids (identity_reset), but no step is a jump.
    events = _follow(tracker, moving, DT_S * np.arange(6, 90, 6))
    assert {e.code for e in events} <= {"identity_reset"}
    assert all(t.state != DeviceState.LOST for t in tracker.tracks)
    assert all(t.n_updates >= 3 for t in tracker.tracks)  # the check was armed for most of it


def test_a_displacement_smooth_motion_can_make_over_a_gap_is_no_constellation_jump():
    tracker = _constellation_tracker()
    # The same 12.4 mm, but 0.5 s after the last frame: within what the constellation may drift by
    # accelerating (0.5 x 200 mm/s^2 x 0.25 s^2 = 25 mm on top of 5 mm); the identity check judges it.
    events = _follow(tracker, lambda t: _CONSTELLATION_UV + _JUMP_UV, [1.9])
    assert "constellation_jump" not in [e.code for e in events]


def test_a_tip_that_leaves_the_coronal_slab_is_never_tracking_from_what_that_plane_still_detects():
    # Dual plane, fixed planes: the tip advances 2 mm/s through the coronal slab (y) and leaves it (7.5 mm half
    # thickness) after about 4 s; the coronal frames then detect the shaft where it crosses the plane, 15 mm
    # below the tip, as the needle-insertion scenario does without plane following. The sagittal frames see
    # the tip, whose x (measured in the coronal plane only) drifts 1 mm/s: the needle bends.
    header = small_header("slab-leave", planes=(CORONAL, SAGITTAL))
    tracker = Tracker(TrackerSettings(), 1, 1.2, fov_mm=header.fov_mm, slice_thickness_mm=header.slice_thickness_mm)
    rng = np.random.default_rng(5)
    reports, codes = [], []
    for r in range(120):
        t = r * 0.1
        tip = np.array([1.0 * t, 2.0 * t, 5.0 + 0.5 * t])
        geometry = header.planes[r % 2]
        seen = tip if r % 2 or abs(tip[1]) <= 7.5 else tip + np.array([0.0, -tip[1], -15.0])  # the shaft
        cand = geometry.to_plane_mm(seen) + rng.normal(0, 0.15, 2)
        if r == 0:
            tracker.initialize(geometry.to_scanner_mm(cand[None]), np.array([1.0]), t)
            continue
        codes += [e.code for e in tracker.step(t, geometry, cand[None], np.array([1.0]))]
        tr = tracker.tracks[0]
        reports.append((tr.state, float(np.linalg.norm(tr.position_mm - tip))))
    tracking = [err for state, err in reports if state == DeviceState.TRACKING]
    assert len(tracking) > 40 and max(tracking) < 2.0  # tracking while the tip was in both slabs, and only then
    assert max(err for state, err in reports if state == DeviceState.COASTING) < 3.0
    assert "track_out_of_slab" in codes and "track_diverged" in codes  # named, then lost
    # Lost for good: neither the sagittal plane alone nor the coronal one (which sees the shaft) re-finds it.
    first_lost = next(i for i, (state, _) in enumerate(reports) if state == DeviceState.LOST)
    assert all(state == DeviceState.LOST for state, _ in reports[first_lost:])


# Five markers in a cross, 20 mm apart, breathing along v: 15 mm sin(2.5 t), 37.5 mm/s at most, reversing
# every 1.26 s; 8 noise peaks a frame at 2-20 % of a device's score (the PC product's, measured on the paper
# protocol: 1.6-23 %).
_CROSS_MM = np.array([[0, 0], [20, 0], [-20, 0], [0, 20], [0, -20]], dtype=float)


def _breathing_cross(t):
    return _CROSS_MM + np.array([0.0, 15.0 * np.sin(2.5 * t)])


def _cross_tracker():
    tracker = Tracker(
        TrackerSettings(meas_std_mm=0.15, accel_low_std_mm_s2=2.0, accel_mid_std_mm_s2=30.0, nis_model="best"),
        n_devices=5,
        pixel_mm=1.25,
        fov_mm=(240.0, 240.0),
        slice_thickness_mm=10.0,
    )
    rows = np.array([CORONAL.read_dir, CORONAL.phase_dir])
    tracker.initialize(np.asarray(CORONAL.position_mm) + _breathing_cross(0.0) @ rows, np.ones(5), 0.0)
    return tracker, rows


def _cross_frame(rng, t):
    noise = rng.uniform(-60.0, 60.0, (8, 2))
    uv = np.vstack([_breathing_cross(t) + rng.normal(0.0, 0.15, (5, 2)), noise])
    return uv, np.r_[np.ones(5), rng.uniform(0.02, 0.2, 8)]


def _tracking_off(tracker, rows, t, limit_mm=2.0):
    """How many ``tracking`` devices are farther than ``limit_mm`` from every marker at ``t``."""
    uv = [rows @ (d.position_mm - np.asarray(CORONAL.position_mm)) for d in tracker.tracks if d.state == "tracking"]
    return sum(np.linalg.norm(_breathing_cross(t) - p, axis=1).min() > limit_mm for p in uv)


@pytest.mark.parametrize("last_frame", [15, 22, 26, 33, 41])
def test_a_restart_across_a_breathing_reversal_is_never_tracking_off_the_markers(last_frame):
    """A checkpoint at ``last_frame`` resumed 17 frames (1.7 s) later, as after a server kill; the markers
    reversed meanwhile. The chaos soak found one ``tracking`` report 19.7 mm off in such a resume: the old
    velocity's prediction lost three tracks, and a coasting one took a noise peak (the next test)."""
    import json

    dt_s, gap = 0.1015, 17
    tracker, rows = _cross_tracker()
    rng = np.random.default_rng(last_frame)
    for i in range(1, last_frame + 1):
        tracker.step(i * dt_s, CORONAL, *_cross_frame(rng, i * dt_s))
    state = json.loads(json.dumps(tracker.to_dict()))
    again, _ = _cross_tracker()
    again.restore(state)
    start_s = (last_frame + gap) * dt_s
    again.forget_velocities(start_s)
    assert all(np.allclose(t.velocity_mm_s, 0.0) for t in again.tracks)
    assert all(t.time_s == start_s for t in again.tracks)
    off, events = 0, []
    for i in range(last_frame + gap, last_frame + gap + 15):
        events += again.step(i * dt_s, CORONAL, *_cross_frame(rng, i * dt_s))
        off += _tracking_off(again, rows, i * dt_s)
    codes = [e.code for e in events]
    assert off == 0 and codes.count("track_diverged") == 0
    # Identity argued once, at the first frame (the gap takes in the neighbours), then kept: with the old
    # velocity the later frames lost and re-found devices, 2-3 resets here.
    assert codes.count("identity_reset") == 1
    assert all(t.state == "tracking" for t in again.tracks)  # all five found again within 15 frames


def test_a_coasting_device_is_not_brought_back_by_a_noise_peak():
    tracker, rows = _cross_tracker()
    rng = np.random.default_rng(0)
    for i in range(1, 10):
        tracker.step(i * 0.1, CORONAL, *_cross_frame(rng, i * 0.1))
    uv, scores = _cross_frame(rng, 1.0)
    # Device 0 not detected this frame: it coasts.
    tracker.step(1.0, CORONAL, uv[1:5], scores[1:5])
    assert tracker.tracks[0].state == DeviceState.COASTING
    # Next frame a weak peak (5 % of the reference score, a typical PC noise peak) 1.5 mm from its prediction,
    # and no device: a steady track would take it (a device that dims), a coasting one must not.
    pred = rows @ (tracker.tracks[0].position_mm - np.asarray(CORONAL.position_mm)) + np.array([0.0, 1.5])
    truth = _breathing_cross(1.1)
    uv = np.vstack([truth[1:], pred[None]])
    tracker.step(1.1, CORONAL, uv, np.r_[np.ones(4), 0.05])
    assert tracker.tracks[0].state == DeviceState.COASTING
