"""Detector efficiency: the shipped chain's per-frame positions against the Cramér-Rao bound, over SNR.

``python -m smarttrack.client.bench --only crlb [--frames N] [--scenarios a,b] [--crlb-snr 10,20,40]
[--crlb-figure FILE]``

For every frame of a simulated scenario and every device: the detector's position is the candidate of
``peak_refinement`` (PC product, peak, 3-point Gaussian fit; ``outputs["candidates_mm"]``, before the tracker;
the chain without its ML stages)
nearest the true mid-frame position (a device with no candidate within :data:`MATCH_MM` counts as missed); its
bound is :func:`smarttrack.pipelines.crlb.position_crlb` at the frame's own spokes and echo centres, with the
chain's template, the simulator's noise sigma and the amplitudes ``a_ec`` of the device's own noise-free
signal fitted to the template at its true position (``StreamSimulator.device_kspace``: the device as the
stream has it, so any template mismatch shows as a ratio above 1, never as a lower bound). The same frames
at every SNR (the simulator's sigma changed, one noise stream per SNR).

Reported per scenario and SNR: ``rms_mm`` (radial RMS error of the detector against the truth),
``bound_mm`` (``sqrt(mean trace(cov))``, the RMS radial bound; ``bound_dephased_mm`` from echoes 2-4 only,
those the white-marker dephasing clears of the background), their ratio, the ratio with each device's mean
error removed (``ratio_sd``; for a moving device its mean over the run), ``floor_mm``: the detector's error on
the same frames without noise (undersampling streaks, the background, the other devices, template
mismatch), and ``noise_mm``: the RMS of noisy minus noise-free estimates, the part noise causes, whose ratio to
the bound (``ratio_noise``) is the detector's statistical efficiency.

The same columns with ``ml_`` are the chain with ``noise_estimation`` and ``ml_refinement`` added
(:mod:`smarttrack.pipelines.ml_refinement`, its defaults) on the same lines, against the same bound;
``ml_predicted_mm`` is the stage's own inverse Fisher (what the tracker can take), ``ml_ms_*`` its time per
frame and per modelled device, next to ``pc_ms_p50`` (phase_correlation in the same run, a yardstick of the
machine's load).
"""

from __future__ import annotations

import numpy as np

DEFAULT_SNRS = (10.0, 15.0, 20.0, 25.0, 40.0, 60.0)
DEFAULT_SCENARIOS = ("spheres-stationary",)
MATCH_MM = 2.0


def _chain_name(scenario: str) -> str:
    return "spheres" if scenario.startswith("spheres") else "needle-45" if scenario == "needle-45" else "needle"


def _device_truth_mm(sc, frame) -> np.ndarray:
    return sc.truth.frame(frame.plane, frame.frame).plane_mm  # (n_devices, 2)


def _frame_index(sc, frame) -> int:
    return frame.frame * sc.simulator.n_planes + frame.plane


def _unit_bounds(sc, pipe, frames, echoes=None) -> dict:
    """``(g, device) -> cov at sigma = 1`` (mm^2) for every frame the chain completed (``echoes``: a subset)."""
    from smarttrack.pipelines import crlb

    h, sim = sc.header, sc.simulator
    templates = pipe.ctx.templates
    sel = list(range(h.n_echoes)) if echoes is None else list(echoes)
    out = {}
    px = np.asarray(h.pixel_mm)
    for frame in frames:
        g = _frame_index(sc, frame)
        angles, centers = frame.angles_rad, frame.centers
        t = np.asarray(templates.spokes(frame.plane, angles, centers), dtype=np.complex128)
        k = crlb.spoke_k_cycles(h.n_samples, angles, centers)
        truth = _device_truth_mm(sc, frame)
        prof, _, _ = sim.frame_lines(g)
        if not np.array_equal(prof[:: h.n_echoes], frame.profiles):
            raise RuntimeError(f"frame {g}: the chain's profiles {frame.profiles} are not the simulator's")
        for i in range(len(sim.tracks)):
            own = sim.device_kspace(g, i)  # (P * E, C, S), TR-major
            own = own.reshape(len(frame.profiles), h.n_echoes, h.n_coils, h.n_samples).transpose(1, 2, 0, 3)
            a = crlb.fit_amplitudes(own, t, k, truth[i] / px)
            b = crlb.bound_from_fisher(crlb.position_fisher_px(t[sel], k[sel], a[sel], 1.0), h.pixel_mm)
            out[(g, i)] = b.cov_mm2
    return out


