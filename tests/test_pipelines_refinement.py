import numpy as np
import pytest
from pipelines_helpers import BlobTemplate

from smarttrack.pipelines.correlation import coil_combine_sos, echo_product, phase_correlate
from smarttrack.pipelines.density import pipe_menon_dcf
from smarttrack.pipelines.nufft import AdjointPlan
from smarttrack.pipelines.peaks import find_candidates, refine_peak
from smarttrack.pipelines.refinement import StencilPhasors, refine_with_cancellation
from smarttrack.protocol.trajectory import radial_trajectory
from smarttrack.simulation.sequence import small_header


def test_cancellation_removes_the_peak_shifts_devices_cause_each_other():
    header = small_header()
    template = BlobTemplate(header, seed=2)
    p = header.profiles_per_frame
    traj = radial_trajectory(np.asarray(header.angles_rad)[:p], 64)  # one frame, oversampling removed
    tmpl = np.stack([template.echo_kspace(e, traj) for e in range(header.n_echoes)]).astype(np.complex64)
    truth = np.array([[-12.3, -11.6], [11.8, -12.2], [0.4, 0.3], [-11.7, 12.4], [12.2, 11.9]])
    rng = np.random.default_rng(9)
    data = sum(np.stack([template.echo_kspace(e, traj, d) for e in range(header.n_echoes)]) for d in truth)
    data = np.stack([data, (0.6 - 0.3j) * data], axis=1)  # two coils
    data = (data + 0.01 * np.abs(data).mean() * rng.standard_normal(data.shape)).astype(np.complex64)
    weights = pipe_menon_dcf(traj, (64, 64))
    plan = AdjointPlan(traj, (64, 64), n_trans=data.shape[0] * data.shape[1], eps=1e-5)
    m = phase_correlate(data, tmpl) * weights
    pc = echo_product(coil_combine_sos(plan(m.reshape(8, -1)).reshape(4, 2, 64, 64), axis=1))
    cands = refine_peak(pc, find_candidates(pc, n_max=5))
    plain = np.stack([cands.cols - 32, cands.rows - 32], axis=-1)
    order = np.argmin(np.linalg.norm(plain[:, None] - truth[None], axis=-1), axis=1)
    assert sorted(order) == list(range(5))
    plain_err = np.linalg.norm(plain - truth[order], axis=-1)
    refined = refine_with_cancellation(
        data.reshape(4, 2, -1), tmpl.reshape(4, -1), weights.reshape(-1), StencilPhasors(traj), plain, n_iter=3
    )
    err = np.linalg.norm(refined - truth[order], axis=-1)
    assert plain_err.max() > 0.1  # the interference is real ...
    assert err.max() < 0.05  # ... and cancelled (pixels)


def test_refine_with_cancellation_checks_shapes():
    traj = np.zeros((10, 2))
    with pytest.raises(ValueError, match="same samples"):
        refine_with_cancellation(
            np.zeros((2, 1, 10), np.complex64),
            np.zeros((2, 9), np.complex64),
            np.ones(10, np.float32),
            StencilPhasors(traj),
            np.zeros((1, 2)),
        )
