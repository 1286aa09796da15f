import numpy as np
import pytest
from pipelines_helpers import nudft_adjoint, nudft_forward

from smarttrack.pipelines.nufft import AdjointPlan, NufftPoints, PlanPool, nufft_adjoint, nufft_forward
from smarttrack.protocol.trajectory import radial_angles, radial_trajectory


def _random_traj(rng, n):
    return rng.uniform(-0.5, 0.5, size=(n, 2))


def test_nufft_adjoint_vdot_identity():
    rng = np.random.default_rng(0)
    traj = _random_traj(rng, 300)
    x = rng.standard_normal((20, 24)) + 1j * rng.standard_normal((20, 24))
    y = rng.standard_normal(300) + 1j * rng.standard_normal(300)
    lhs = np.vdot(nufft_forward(traj, x, eps=1e-12), y)
    rhs = np.vdot(x, nufft_adjoint(traj, y, (20, 24), eps=1e-12))
    assert abs(lhs - rhs) < 1e-9 * abs(lhs)


def test_nufft_forward_and_adjoint_match_nudft():
    rng = np.random.default_rng(1)
    traj = _random_traj(rng, 200)
    img = rng.standard_normal((16, 12)) + 1j * rng.standard_normal((16, 12))
    data = rng.standard_normal(200) + 1j * rng.standard_normal(200)
    np.testing.assert_allclose(nufft_forward(traj, img, eps=1e-12), nudft_forward(traj, img), atol=1e-9)
    np.testing.assert_allclose(
        nufft_adjoint(traj, data, (16, 12), eps=1e-12), nudft_adjoint(traj, data, (16, 12)), atol=1e-9
    )


def test_adjoint_plan_batch_matches_nudft_in_float32():
    rng = np.random.default_rng(2)
    traj = radial_trajectory(radial_angles(32, 4)[:8], 32)
    data = (rng.standard_normal((3, 8, 32)) + 1j * rng.standard_normal((3, 8, 32))).astype(np.complex64)
    plan = AdjointPlan(traj, (32, 32), n_trans=3, eps=1e-5)
    out = plan(data).copy()
    for t in range(3):
        ref = nudft_adjoint(traj, data[t].astype(np.complex128), (32, 32))
        assert np.abs(out[t] - ref).max() < 1e-4 * np.abs(ref).max()
    # Reuse: a second frame through the same plan.
    np.testing.assert_allclose(plan(2 * data), 2 * out, rtol=1e-5, atol=1e-5 * np.abs(out).max())


def test_adjoint_plan_rejects_bad_input():
    traj = radial_trajectory(radial_angles(16, 4)[:4], 16)
    plan = AdjointPlan(traj, (16, 16), n_trans=2)
    with pytest.raises(ValueError, match="complex64"):
        plan(np.zeros((2, 4, 16), np.complex128))
    with pytest.raises(ValueError, match="n_trans=2"):
        plan(np.zeros((3, 4, 16), np.complex64))
    with pytest.raises(ValueError, match="range"):
        AdjointPlan(traj * 2.1, (16, 16), n_trans=1)  # |k| 1.05: beyond MAX_TRAJ_K
    with pytest.raises(ValueError, match="set_points"):
        AdjointPlan(None, (16, 16), n_trans=2)(np.zeros((2, 4, 16), np.complex64))
    with pytest.raises(ValueError, match="\\(ny, nx\\)"):
        AdjointPlan(traj, (16,), n_trans=1)


def test_adjoint_accepts_k_up_to_one_cycle_per_pixel():
    # A measured traj a little past the grid edge (|k| up to 1.0) is still transformed exactly.
    rng = np.random.default_rng(5)
    traj = rng.uniform(-1.0, 1.0, size=(150, 2))
    data = rng.standard_normal(150) + 1j * rng.standard_normal(150)
    np.testing.assert_allclose(
        nufft_adjoint(traj, data, (12, 10), eps=1e-12), nudft_adjoint(traj, data, (12, 10)), atol=1e-9
    )


def test_adjoint_plan_set_points_re_points_one_plan():
    rng = np.random.default_rng(6)
    angles = radial_angles(32, 4)
    a, b = (NufftPoints(radial_trajectory(angles[s * 8 : (s + 1) * 8], 32)) for s in (0, 1))
    data = (rng.standard_normal((2, 8, 32)) + 1j * rng.standard_normal((2, 8, 32))).astype(np.complex64)
    plan = AdjointPlan(None, (32, 32), n_trans=2, eps=1e-5)
    plan.set_points(a)
    out_a = plan(data).copy()
    plan.set_points(b)
    out_b = plan(data).copy()
    plan.set_points(b)  # the current points: no setpts
    assert plan.setpts_calls == 2 and plan.points is b and plan.points_shape == (8, 32)
    for pts, out in ((a, out_a), (b, out_b)):
        traj = np.stack([pts.x_read, pts.x_phase], axis=-1).astype(np.float64) / (2 * np.pi)
        for t in range(2):
            ref = nudft_adjoint(traj, data[t].reshape(-1).astype(np.complex128), (32, 32))
            assert np.abs(out[t] - ref).max() < 1e-4 * np.abs(ref).max()
    assert np.abs(out_a - out_b).max() > 0.1 * np.abs(out_a).max()  # different points, different images


def test_plan_pool_keeps_a_plan_per_repeating_pattern_and_re_points_the_oldest():
    angles = radial_angles(32, 4)
    points = [NufftPoints(radial_trajectory(angles[s * 8 : (s + 1) * 8], 32)) for s in range(4)]
    pool = PlanPool((32, 32), 2, size=3, eps=1e-5)
    plans = [pool.plan_for(p) for p in points[:3]]
    assert len({id(p) for p in plans}) == 3 and pool.setpts_calls == 3
    assert pool.plan_for(points[1]) is plans[1] and pool.setpts_calls == 3  # its own plan: no setpts
    fourth = pool.plan_for(points[3])  # a new pattern: the least recently used plan (points[0]'s)
    assert fourth is plans[0] and fourth.points is points[3] and len(pool) == 3
    assert pool.plan_for(points[0]) is plans[2]  # points[0] lost its plan; the oldest now is points[2]'s
    assert pool.setpts_calls == 5
    data = np.ones((2, 8, 32), np.complex64)
    np.testing.assert_array_equal(pool.plan_for(points[1])(data), plans[1](data))