def _detections(sc, pipe, lines: list | None = None, stage_ms: dict | None = None) -> tuple[dict, list, int]:
    """``(g, device) -> (u, v) error mm`` of the detector, the frames, and the devices missed (``lines``: the
    stream's, when already made; ``stage_ms``: each stage's times are appended to it)."""
    from smarttrack.pipelines.replay import replay_lines

    errs, frames, missed = {}, [], 0
    lines = [line for _, line in sc.lines()] if lines is None else lines
    for frame, res in replay_lines(pipe, sc.header, lines):
        frames.append(frame)
        if stage_ms is not None:
            for name, ms in res.stage_ms.items():
                stage_ms.setdefault(name, []).append(ms)
        cand = frame.outputs.get("candidates_mm")
        for i, p in enumerate(_device_truth_mm(sc, frame)):
            d = np.linalg.norm(cand - p, axis=1) if cand is not None and len(cand) else np.array([np.inf])
            j = int(np.argmin(d))
            if d[j] > MATCH_MM:
                missed += 1
                continue
            errs[(_frame_index(sc, frame), i)] = cand[j] - p
    return errs, frames, missed


def _matched(sc, frame) -> list[int]:
    """Index of the candidate nearest each true device (within :data:`MATCH_MM`)."""
    cand = frame.outputs.get("candidates_mm")
    out = []
    for p in _device_truth_mm(sc, frame):
        if cand is None or not len(cand):
            continue
        d = np.linalg.norm(cand - p, axis=1)
        if d.min() <= MATCH_MM:
            out.append(int(np.argmin(d)))
    return out


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(v**2, axis=1)))) if len(v) else float("nan")


def bench_crlb(
    scenarios=DEFAULT_SCENARIOS, snrs=DEFAULT_SNRS, n_frames: int | None = None, seed: int = 0, **ml_params
) -> list[dict]:
    """One row per scenario and SNR (module docstring); the detector run through the shipped chain
    (``ml_params``: ``ml_refinement``'s parameters, its defaults where left out)."""
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.simulation.scenarios import make_scenario
    from smarttrack.simulation.stream import noise_sigma

    from .bench import ML_STAGES, _chain, ml_chain_insert

    rows = []
    for name in scenarios:
        sc = make_scenario(name, n_frames=n_frames, seed=seed)
        pipe = Pipeline(_chain(_chain_name(name), without=ML_STAGES))  # today's detector: the Gaussian fit
        ml_pipe = Pipeline(_chain(_chain_name(name), without=ML_STAGES, insert=ml_chain_insert(**ml_params)))
        sc.simulator.sigma = 0.0  # the same frames without noise: what the detector does that noise does not
        lines = [line for _, line in sc.lines()]
        clean, frames, _ = _detections(sc, pipe, lines)
        ml_clean, _, _ = _detections(sc, ml_pipe, lines)
        unit = _unit_bounds(sc, pipe, frames)
        unit_dephased = _unit_bounds(sc, pipe, frames, echoes=range(1, sc.header.n_echoes))
        for snr in snrs:
            sc.simulator.sigma = noise_sigma(sc.header, snr)
            sc.simulator.seed = seed + int(snr * 1000)  # a fresh noise stream per SNR, same frames
            lines = [line for _, line in sc.lines()]
            found, _, missed = _detections(sc, pipe, lines)
            stage_ms: dict = {}
            ml_found, ml_frames, ml_missed = _detections(sc, ml_pipe, lines, stage_ms)
            ml_keys = sorted(ml_found)
            ml_err = np.array([ml_found[key] for key in ml_keys]).reshape(-1, 2)
            ml_noise = np.array([ml_found[key] - ml_clean[key] for key in ml_keys if key in ml_clean]).reshape(-1, 2)
            ml_cov = np.array([unit[key] for key in ml_keys]).reshape(-1, 2, 2) * sc.simulator.sigma**2
            ml_bound = float(np.sqrt(np.mean(np.trace(ml_cov, axis1=1, axis2=2))))
            # What the stage itself says: the inverse Fisher it gives the tracker, for the candidates matched.
            predicted = [
                np.trace(f.outputs["candidates_cov_mm2"][j])
                for f in ml_frames
                for j in _matched(sc, f)
                if np.all(np.isfinite(f.outputs["candidates_cov_mm2"][j]))
            ]
            n_model = ml_pipe.ctx.n_devices
            keys = sorted(found)
            err = np.array([found[key] for key in keys]).reshape(-1, 2)
            noise_part = np.array([found[key] - clean[key] for key in keys if key in clean]).reshape(-1, 2)
            devs = np.array([key[1] for key in keys])
            centred = err.copy()
            for i in np.unique(devs):
                centred[devs == i] -= err[devs == i].mean(axis=0)
            sigma2 = sc.simulator.sigma**2
            cov = np.array([unit[key] for key in keys]).reshape(-1, 2, 2) * sigma2
            cov_d = np.array([unit_dephased[key] for key in keys]).reshape(-1, 2, 2) * sigma2
            bound = float(np.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2))))
            bound_d = float(np.sqrt(np.mean(np.trace(cov_d, axis1=1, axis2=2))))
            rows.append(
                {
                    "scenario": name,
                    "snr": float(snr),
                    "sigma": float(sc.simulator.sigma),
                    "detections": len(err),
                    "missed": missed,
                    "rms_mm": _rms(err),
                    "rms_sd_mm": _rms(centred),
                    "floor_mm": _rms(np.array([clean[key] for key in keys if key in clean]).reshape(-1, 2)),
                    "noise_mm": _rms(noise_part),
                    "rms_axis_mm": [float(v) for v in np.sqrt(np.mean(err**2, axis=0))],
                    "bound_mm": bound,
                    "bound_dephased_mm": bound_d,
                    "bound_axis_mm": [float(v) for v in np.sqrt(np.mean(cov[:, [0, 1], [0, 1]], axis=0))],
                    "ratio": _rms(err) / bound,
                    "ratio_sd": _rms(centred) / bound,
                    "ratio_noise": _rms(noise_part) / bound,
                    "ml_detections": len(ml_err),
                    "ml_missed": ml_missed,
                    "ml_rms_mm": _rms(ml_err),
                    "ml_floor_mm": _rms(np.array([ml_clean[key] for key in ml_keys if key in ml_clean]).reshape(-1, 2)),
                    "ml_noise_mm": _rms(ml_noise),
                    "ml_ratio": _rms(ml_err) / ml_bound,
                    "ml_predicted_mm": float(np.sqrt(np.mean(predicted))) if predicted else float("nan"),
                    "ml_ms_p50": float(np.median(stage_ms["ml_refinement"])),
                    "ml_ms_p99": float(np.percentile(stage_ms["ml_refinement"], 99)),
                    "ml_ms_per_device_p50": float(np.median(stage_ms["ml_refinement"])) / n_model,
                    "pc_ms_p50": float(np.median(stage_ms["phase_correlation"])),
                }
            )
    return rows


