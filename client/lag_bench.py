"""Tracking lag: how far the tracked positions run behind the truth at rest and in motion.

``python -m smarttrack.client.bench --only lag [--frames N] [--lag-snr 25] [--lag-mismatch radius-80]``

spheres-stationary, spheres-linear (40 mm/s back and forth) and spheres-rotate (30 deg/s) through the shipped
``spheres`` chain at SNR ``--lag-snr`` (default 25, the issue's condition; the scenarios' own is 40), with the
template mismatch ``--lag-mismatch`` (a key of :data:`smarttrack.simulation.scenarios.MISMATCHES` applied to
each scenario: ``radius-80``, the spheres 20 % smaller than the template, the dearest; default none): the
tracked error (mean, p95), swaps, the longest loss and the delay of the cross-correlation of the tracked
positions with the truth (:func:`smarttrack.pipelines.evaluation.tracking_lag`), in frames and ms. At rest
there is no motion to correlate, and no lag. Each scenario also with the tracker as it was before the adaptive
one (two models, the fixed 0.25 mm measurement noise, the NIS test against the mixture), with the tracker's
single white-noise-acceleration model (400 mm/s^2) and with the paper's fixed model, whose lag the measure
must show.
"""

from __future__ import annotations

DEFAULT_SCENARIOS = ("spheres-stationary", "spheres-linear", "spheres-rotate")
# label -> stage overrides of the spheres chain
TRACKERS = {
    "shipped (IMM)": {},
    "IMM before (2 models, R 0.25)": {
        "tracker": {"meas_std_mm": 0.25, "accel_low_std_mm_s2": 5.0, "accel_mid_std_mm_s2": 0.0, "nis_model": "mixture"}
    },
    "white-noise acceleration": {"tracker": {"model": "white_noise_acceleration"}},
    "paper (fixed noise)": {"tracker": {"model": "paper"}},
}
MOTION = {
    "spheres-stationary": "at rest",
    "spheres-linear": "40 mm/s back and forth",
    "spheres-rotate": "rotation 30 deg/s",
}


def bench_lag(
    scenarios=DEFAULT_SCENARIOS,
    snr: float = 25.0,
    n_frames: int | None = None,
    seed: int = 0,
    mismatch: str | None = None,
    trackers: dict | None = None,
) -> list:
    """One row per scenario and tracker (``trackers``, default :data:`TRACKERS`): error and lag through the
    spheres chain (module docstring); ``mismatch`` a key of ``MISMATCHES`` or None."""
    from smarttrack.pipelines.evaluation import evaluate_lag
    from smarttrack.simulation.scenarios import make_scenario

    from .mismatch_bench import chain_with, evaluate_lines

    rows = []
    for name in scenarios:
        sc = make_scenario(name, n_frames=n_frames, seed=seed, snr=snr, mismatch=mismatch)
        lines = [line for _, line in sc.lines()]
        for label, overrides in (TRACKERS if trackers is None else trackers).items():
            ev, poses, _ = evaluate_lines(sc, lines, chain_with("spheres", overrides))
            lag = evaluate_lag(sc.truth, poses)
            rows.append(_row(name, label, snr, sc, ev, lag, mismatch))
    return rows


def _row(name, label, snr, sc, ev, lag, mismatch=None) -> dict:
    return {
        "scenario": name,
        "tracker": label,
        "motion": MOTION.get(name, ""),
        "snr": snr,
        "mismatch": mismatch or "none",
        "frames": sc.n_frames,
        "mean_mm": ev.mean_mm,
        "p95_mm": ev.p95_mm,
        "frames_lost": ev.frames_lost,
        "identity_swaps": ev.identity_swaps,
        "longest_loss_frames": ev.max_reacquire_frames,
        **{f"lag_{k}" if not k.startswith("lag") else k: v for k, v in lag.as_dict().items()},
    }


def print_lag(rows: list) -> None:
    if not rows:
        return
    print(
        f"\n== tracking lag (configs/spheres.toml, SNR {rows[0]['snr']:g}, mismatch {rows[0]['mismatch']}; "
        "cross-correlation with the truth) =="
    )
    print(
        f"{'scenario':20s} {'motion':24s} {'tracker':30s} {'frames':>6s} {'mean':>6s} {'p95':>6s} {'lost':>4s} "
        f"{'swaps':>5s} {'loss':>4s} {'motion':>7s} {'lag fr':>7s} {'lag ms':>7s} {'corr':>6s}"
    )
    for r in rows:
        print(
            f"{r['scenario']:20s} {r['motion']:24s} {r['tracker']:30s} {r['frames']:6d} {r['mean_mm']:6.3f} "
            f"{r['p95_mm']:6.3f} {r['frames_lost']:4d} {r['identity_swaps']:5d} {r['longest_loss_frames']:4d} "
            f"{r['lag_motion_mm']:7.2f} {r['lag_frames']:7.2f} {r['lag_ms']:7.1f} {r['lag_correlation']:6.3f}"
        )
    print(
        "(mm; loss = longest loss in frames; motion = RMS of the true positions about their mean; "
        "lag > 0: the estimate behind the truth)"
    )
