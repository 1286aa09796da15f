"""The template-mismatch scenarios: each builds, its truth is the simulator's, and it differs from
spheres-stationary in the one property it names (small protocol, truth only: no lines simulated)."""

import numpy as np
import pytest

from smarttrack.forward.devices import make_device
from smarttrack.forward.timing import GAMMA_BAR_HZ_PER_T
from smarttrack.simulation.phantom import FieldModel
from smarttrack.simulation.scenarios import MISMATCH_SNR, MISMATCHES, SCENARIOS, make_scenario
from smarttrack.simulation.sequence import small_header
from smarttrack.simulation.stream import noise_sigma

N_FRAMES = 3


def _build(key, name=None):
    name = name or f"spheres-mismatch-{key}"
    return make_scenario(name, n_frames=N_FRAMES, seed=5, header=small_header(f"mismatch-{key}"))


@pytest.fixture(scope="module")
def reference():
    return _build("none", "spheres-stationary")


@pytest.mark.parametrize("key", sorted(MISMATCHES))
def test_mismatch_scenario_builds_with_a_consistent_truth(key):
    sc = _build(key)
    sim, h = sc.simulator, sc.header
    assert f"spheres-mismatch-{key}" in SCENARIOS and sc.n_devices == 5 and sc.n_frames == N_FRAMES
    assert sc.device.params == make_device("sphere").params  # the tracker is told the nominal sphere
    assert sim.sigma == pytest.approx(noise_sigma(h, MISMATCH_SNR))
    assert [(f.plane, f.frame) for f in sc.truth.frames] == [(0, g) for g in range(N_FRAMES)]
    times = np.array([f.time_s for f in sc.truth.frames])
    np.testing.assert_allclose(times, [sim.frame_time_s(g) for g in range(N_FRAMES)])
    np.testing.assert_allclose(np.stack([f.position_mm for f in sc.truth.frames]), sim.positions_at(times))
    np.testing.assert_allclose(sc.position_at(times), sim.positions_at(times))
    geom = h.planes[0]
    for f in sc.truth.frames:
        np.testing.assert_allclose(f.plane_mm, geom.to_plane_mm(f.position_mm))
        assert np.all(np.abs(f.plane_mm) < np.array(h.fov_mm) / 2 - 10)


@pytest.mark.parametrize("key", sorted(MISMATCHES))
def test_mismatch_scenario_differs_from_stationary_in_its_property_only(key, reference):
    m, sc = MISMATCHES[key], _build(key)
    sim, ref = sc.simulator, reference.simulator
    radius = np.array([t.model.params["radius_mm"] for t in sim.tracks])
    chi = np.array([t.model.params["delta_chi_ppm"] for t in sim.tracks])
    ref_radius = np.array([t.model.params["radius_mm"] for t in ref.tracks])
    ref_chi = np.array([t.model.params["delta_chi_ppm"] for t in ref.tracks])
    np.testing.assert_allclose(radius, ref_radius * m.radius_scale)
    np.testing.assert_allclose(chi, ref_chi * m.chi_scale)
    bg, ref_bg = sim.background, ref.background
    assert bg.offres.f0_hz == (FieldModel().f0_hz if m.f0_hz is None else m.f0_hz)
    grad = np.asarray(bg.offres.gradient_hz_per_mm)
    ref_grad = np.asarray(ref_bg.offres.gradient_hz_per_mm)
    ppm_per_cm = np.linalg.norm(grad) * 10.0 / (GAMMA_BAR_HZ_PER_T * sc.header.field_strength_t * 1e-6)
    if m.gradient_ppm_per_cm is None:
        np.testing.assert_allclose(grad, ref_grad)
    else:  # 1 ppm/cm is 6.4 Hz/mm at 1.5 T, along the default gradient's direction
        assert ppm_per_cm == pytest.approx(m.gradient_ppm_per_cm)
        np.testing.assert_allclose(grad / np.linalg.norm(grad), ref_grad / np.linalg.norm(ref_grad))
    t2 = [e.t2star_ms for e in bg.phantom.ellipsoids]
    assert t2 == ([e.t2star_ms for e in ref_bg.phantom.ellipsoids] if m.t2star_ms is None else [m.t2star_ms] * 3)
    pos = sc.truth.frames[0].position_mm
    ref_pos = reference.truth.frames[0].position_mm
    geom = sc.header.planes[0]
    np.testing.assert_allclose(geom.to_plane_mm(pos), geom.to_plane_mm(ref_pos))  # in plane: the same spheres
    if m.slab_offset_mm is None:
        np.testing.assert_allclose(geom.slice_offset_mm(pos), geom.slice_offset_mm(ref_pos))
    else:
        np.testing.assert_allclose(geom.slice_offset_mm(pos), m.slab_offset_mm)


def test_a_moving_spheres_scenario_takes_a_mismatch_as_a_parameter():
    """``make_scenario(..., mismatch=key)``: spheres-linear with the spheres 20 % smaller, its motion and noise
    the scenario's own; the mismatch scenarios themselves and the needles take none."""
    h = small_header("mismatch-linear")
    ref = make_scenario("spheres-linear", n_frames=N_FRAMES, seed=5, header=h)
    sc = make_scenario("spheres-linear", n_frames=N_FRAMES, seed=5, header=h, mismatch="radius-80")
    radius = [t.model.params["radius_mm"] for t in sc.simulator.tracks]
    np.testing.assert_allclose(radius, [0.8 * t.model.params["radius_mm"] for t in ref.simulator.tracks])
    times = np.linspace(0.0, 2.0, 5)
    np.testing.assert_allclose(sc.position_at(times), ref.position_at(times))
    assert sc.simulator.sigma == ref.simulator.sigma
    with pytest.raises(ValueError, match="unknown mismatch"):
        make_scenario("spheres-linear", n_frames=1, header=h, mismatch="radius-50")
    with pytest.raises(ValueError, match="spheres scenarios"):
        make_scenario("needle-straight", n_frames=1, mismatch="radius-80")
    with pytest.raises(ValueError, match="a mismatch already"):
        make_scenario("spheres-mismatch-chi-70", n_frames=1, header=h, mismatch="radius-80")