def bench_interference(name: str = "spheres-stationary", n_frames: int = 8, seed: int = 0) -> list[dict]:
    """What the bound's model leaves out, measured: the ML estimate (:func:`~smarttrack.pipelines.crlb.ml_position`,
    echoes 2-4, started at the truth) on noise-free parts of the frames: the device alone (template mismatch),
    all devices (their mutual interference), the device with the background, and everything. One row each,
    the radial RMS error in mm over devices and frames."""
    from smarttrack.pipelines import crlb
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.simulation.scenarios import make_scenario

    from .bench import _chain

    sc = make_scenario(name, n_frames=n_frames, seed=seed)
    h, sim = sc.header, sc.simulator
    pipe = Pipeline(_chain(_chain_name(name)))
    pipe.configure(h)
    px = np.asarray(h.pixel_mm)
    errs: dict[str, list] = {"device alone": [], "all devices": [], "device + background": [], "everything": []}

    def shaped(x):
        return x.reshape(-1, h.n_echoes, h.n_coils, h.n_samples).transpose(1, 2, 0, 3)[1:]

    for g in range(sim.n_frames):
        plane, rep = sim.frame_of(g)
        prof, _, _ = sim.frame_lines(g)
        angles, centers = crlb.frame_spokes(h, prof[:: h.n_echoes])
        t = np.asarray(pipe.ctx.templates.spokes(plane, angles, centers), dtype=np.complex128)[1:]
        k = crlb.spoke_k_cycles(h.n_samples, angles, centers)[1:]
        data = shaped(sim.frame_kspace(g, None)[3].astype(np.complex128))
        own = [shaped(sim.device_kspace(g, i)) for i in range(len(sim.tracks))]
        devices = sum(own)
        truth = sc.truth.frame(plane, rep).plane_mm
        for i, p in enumerate(truth):
            parts = {
                "device alone": own[i],
                "all devices": devices,
                "device + background": data - devices + own[i],
                "everything": data,
            }
            for label, d in parts.items():
                r = crlb.ml_position(d, t, k, p / px, 1.0, n_iter=20)
                errs[label].append((r - p / px) * px)
    return [
        {"scenario": name, "data": label, "frames": sim.n_frames, "rms_mm": _rms(np.array(v))}
        for label, v in errs.items()
    ]


