"""Exact references for the pipelines tests: a brute-force NUDFT and small synthetic objects."""

from __future__ import annotations

import numpy as np


def nudft_forward(traj: np.ndarray, image: np.ndarray) -> np.ndarray:
    """``s(k) = sum_r image(r) exp(-2 pi i k . r)``, r in pixels from the FOV centre (protocol convention)."""
    ny, nx = image.shape
    y, x = np.mgrid[:ny, :nx]
    x = (x - nx // 2).ravel()
    y = (y - ny // 2).ravel()
    k = traj.reshape(-1, 2)
    phase = np.exp(-2j * np.pi * (np.outer(k[:, 0], x) + np.outer(k[:, 1], y)))
    return (phase @ image.ravel()).reshape(traj.shape[:-1])


def nudft_adjoint(traj: np.ndarray, data: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``a(r) = sum_j data_j exp(+2 pi i k_j . r)`` on the (ny, nx) grid."""
    ny, nx = shape
    y, x = np.mgrid[:ny, :nx]
    x = (x - nx // 2).ravel()
    y = (y - ny // 2).ravel()
    k = traj.reshape(-1, 2)
    phase = np.exp(2j * np.pi * (np.outer(x, k[:, 0]) + np.outer(y, k[:, 1])))
    return (phase @ data.ravel()).reshape(shape)


def gaussian_blobs(
    shape: tuple[int, int], centres_px: np.ndarray, sigma_px: float, amplitudes: np.ndarray | None = None
) -> np.ndarray:
    """Sum of Gaussian blobs at ``centres_px: (n, 2)`` (x_read, y_phase) pixels from the FOV centre."""
    ny, nx = shape
    y, x = np.mgrid[:ny, :nx]
    x = x - nx // 2
    y = y - ny // 2
    amplitudes = np.ones(len(centres_px)) if amplitudes is None else amplitudes
    img = np.zeros(shape)
    for (cx, cy), a in zip(centres_px, amplitudes, strict=True):
        img += a * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma_px**2))
    return img


def blob_kspace(
    traj: np.ndarray, centres_px: np.ndarray, sigma_px: float, amplitudes: np.ndarray | None = None
) -> np.ndarray:
    """Analytic (continuous) spectrum of :func:`gaussian_blobs` at ``traj`` (exact for sigma >= 1 px)."""
    k = np.asarray(traj, dtype=np.float64)
    amplitudes = np.ones(len(centres_px)) if amplitudes is None else amplitudes
    env = 2 * np.pi * sigma_px**2 * np.exp(-2 * np.pi**2 * sigma_px**2 * (k[..., 0] ** 2 + k[..., 1] ** 2))
    out = np.zeros(k.shape[:-1], dtype=np.complex128)
    for (cx, cy), a in zip(centres_px, amplitudes, strict=True):
        out += a * env * np.exp(-2j * np.pi * (k[..., 0] * cx + k[..., 1] * cy))
    return out


def spoke_k(header, angles_rad: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Raw forward-order k ``(n_echoes, P, n_samples, 2)`` of spokes with per-line centres ``(n_echoes, P)``."""
    angles = np.asarray(angles_rad, dtype=np.float64)
    s = np.arange(header.n_samples, dtype=np.float64)
    r = (s[None, None, :] - np.asarray(centers, dtype=np.float64)[:, :, None]) / header.n_samples
    return np.stack([r * np.cos(angles)[None, :, None], r * np.sin(angles)[None, :, None]], axis=-1)


def blob_frame_spokes(header, template, segment: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``segment``'s raw spokes of echoes 2-4 at the header's centres and ``template`` at them: centres
    ``(n_echoes, P)``, k ``(3, P, S, 2)``, template ``(3, P, S)``."""
    from smarttrack.pipelines import crlb
    from smarttrack.simulation.sequence import frame_profiles

    angles, centers = crlb.frame_spokes(header, frame_profiles(header, segment))
    k = spoke_k(header, angles, centers)[1:]
    return centers, k, np.stack([template.echo_kspace(e + 1, k[e]) for e in range(3)])


class BlobTemplate:
    """A TemplateProvider of an analytic 'device': per echo a few blobs of random complex amplitude (a
    compact, echo-dependent artefact) at the FOV centre, exact at any spoke (its continuous spectrum)."""

    def __init__(self, header, seed: int = 0, sigma_px: float = 1.2, n_planes: int | None = None):
        rng = np.random.default_rng(seed)
        self.header = header
        self.n_planes = len(header.planes) if n_planes is None else n_planes
        self.sigma_px = sigma_px
        self.blobs = [
            (rng.uniform(-2.0, 2.0, size=(4, 2)), rng.standard_normal(4) + 1j * rng.standard_normal(4))
            for _ in range(header.n_echoes)
        ]
        self.calls = 0

    def echo_kspace(self, echo: int, traj: np.ndarray, offset_px=(0.0, 0.0)) -> np.ndarray:
        centres, amps = self.blobs[echo]
        return blob_kspace(traj, centres + np.asarray(offset_px), self.sigma_px, amps)

    def spokes(self, plane: int, angles_rad: np.ndarray, centers: np.ndarray) -> np.ndarray:
        self.calls += 1
        k = spoke_k(self.header, angles_rad, centers)
        return np.stack([self.echo_kspace(e, k[e]) for e in range(self.header.n_echoes)]).astype(np.complex64)


class ForecastTemplates:
    """A TemplateProvider that runs FORECAST (forward.templates' model) exactly at the requested spokes.

    Slow (a FORECAST evaluation per call) but exact: the reference the angular-table provider is checked
    against, and a template for off-table spokes (measured traj, off-centre echoes) in tests. Sample
    times follow each line's own centre: ``TE +- (s - c) dwell``, so k = 0 is sampled at TE.
    """

    def __init__(self, device, header, grid=None, t2star_ms: float | None = 30.0, eps: float = 1e-6):
        from smarttrack.forward.spins import SimulationGrid

        self.device = device
        self.header = header
        self.n_planes = len(header.planes)
        self.grid = grid or SimulationGrid()
        self.t2star_ms = t2star_ms
        self.eps = eps
        self._spins = {}
        self.calls = 0

    def _spins_of(self, plane: int):
        from smarttrack.forward.spins import device_spins

        if plane not in self._spins:
            self._spins[plane] = device_spins(self.device, self.header, plane, self.grid)
        return self._spins[plane]

    def spokes(self, plane: int, angles_rad: np.ndarray, centers: np.ndarray) -> np.ndarray:
        from smarttrack.forward.forecast import forecast_echo, separable_background_echo
        from smarttrack.forward.timing import white_marker_kz_rad_per_mm

        self.calls += 1
        h = self.header
        spins = self._spins_of(plane)
        keep = (spins.fraction < 1).ravel()
        pos = spins.positions_px().reshape(-1, 2)[keep]
        z = np.broadcast_to(spins.z_mm, spins.shape).ravel()[keep]
        w = (spins.weight * (1.0 - spins.fraction)).ravel()[keep]
        f = spins.offres_hz.ravel()[keep]
        n_u, n_v, n_w = spins.shape
        step = (spins.u_px[1] - spins.u_px[0], spins.v_px[1] - spins.v_px[0])
        kz = white_marker_kz_rad_per_mm(h)
        k_all = spoke_k(h, angles_rad, centers)
        s = np.arange(h.n_samples, dtype=np.float64)
        out = np.empty((h.n_echoes, len(angles_rad), h.n_samples), np.complex64)
        for e in range(h.n_echoes):
            sign = -1.0 if h.is_echo_reversed(e) else 1.0
            t = h.te_ms[e] * 1e-3 + sign * (s[None, :] - np.asarray(centers)[e][:, None]) * h.sample_time_us * 1e-6
            with_device = forecast_echo(w, pos, z, f, k_all[e], t, kz[e], eps=self.eps)
            background = separable_background_echo(
                np.full((n_u, n_v), spins.weight),
                step,
                (spins.u_px[0], spins.v_px[0]),
                np.ones(n_w),
                spins.z_mm,
                k_all[e],
                t,
                kz[e],
                eps=self.eps,
            )
            decay = np.exp(-t / (self.t2star_ms * 1e-3)) if self.t2star_ms is not None else 1.0
            out[e] = (with_device - background) * decay
        return out


def table_sampling(header):
    """The simulator's sampling: frame ``r`` holds profiles ``(r % acceleration) * P ...`` of the header table,
    each echo at its header centre, acquired in profile order."""
    from smarttrack.pipelines.frame import header_spokes

    p = header.profiles_per_frame

    def sampling(r: int):
        profiles = np.arange((r % header.acceleration) * p, (r % header.acceleration + 1) * p)
        return (profiles, *header_spokes(header, profiles), np.arange(p))

    return sampling


def golden_angle_sampling(header, centers=None):
    """Golden-angle spokes (111.246 deg steps), a new pattern every frame, numbered in acquisition order."""
    p = header.profiles_per_frame
    golden = np.pi * (3 - np.sqrt(5))  # 111.246 deg: the angle that never repeats
    centers = np.array([header.echo_center(e) for e in range(header.n_echoes)]) if centers is None else centers

    def sampling(r: int):
        idx = r * p + np.arange(p)
        angles = np.mod(idx * golden, 2 * np.pi)
        return idx % header.n_profiles, angles, np.repeat(np.asarray(centers, float)[:, None], p, axis=1), np.arange(p)

    return sampling


def synthetic_frames(
    header,
    template: BlobTemplate,
    positions_px,
    n_frames: int,
    noise: float = 0.02,
    seed: int = 1,
    plane: int = 0,
    sampling=None,
):
    """Frames of devices that move: ``positions_px(t_s) -> (n_devices, 2)`` (x_read, y_phase) px.

    Each profile sees the devices where they are at its own acquisition time (TR per profile); echo 0 also
    holds a smooth 'anatomy'. ``sampling(r) -> (profiles (P,), angles_rad (P,), centers (n_echoes, P),
    tr_index (P,))`` gives frame ``r``'s spokes (default :func:`table_sampling`); profiles come ascending,
    the data at the raw forward k of each line, reversed echoes stored reversed, as acquired. Yields
    ``(Frame, truth_px)`` with the truth at the frame's mid-time.
    """
    from smarttrack.pipelines.frame import Frame

    sampling = sampling or table_sampling(header)
    rng = np.random.default_rng(seed)
    tr_s = header.tr_ms / 1000
    coil = np.exp(1j * np.linspace(0, 2, header.n_coils)) * np.linspace(1, 0.6, header.n_coils)
    _, angles0, centers0, _ = sampling(0)
    k0 = spoke_k(header, angles0, centers0)
    scale = np.mean([np.abs(template.echo_kspace(e, k0[e])).mean() for e in range(header.n_echoes)])
    first_tr = 0
    for r in range(n_frames):
        profiles, angles, centers, tr_index = sampling(r)
        order = np.argsort(profiles)
        profiles, angles, centers, tr_index = profiles[order], angles[order], centers[:, order], tr_index[order]
        p = profiles.size
        rev = np.array([[header.is_echo_reversed(e)] * p for e in range(header.n_echoes)])
        traj = spoke_k(header, angles, centers)
        k = np.zeros((header.n_echoes, header.n_coils, p, header.n_samples), np.complex128)
        for j in range(p):
            t = (first_tr + tr_index[j]) * tr_s
            for e in range(header.n_echoes):
                s = sum(template.echo_kspace(e, traj[e, j], d) for d in positions_px(t))
                if e == 0:
                    s = s + 3 * blob_kspace(traj[e, j], np.array([[4.0, -3.0]]), 6.0)
                k[e, :, j] = coil[:, None] * s[None, :]
        k += noise * scale * (rng.standard_normal(k.shape) + 1j * rng.standard_normal(k.shape))
        for e in range(header.n_echoes):
            if header.is_echo_reversed(e):
                k[e] = k[e, ..., ::-1]
        t_mid = (first_tr + 0.5 * (tr_index.min() + tr_index.max())) * tr_s
        first_tr += header.profiles_per_frame
        frame = Frame(
            header=header,
            frame=r,
            plane=plane,
            profiles=profiles,
            kspace=k.astype(np.complex64),
            reversed=rev,
            received=np.ones((header.n_echoes, p), bool),
            angles_rad=angles,
            centers=centers,
            tr_index=tr_index,
            time_s=t_mid,
            first_line_ns=0,
            last_line_ns=0,
        )
        yield frame, np.asarray(positions_px(t_mid))


def frame_lines(frame, numbering=None, with_traj: bool = False, tick_us: float = 100.0, first_tr: int = 0):
    """The ReadoutLines a scanner would send for ``frame``, in acquisition order (TR by TR, echo by echo).

    ``numbering``: profile number -> the number the lines carry (e.g. the angular index); ``with_traj``:
    every line carries its forward k (flipped on reversed lines, as acquired); stamps at ``tick_us``
    count TRs from ``first_tr``.
    """
    from smarttrack.protocol.messages import AcqFlag, EncodingIdx, ReadoutLine, flags_of

    h = frame.header
    geometry = h.planes[frame.plane]
    k = spoke_k(h, frame.angles_rad, frame.centers).astype(np.float32) if with_traj else None
    order = np.argsort(frame.tr_index, kind="stable")
    out = []
    for n, j in enumerate(order):
        for e in range(h.n_echoes):
            rev = bool(frame.reversed[e, j])
            flags = flags_of(AcqFlag.IS_REVERSE) if rev else 0
            if n == len(order) - 1 and e == h.n_echoes - 1:
                flags |= flags_of(AcqFlag.LAST_IN_REPETITION)
            profile = int(frame.profiles[j]) if numbering is None else int(numbering[frame.profiles[j]])
            t_ms = (first_tr + frame.tr_index[j]) * h.tr_ms + h.te_ms[e]
            traj = None if k is None else np.ascontiguousarray(k[e, j, ::-1] if rev else k[e, j])
            out.append(
                ReadoutLine(
                    measurement_uid=h.measurement_uid,
                    scan_counter=len(out),
                    acquisition_time_stamp=int(round(t_ms * 1000 / tick_us)),
                    sent_ns=0,
                    flags=flags,
                    idx=EncodingIdx(profile, e, frame.frame, frame.plane),
                    data=frame.kspace[e, :, j],
                    center_sample=h.readout_center,
                    read_dir=geometry.read_dir,
                    phase_dir=geometry.phase_dir,
                    slice_dir=geometry.slice_dir,
                    sample_time_us=h.sample_time_us,
                    traj=traj,
                )
            )
    return out


def golden_angle_speed(
    n_frames: int = 144,
    methods=("auto", "pipe_menon"),
    passes: int = 3,
    scenario: str = "spheres-stationary",
    golden: bool = True,
) -> dict:
    """Per-frame cost and accuracy of the shipped chain (configs/spheres.toml) on a golden-angle stream.

    The paper protocol with ``angles_rad`` in golden-angle steps (111.246 deg), ``n_profiles = n_frames x
    12`` and ``acceleration = n_frames``: every frame is a new sampling pattern (the pattern cache holds
    64). Simulated by the project's simulator, assembled, then per method one pass to warm up and
    ``passes`` timed passes (``FrameResult.processing_ms``; the chain is configured before each).
    ``golden=False`` runs the bit-reversed paper protocol for comparison.
    """
    import dataclasses
    import time
    from pathlib import Path

    from smarttrack.pipelines.assembly import FrameAssembler
    from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
    from smarttrack.pipelines.evaluation import evaluate_poses
    from smarttrack.pipelines.replay import pose_record
    from smarttrack.pipelines.result import pose_frame
    from smarttrack.simulation.scenarios import make_scenario
    from smarttrack.simulation.sequence import paper_header

    if golden:
        step = np.deg2rad(111.246117975)
        n_prof = n_frames * 12
        angles = tuple(float(a) for a in np.mod(np.arange(n_prof) * step, 2 * np.pi))
        header = paper_header("golden", angles_rad=angles, n_profiles=n_prof, acceleration=n_frames)
    else:
        header = paper_header("bit-reversed")
    sc = make_scenario(scenario, n_frames=n_frames, seed=0, header=header)
    asm = FrameAssembler(sc.header)
    frames = [f for _, line in sc.lines() for f in asm.add(line, time.time_ns())] + asm.flush()
    config = Path(__file__).resolve().parents[1] / "configs" / "spheres.toml"
    report = {}
    for method in methods:
        data = read_chain_data(config)
        for stage in data["stage"]:
            if stage["name"] == "density_compensation":
                stage["method"] = method
        pipe = Pipeline(parse_chain(data, str(config)))
        timed, poses = [], []
        for p in range(passes + 1):
            pipe.configure(sc.header)
            for frame in frames:
                res = pipe.process(dataclasses.replace(frame, outputs={}))
                if p == 0:
                    poses.append(pose_record(pose_frame(frame, res)))
                else:
                    timed.append(res.processing_ms)
        ev = evaluate_poses(sc.truth, poses)
        report[method] = {
            "frames": len(timed),
            "p50_ms": float(np.percentile(timed, 50)),
            "p99_ms": float(np.percentile(timed, 99)),
            "max_ms": float(np.max(timed)),
            "mean_mm": ev.mean_mm,
            "p95_mm": ev.p95_mm,
            "swaps": ev.identity_swaps,
            "frames_lost": ev.frames_lost,
            "patterns": dict(pipe.ctx.patterns.counters),
        }
    return report


if __name__ == "__main__":  # .venv/bin/python tests/pipelines_helpers.py golden-angle [n_frames] [methods]
    import json
    import sys

    from smarttrack.forward.openmp import prefer_passive_wait

    prefer_passive_wait()  # as smart-server runs its pipelines
    if len(sys.argv) < 2 or sys.argv[1] not in ("golden-angle", "bit-reversed"):
        sys.exit("usage: pipelines_helpers.py golden-angle|bit-reversed [n_frames] [method,method] [scenario]")
    args = sys.argv[2:]
    result = golden_angle_speed(
        int(args[0]) if args else 144,
        tuple(args[1].split(",")) if len(args) > 1 else ("auto", "pipe_menon"),
        scenario=args[2] if len(args) > 2 else "spheres-stationary",
        golden=sys.argv[1] == "golden-angle",
    )
    for method, row in result.items():
        print(method, json.dumps(row))


def track_frames(pipe, frames, header):
    """Run ``(frame, truth_px)`` pairs through a configured pipeline; ``(evaluate_tracks(...), results)``."""
    from smarttrack.pipelines.evaluation import evaluate_tracks

    truth, est, states, times, results = [], [], [], [], []
    for frame, truth_px in frames:
        res = pipe.process(frame)
        results.append(res)
        if res.poses:
            truth.append(truth_px * np.array(header.pixel_mm))
            est.append([p.plane_mm for p in res.poses])
            states.append([p.state for p in res.poses])
            times.append(res.time_s)
    return evaluate_tracks(truth, est, states, times), results