def print_interference(rows: list[dict]) -> None:
    print("\n== what the bound leaves out: raw k-space ML (echoes 2-4, from the truth), noise-free parts of frames ==")
    for r in rows:
        print(f"{r['scenario']:20s} {r['data']:22s} {r['frames']:3d} frames  rms {r['rms_mm']:.3f} mm")


def print_crlb(rows: list[dict]) -> None:
    print("\n== detector efficiency: per-frame error of the PC peak + Gaussian fit against the Cramér-Rao bound ==")
    print(
        f"{'scenario':20s} {'snr':>4s} {'dets':>5s} {'miss':>4s} {'rms':>6s} {'sd':>6s} {'floor':>6s} "
        f"{'noise':>6s} {'bound':>7s} {'bnd1-3':>7s} {'rms/b':>6s} {'sd/b':>6s} {'noise/b':>7s}"
    )
    for r in rows:
        print(
            f"{r['scenario']:20s} {r['snr']:4.0f} {r['detections']:5d} {r['missed']:4d} {r['rms_mm']:6.3f} "
            f"{r['rms_sd_mm']:6.3f} {r['floor_mm']:6.3f} {r['noise_mm']:6.3f} {r['bound_mm']:7.4f} "
            f"{r['bound_dephased_mm']:7.4f} {r['ratio']:6.2f} {r['ratio_sd']:6.2f} {r['ratio_noise']:7.2f}"
        )
    print(
        "(mm, radial RMS over devices and frames; sd: each device's mean error removed; floor: the same frames "
        "without noise; noise: noisy minus noise-free estimate; bound: sqrt(mean trace CRLB), all echoes; "
        "bnd1-3: echoes 2-4 only)"
    )
    print("\n== ml_refinement (joint ML on k-space, echoes 2-4, |k| >= 0.04) against the same bound ==")
    print(
        f"{'scenario':20s} {'snr':>4s} {'dets':>5s} {'miss':>4s} {'rms':>6s} {'floor':>6s} {'noise':>6s} "
        f"{'pred':>6s} {'rms/b':>6s} {'det/b':>6s} {'ms p50':>7s} {'ms p99':>7s} {'ms/dev':>7s} {'pc ms':>6s}"
    )
    for r in rows:
        print(
            f"{r['scenario']:20s} {r['snr']:4.0f} {r['ml_detections']:5d} {r['ml_missed']:4d} {r['ml_rms_mm']:6.3f} "
            f"{r['ml_floor_mm']:6.3f} {r['ml_noise_mm']:6.3f} {r['ml_predicted_mm']:6.3f} {r['ml_ratio']:6.2f} "
            f"{r['ratio']:6.2f} {r['ml_ms_p50']:7.3f} {r['ml_ms_p99']:7.3f} {r['ml_ms_per_device_p50']:7.3f} "
            f"{r['pc_ms_p50']:6.2f}"
        )
    print(
        "(rms/b: ml_refinement's error over the bound, det/b: today's detector's; pred: the stage's own sd "
        "(inverse Fisher, what the tracker gets); ms: the stage per frame, per device; pc ms: phase_correlation "
        "in the same run, for the machine's load)"
    )


def plot_crlb(rows: list[dict], path: str) -> None:
    """Ratio to the bound against SNR, one line per scenario (needs the ``plots`` extra)."""
    from .plotting import pyplot

    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.5))
    for name in dict.fromkeys(r["scenario"] for r in rows):
        rs = [r for r in rows if r["scenario"] == name]
        snr = [r["snr"] for r in rs]
        ax1.plot(snr, [r["rms_mm"] for r in rs], "o-", label=f"{name} detector")
        ax1.plot(snr, [r["floor_mm"] for r in rs], ":", label=f"{name} detector without noise")
        ax1.plot(snr, [r["bound_mm"] for r in rs], "k--", label=f"{name} CRLB")
        ax2.plot(snr, [r["ratio"] for r in rs], "o-", label=f"{name} rms / bound")
        ax2.plot(snr, [r["ratio_noise"] for r in rs], "s:", label=f"{name} noise part / bound")
    ax1.set(xlabel="SNR (fully sampled echo 1)", ylabel="radial RMS error, mm", yscale="log")
    ax2.set(xlabel="SNR (fully sampled echo 1)", ylabel="error / bound")
    ax2.axhline(1.0, color="k", lw=0.5)
    for ax in (ax1, ax2):
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def bench_ml_cost(
    name: str = "spheres-stationary", n_rep: int = 200, seed: int = 0, compare: dict | None = None
) -> dict:
    """``ml_refinement``'s time on one frame of the paper protocol (its model cached, as for every repeating
    pattern), ``n_rep`` times, interleaved with the compute floor of :mod:`smarttrack.client.bench` (one
    frame's batched finufft execute, 2.2 ms p50 on the idle machine): their ratio is the yardstick on a
    loaded machine. The stage with ``compare``'s parameters (default ``background_echo = -1``: without the
    reference echo's background) runs interleaved too, on the same frame: ``compare_ms_p50``."""
    import time

    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.replay import replay_lines
    from smarttrack.simulation.scenarios import make_scenario

    from .bench import ML_STAGES, _chain, _floor_plan, ml_chain_insert

    compare = {"background_echo": -1} if compare is None else compare
    sc = make_scenario(name, n_frames=4, seed=seed)
    pipe = Pipeline(_chain(_chain_name(name), without=ML_STAGES, insert=ml_chain_insert()))
    frame = [f for f, _ in replay_lines(pipe, sc.header, [line for _, line in sc.lines()])][-1]
    stage = next(s for s in pipe.stages if s.name == "ml_refinement")
    other_pipe = Pipeline(_chain(_chain_name(name), without=ML_STAGES, insert=ml_chain_insert(**compare)))
    other_pipe.configure(sc.header)
    other = next(s for s in other_pipe.stages if s.name == "ml_refinement")
    before = {key: frame.outputs[key] for key in ("candidates", "candidates_mm", "candidates_cov_mm2")}
    plan, data = _floor_plan(pipe, sc.header)
    ml_ms, other_ms, floor_ms = [], [], []
    for _ in range(n_rep):
        frame.outputs.update(before)
        t0 = time.perf_counter()
        stage.process(frame, pipe.ctx)
        t1 = time.perf_counter()
        plan(data)
        t2 = time.perf_counter()
        frame.outputs.update(before)
        t3 = time.perf_counter()
        other.process(frame, other_pipe.ctx)
        t4 = time.perf_counter()
        ml_ms.append((t1 - t0) * 1e3)
        floor_ms.append((t2 - t1) * 1e3)
        other_ms.append((t4 - t3) * 1e3)
    frame.outputs.update(before)
    n_dev = pipe.ctx.n_devices
    return {
        "scenario": name,
        "devices": n_dev,
        "ml_ms_p50": float(np.median(ml_ms)),
        "ml_ms_min": float(np.min(ml_ms)),
        "ml_ms_per_device_p50": float(np.median(ml_ms)) / n_dev,
        "compare": compare,
        "compare_ms_p50": float(np.median(other_ms)),
        "compare_ms_min": float(np.min(other_ms)),
        "floor_ms_p50": float(np.median(floor_ms)),
        "floor_ms_min": float(np.min(floor_ms)),
        "ratio_to_floor_p50": float(np.median(np.array(ml_ms) / np.array(floor_ms))),
    }


def print_ml_cost(r: dict) -> None:
    print(f"\n== ml_refinement cost, one frame of {r['scenario']} ({r['devices']} devices), model cached ==")
    print(
        f"stage p50 {r['ml_ms_p50']:.3f} ms (min {r['ml_ms_min']:.3f}), {r['ml_ms_per_device_p50']:.3f} ms per "
        f"device; compute floor p50 {r['floor_ms_p50']:.3f} ms (min {r['floor_ms_min']:.3f}); stage / floor "
        f"{r['ratio_to_floor_p50']:.2f} (idle floor 2.2 ms: {2.2 * r['ratio_to_floor_p50'] / r['devices']:.3f} ms "
        "per device)"
    )
    print(
        f"the stage with {r['compare']} beside it: p50 {r['compare_ms_p50']:.3f} ms (min {r['compare_ms_min']:.3f}); "
        f"difference p50 {r['ml_ms_p50'] - r['compare_ms_p50']:+.3f} ms, "
        f"min {r['ml_ms_min'] - r['compare_ms_min']:+.3f} ms"
    )


# -- the ML refinement's noise-free floor, decomposed ----------------------------------------------------------

FLOOR_ROWS = (
    ("everything", "chain"),
    ("devices only", "chain"),
    ("device alone", "chain"),
    ("device alone", "chain physics, exact"),
    ("device alone", "simulator, slab centre"),
    ("device alone", "simulator, own slice offset"),
    ("device alone", "simulator, on resonance"),
    ("device alone", "own signal"),
    ("devices only", "simulator, slab centre"),
    ("everything", "simulator, slab centre"),
    ("devices only", "own signal"),
    ("everything", "own signal"),
)
"""The (data, template) pairs of :func:`bench_ml_floor`, in its order."""


def _to_working(ctx, h, raw: np.ndarray) -> np.ndarray:
    """A frame's forward-order lines ``(P * E, C, S)`` (TR-major, as ``StreamSimulator.frame_kspace``) as the
    chain's working k-space ``(E, C, P, n)`` complex64 (the readout reversal undone, the chain's per-readout
    transforms, the oversampling crop, applied)."""
    x = raw.reshape(-1, h.n_echoes, raw.shape[1], h.n_samples).transpose(1, 2, 0, 3)
    return np.ascontiguousarray(ctx.transform_samples(np.ascontiguousarray(x, dtype=np.complex64)))


def _clean(kspace: np.ndarray, beta: np.ndarray, used: list[int], reference: int) -> np.ndarray:
    """Working k-space ``(E, C, P, n)`` with ``beta`` ``(len(used), C)`` times echo ``reference`` taken from the
    echoes ``used`` (what ``ml_refinement``'s ``background_echo`` does to a frame, with its scales)."""
    out = kspace.copy()
    out[used] = kspace[used] - beta[:, :, None, None] * kspace[reference][None]
    return out


def _template_simulator(sc, models: list, offsets_mm: np.ndarray, on_resonance: bool = False):
    """A simulator of ``sc``'s header, background and lattice with device ``i`` (``models[i]``) at the plane
    centre, ``offsets_mm[i]`` along the slice normal: its noise-free device signals over the coil are
    templates as the simulator makes them (closed-form field, the stream's lattice and background;
    ``on_resonance``: without the background's B0 offset and gradient)."""
    import dataclasses

    from smarttrack.simulation.motion import RigidMotion
    from smarttrack.simulation.phantom import FieldModel
    from smarttrack.simulation.stream import DeviceTrack, StreamSimulator

    sim = sc.simulator
    geom = sc.header.planes[0]
    centre = np.asarray(geom.position_mm, dtype=np.float64)
    normal = np.asarray(geom.slice_dir, dtype=np.float64)

    def at(z: float):
        p = centre + z * normal
        return lambda t: np.broadcast_to(p, (np.size(t), 3)).copy()

    tracks = [DeviceTrack(m, at(float(z))) for m, z in zip(models, offsets_mm, strict=True)]
    background = sim.background
    if on_resonance:
        background = dataclasses.replace(background, offres=FieldModel(0.0, (0.0, 0.0, 0.0)))
    return StreamSimulator(
        sc.header,
        background,
        tracks,
        RigidMotion.stationary(),
        n_frames=sim.n_frames,
        snr=None,
        grid=sim.grid,
        slice_step_mm=sim.slice_step_mm,
        lattice_phase=sim.lattice_phase,
        eps=sim.eps,
    )


def bench_ml_floor(
    name: str = "spheres-stationary", n_frames: int = 16, seed: int = 0, template: dict | None = None, **ml_params
) -> dict:
    """``ml_refinement``'s noise-free floor split by what the data hold and what template the fit uses.

    Every noise-free frame of ``name`` goes through the chain with ``noise_estimation`` and without the ML
    stage; ``ml_refinement`` (``ml_params``: its parameters, its defaults where left out) then runs on that
    frame from its PC candidates, as in the chain, on a working k-space made of parts of the simulator's
    signal (``StreamSimulator.device_kspace``; the background is the frame less its devices):
    ``everything``, ``devices only`` (the background removed) or ``device alone`` (device ``i``'s own
    signal; only device ``i`` is scored). With ``background_echo`` the reference echo's scales are fitted
    on the whole frame and each part loses its own share (the cleaning is linear, so the parts add up). The
    template is the chain's (its angular table interpolated at the frame's spokes), the same physics computed
    exactly at the spokes (``chain physics, exact``: ``forward.templates.template_kspace`` with the
    provider's default settings), or one the simulator makes (:func:`_template_simulator`): the nominal device at
    the plane centre in the slab centre or at each device's own slice offset, or each device's ``own signal``
    shifted to the centre (the data's exact shape: no template mismatch left). ``template``: keys of the
    chain's ``[template]`` table replaced (its spin grid, T2*: built and cached when new).

    Returns ``{"rows": [...], "parts": {...}}``: one row per :data:`FLOOR_ROWS` entry (radial RMS error
    ``rms_mm`` over devices and frames, ``bias_mm`` the RMS over devices of each one's mean error, and the
    error vectors ``errors`` (n, 2) mm in device-major order); ``parts`` the RMS of the differences that
    isolate each cause, mm: ``background`` (everything less devices only), ``other devices`` (devices only
    less device alone), ``template`` (device alone, the chain's template less the device's own signal),
    ``template table interpolation`` (the chain's template less its physics exact at the spokes),
    ``template field and lattice`` (that exact template less the simulator's nominal device on resonance),
    ``background off-resonance`` (the simulator's nominal device on resonance less with the stream's B0
    offset and gradient), ``devices unlike the template`` (the simulator's nominal device at each one's slice
    offset less its own signal), ``slice offset`` (the nominal device at the slab centre less at the device's
    own offset).
    """
    from smarttrack.pipelines import crlb
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.patterns import Pattern
    from smarttrack.pipelines.replay import replay_lines
    from smarttrack.simulation.scenarios import make_scenario

    from .bench import ML_STAGES, _chain, ml_chain_insert

    sc = make_scenario(name, n_frames=n_frames, seed=seed)
    h, sim = sc.header, sc.simulator
    sim.sigma = 0.0
    chain = _chain_name(name)
    noise_only = {"readout_oversampling": ml_chain_insert()["readout_oversampling"]}
    pc_pipe = Pipeline(_chain(chain, without=ML_STAGES, insert=noise_only, template=template))
    ml_pipe = Pipeline(_chain(chain, without=ML_STAGES, insert=ml_chain_insert(**ml_params), template=template))
    ml_pipe.configure(h)
    ml_stage = next(s for s in ml_pipe.stages if s.name == "ml_refinement")
    bg_echo = ml_stage.params.background_echo
    # The stage that fits: the same, its data cleaned here (part by part) when it would clean them itself.
    fit_pipe = Pipeline(
        _chain(
            chain, without=ML_STAGES, insert=ml_chain_insert(**{**ml_params, "background_echo": -1}), template=template
        )
    )
    fit_pipe.configure(h)
    stage = next(s for s in fit_pipe.stages if s.name == "ml_refinement")
    used = [e for e in (stage.params.echoes or range(h.n_echoes)) if e != bg_echo]
    frames = [f for f, _ in replay_lines(pc_pipe, h, [line for _, line in sc.lines()])]
    ctx = pc_pipe.ctx
    n_dev = len(sim.tracks)
    geom = h.planes[0]
    z_true = (sim.positions_at(np.zeros(1))[0] - np.asarray(geom.position_mm)) @ np.asarray(geom.slice_dir)
    from smarttrack.forward.templates import DevicePerturbation, template_kspace

    exact = template_kspace(DevicePerturbation(sc.device, h, 0))  # (E, n_profiles, S) raw, forward order
    sims = {
        "simulator, slab centre": _template_simulator(sc, [sc.device], np.zeros(1)),
        "simulator, own slice offset": _template_simulator(sc, [sc.device] * n_dev, z_true),
        "simulator, on resonance": _template_simulator(sc, [sc.device], np.zeros(1), on_resonance=True),
    }
    errs: dict[tuple[str, str], list] = {row: [[] for _ in range(n_dev)] for row in FLOOR_ROWS}
    px = np.asarray(h.pixel_mm)
    for frame in frames:
        g = _frame_index(sc, frame)
        truth = _device_truth_mm(sc, frame)
        prof, _, t_line = sim.frame_lines(g)
        own_raw = [sim.device_kspace(g, i) for i in range(n_dev)]
        full = _to_working(ctx, h, sim.frame_kspace(g, None)[3])
        own = [_to_working(ctx, h, d) for d in own_raw]
        if bg_echo >= 0:
            # The stage's own scales on the whole frame (fitted with the devices at the PC peaks), then each part
            # loses its share: the cleaning is linear.
            trial = frame.__class__(**{**frame.__dict__, "outputs": {**frame.outputs, "kspace": full}})
            ml_stage.process(trial, ml_pipe.ctx)
            beta = trial.outputs["ml_background_scale"]
            full, own = _clean(full, beta, used, bg_echo), [_clean(x, beta, used, bg_echo) for x in own]
        data = {"everything": full, "devices only": sum(own)}
        angles, centers = crlb.frame_spokes(h, prof[:: h.n_echoes])
        k_raw = crlb.spoke_k_cycles(h.n_samples, angles, centers)  # (E, P, S, 2)
        spokes = exact[:, prof[:: h.n_echoes]].transpose(1, 0, 2).reshape(-1, 1, h.n_samples)  # TR-major lines
        templates: dict[str, list] = {
            "chain": [frame.outputs["pc_template"]] * n_dev,
            "chain physics, exact": [_to_working(ctx, h, spokes)[:, 0]] * n_dev,
        }
        for label, tsim in sims.items():
            tl = []
            for i in range(n_dev):
                j = min(i, len(tsim.tracks) - 1)
                coil = tsim.background.coils.at(tsim.positions_at(t_line[:1])[0, j])  # (C,)
                tl.append(_to_working(ctx, h, tsim.device_kspace(g, j)[:, :1] / coil[0])[:, 0])  # unit coil
            templates[label] = tl
        tl = []
        for i in range(n_dev):
            coil = sim.background.coils.at(sim.positions_at(t_line[:1])[0, i])
            sig = (own_raw[i][:, 0] / coil[0]).reshape(-1, h.n_echoes, h.n_samples).transpose(1, 0, 2)
            sig = sig * np.exp(2j * np.pi * (k_raw @ (truth[i] / px)))  # (E, P, S) back to the FOV centre
            tl.append(_to_working(ctx, h, sig.transpose(1, 0, 2).reshape(-1, 1, h.n_samples))[:, 0])
        templates["own signal"] = tl
        saved = dict(frame.outputs)
        pattern = saved["pattern"]
        for d_label, t_label in FLOOR_ROWS:
            for i in range(n_dev):
                frame.outputs.clear()
                frame.outputs.update(saved)
                frame.outputs["kspace"] = own[i] if d_label == "device alone" else data[d_label]
                if t_label != "chain":
                    frame.outputs["pc_template"] = templates[t_label][i].astype(np.complex64)
                    # a pattern of its own: the stage keeps its likelihood model with the pattern
                    frame.outputs["pattern"] = Pattern(
                        pattern.key, pattern.angles_rad, pattern.centers, pattern.tr_index, pattern.n_samples, h.tr_ms
                    )
                stage.process(frame, fit_pipe.ctx)
                cand = frame.outputs["candidates_mm"]
                errs[(d_label, t_label)][i].append(
                    cand[int(np.argmin(np.linalg.norm(cand - truth[i], axis=1)))] - truth[i]
                )
        frame.outputs.clear()
        frame.outputs.update(saved)
    vec = {row: np.concatenate([np.reshape(v, (-1, 2)) for v in per]) for row, per in errs.items()}
    rows = [
        {
            "scenario": name,
            "data": d,
            "template": t,
            "frames": len(frames),
            "rms_mm": _rms(vec[(d, t)]),
            "bias_mm": _rms(np.array([np.mean(v, axis=0) for v in errs[(d, t)]])),
            "errors": vec[(d, t)],
        }
        for d, t in FLOOR_ROWS
    ]

    def part(a: tuple[str, str], b: tuple[str, str]) -> float:
        return _rms(vec[a] - vec[b])

    alone = "device alone"
    parts = {
        "background": part(("everything", "chain"), ("devices only", "chain")),
        "other devices": part(("devices only", "chain"), (alone, "chain")),
        "template": _rms(vec[(alone, "chain")] - vec[(alone, "own signal")]),
        "template table interpolation": part((alone, "chain"), (alone, "chain physics, exact")),
        "template field and lattice": part((alone, "chain physics, exact"), (alone, "simulator, on resonance")),
        "background off-resonance": part((alone, "simulator, on resonance"), (alone, "simulator, slab centre")),
        "devices unlike the template": part((alone, "simulator, own slice offset"), (alone, "own signal")),
        "slice offset": part((alone, "simulator, slab centre"), (alone, "simulator, own slice offset")),
    }
    return {"rows": rows, "parts": parts, "background_echo": bg_echo}


def print_ml_floor(result: dict) -> None:
    rows = result["rows"]
    print(
        f"\n== ml_refinement's noise-free floor ({rows[0]['scenario']}, {rows[0]['frames']} frames, from the PC "
        f"peaks; background_echo {result['background_echo']}): parts of the frame against templates =="
    )
    print(f"{'data':14s} {'template':28s} {'rms mm':>7s} {'bias mm':>8s}")
    for r in rows:
        print(f"{r['data']:14s} {r['template']:28s} {r['rms_mm']:7.4f} {r['bias_mm']:8.4f}")
    print("parts (rms of the differences, mm): " + ", ".join(f"{k} {v:.4f}" for k, v in result["parts"].items()))
