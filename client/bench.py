"""``make bench``: speed and accuracy of the SMART pipeline on simulated streams (prints tables, no asserts).

    python -m smarttrack.client.bench [--frames N] [--speed-frames N]
                                      [--only speed,tracker,mrd,eps,accuracy,kalman,lag,metrics,integrity,resume,
                                              crlb,mismatch]
                                      [--json FILE]

- speed: per-stage p50 / p99 per frame at the paper's protocol (192 matrix, 4 echoes, 2 coils, 12 x 384
  samples), and measured in the same run, frame by frame, the compute floor: the bare finufft work one
  frame of this chain needs, one ``execute`` of 10 type-1 transforms (PC: 4 echoes x 2 coils, anatomical
  segment: 2 coils) on the 12 x 192 points of one pattern to the 192^2 grid, with the chain's eps /
  upsampfac / threads / fftw / maxbatchsize (the chain does exactly this call: the anatomical segment rides
  in the PC's batch); plus offline replay throughput (assembly included). Then last line -> pose of the
  whole-frame path against line-by-line gridding (min / p50 / p99 / max and x the floor, which path served
  each frame), the per-line work p50 / p99, the frame-end transform of each path, and one line's spreading by
  the sparse matrix against finufft's ``spreadinterponly``.
- tracker: the tracker stage alone (spheres-linear, 5 devices moving, ``--speed-frames`` frames): per-frame
  p50 / p99, wall and thread CPU (goal p50 <= 0.3 ms), with the fixed measurement noise and with each
  candidate's inverse Fisher (``measurement_noise = "fisher"``); with ``--tracker-baseline REV``, the stage
  against git revision REV's on the same frames of spheres-linear, spheres-chaos and needle-straight (their
  shipped chains; ``--scenarios``: those of the accuracy table, each through its chain): identical output and
  thread CPU p50 / p99 of both, alternating, with the ratio (:mod:`smarttrack.client.tracker_bench`).
- mrd: offline replay of an MRD file of the paper protocol (spheres-linear, ``--speed-frames`` frames), MRD
  reading included: us a line of the batch and the per-line reader, per-line ingest p50 / p99 / max (read +
  validate + assemble), frames/s and the ratio of ms a frame to the compute floor.
- eps: PC time and peak displacement against eps = 1e-6, to choose the finufft precision by measurement.
- accuracy: the cases of configs/cases/accuracy.toml, every scenario through its chain against the ground truth.
- kalman: spheres-linear with the paper's fixed noise, one white-noise-acceleration model, and the IMM.
- lag: ``[--lag-snr 25] [--lag-mismatch radius-80]``: error and cross-correlation delay against the truth at
  rest, at 40 mm/s back and forth and at 30 deg/s rotation, optionally with a template mismatch
  (:mod:`smarttrack.client.lag_bench`).
- metrics: what the server's Prometheus observations cost per frame of the paper protocol (48 lines, the
  spheres chain's 9 stages, 5 devices) and what one scrape costs.
- integrity (not in the default run): ``--only integrity [--frames 128]``: spheres-linear and spheres-chaos
  with every frame and with every 6th (10x real-time input on a server that keeps one frame in six):
  `tracking` reports > 2 mm off, their p50 / p99 error, silent identity swaps, identity resets.
- resume (not in the default run): ``--only resume [--scenarios spheres-linear]``: a checkpoint of every other
  frame 60-102 resumed 9, 17 and 25 frames later, with and without what guards a resume: `tracking` reports > 2 mm
  off, silent swaps, identity resets per resume (:mod:`smarttrack.client.resume_bench`).
- crlb (not in the default run): ``--only crlb [--scenarios spheres-stationary] [--crlb-snr 10,20,40]
  [--crlb-figure FILE] [--crlb-floor]``: the detector's per-frame error against the Cramér-Rao bound over SNR
  (:mod:`smarttrack.client.crlb_bench`); ``--crlb-floor``: ``ml_refinement``'s noise-free floor split into
  the background, the other devices and the template's mismatch (``bench_ml_floor``, the first scenario,
  ``--frames`` or 16 of them).
- mismatch (not in the default run): ``--only mismatch [--frames N] [--scenarios radius-80,t2s-10]
  [--mismatch-variants shipped,echoes 2-4] [--mismatch-seeds 0,1]``: the ``spheres-mismatch-*`` scenarios
  (SNR 25) through the spheres chain and its variants (:mod:`smarttrack.client.mismatch_bench`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from smarttrack.forward.openmp import prefer_passive_wait


@dataclass(frozen=True)
class Case:
    """One accuracy goal of ``configs/cases/accuracy.toml``: a scenario through a shipped chain, with limits.

    ``max`` is the goal (each :class:`~smarttrack.pipelines.evaluation.Evaluation` field at most its value);
    ``test_frames`` / ``test_max``: the short stream of the tests and the limits it meets besides ``max``.
    """

    scenario: str
    chain: str
    goal: str
    max: dict[str, float]
    test_frames: int | None = None
    test_max: dict[str, float] = field(default_factory=dict)

    def failures(self, ev: Any, short: bool = False) -> list[str]:
        """The limits ``ev`` misses, as ``"field value > limit"`` (empty: the goal is met)."""
        limits = {**self.max, **self.test_max} if short else self.max
        return [f"{k} {getattr(ev, k)} > {v}" for k, v in limits.items() if getattr(ev, k) > v]


def load_cases(path: str | Path | None = None) -> list[Case]:
    """The accuracy cases (default: the shipped ``accuracy.toml`` of ``smarttrack.configs``)."""
    from smarttrack.pipelines.chain import shipped_chains_dir
    from smarttrack.pipelines.evaluation import Evaluation

    path = Path(path) if path is not None else shipped_chains_dir() / "cases" / "accuracy.toml"
    cases = [Case(**c) for c in tomllib.loads(path.read_text())["case"]]
    known = {f.name for f in fields(Evaluation)}
    for case in cases:
        unknown = (set(case.max) | set(case.test_max)) - known
        if unknown:  # a misspelt limit would otherwise never be checked
            raise ValueError(f"{path}: case {case.scenario!r}: unknown Evaluation fields {sorted(unknown)}")
    return cases


ML_STAGES = ("noise_estimation", "ml_refinement")


def _chain(
    config: str,
    insert: dict | None = None,
    without: tuple[str, ...] = (),
    template: dict | None = None,
    **stage_overrides,
):
    """A shipped chain with stage parameters changed; the stages named in ``without`` left out, then ``insert``
    maps a stage name ('' for the start) to the stage tables to put after it; ``template``: keys of its
    ``[template]`` table replaced."""
    from smarttrack.pipelines.chain import chain_path, parse_chain, read_chain_data

    path = chain_path(config)
    data = read_chain_data(path)
    if template:
        data["template"] = {**data.get("template", {}), **template}
    stages = []
    for extra in (insert or {}).get("", []):
        stages.append(dict(extra))
    for stage in data["stage"]:
        if stage["name"] in without:
            continue
        stage.update(stage_overrides.get(stage["name"], {}))
        stages.append(stage)
        stages += [dict(extra) for extra in (insert or {}).get(stage["name"], [])]
    data["stage"] = stages
    return parse_chain(data, str(path))


def ml_chain_insert(noise: bool = True, **params) -> dict:
    """``insert`` of :func:`_chain` (with ``without=ML_STAGES``) that adds ``ml_refinement`` after
    ``peak_refinement`` (and
    ``noise_estimation`` after ``readout_oversampling``, which gives it sigma and the tracker its covariance)."""
    out: dict = {"peak_refinement": [{"name": "ml_refinement", **params}]}
    if noise:
        out["readout_oversampling"] = [{"name": "noise_estimation"}]
    return out


def _frames(header, lines):
    from smarttrack.pipelines.assembly import FrameAssembler

    asm = FrameAssembler(header)
    out = []
    for line in lines:
        out += asm.add(line, time.time_ns())
    return out + asm.flush()


def _fresh(frame):
    import dataclasses

    return dataclasses.replace(frame, outputs={})


def _floor_plan(pipe, header):
    """A plan doing one frame's batched transforms: PC echoes x coils + anatomical coils."""
    from smarttrack.pipelines.nufft import AdjointPlan

    pc = next(s for s in pipe.stages if s.name == "phase_correlation").params
    ctx = pipe.ctx
    n_trans = header.n_echoes * header.n_coils + header.n_coils
    plan = AdjointPlan(
        ctx.trajectory(ctx.segment_profiles(0)),
        ctx.shape,
        n_trans=n_trans,
        eps=pc.eps,
        nthreads=pc.nthreads,
        upsampfac=pc.upsampfac,
        fftw=pc.fftw,
        maxbatchsize=pc.maxbatchsize,
    )
    rng = np.random.default_rng(0)
    data = rng.standard_normal((n_trans, plan.n_points)) + 1j * rng.standard_normal((n_trans, plan.n_points))
    return plan, data.astype(np.complex64)


def _pct(v, q):
    return float(np.percentile(np.asarray(v), q))


def _time_stage_cpu(pipe) -> dict[str, list[float]]:
    """Record each stage's ``process`` (and ``after_pose``) thread CPU time (ms) in the lists returned, by the
    names of the Pipeline's ``stage_ms`` (which are wall times)."""
    out: dict[str, list[float]] = {}

    def timed(name, process):
        times = out.setdefault(name, [])

        def run(frame, ctx):
            c0 = time.thread_time_ns()
            try:
                process(frame, ctx)
            finally:
                times.append((time.thread_time_ns() - c0) / 1e6)

        return run

    for stage in pipe.stages:
        stage.process = timed(stage.name, stage.process)
        if stage.works_after_pose():
            stage.after_pose = timed(f"{stage.name}.after_pose", stage.after_pose)  # as the Pipeline names it
    return out


def bench_speed(n_frames: int, passes: int = 3) -> dict:
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario("spheres-stationary", n_frames=n_frames, seed=0)
    lines = [line for _, line in sc.lines()]
    frames = _frames(sc.header, lines)
    pipe = Pipeline(_chain("spheres"))
    stage_cpu = _time_stage_cpu(pipe)
    stage_ms: dict[str, list[float]] = {}
    total, floor = [], []
    # Thread CPU time beside the wall time: on a shared machine the other jobs' load lengthens the wall
    # time (waiting for a core), much less the CPU time (cache and core sharing only).
    total_cpu: list[float] = []
    floor_cpu: list[float] = []
    configure_s = []
    plan = data = None
    for _ in range(passes):
        t0 = time.perf_counter()
        pipe.configure(sc.header)
        configure_s.append(time.perf_counter() - t0)
        if plan is None:
            plan, data = _floor_plan(pipe, sc.header)
            for _ in range(5):
                plan(data)
        for f in frames:
            c0 = time.thread_time_ns()
            res = pipe.process(_fresh(f))
            total_cpu.append((time.thread_time_ns() - c0) / 1e6)
            total.append(res.processing_ms)
            for k, v in res.stage_ms.items():
                stage_ms.setdefault(k, []).append(v)
            t1, c1 = time.perf_counter_ns(), time.thread_time_ns()
            plan(data)
            floor.append((time.perf_counter_ns() - t1) / 1e6)
            floor_cpu.append((time.thread_time_ns() - c1) / 1e6)
    # Offline throughput: lines -> assembly -> pipeline, configure excluded.
    pipe.configure(sc.header)
    t0 = time.perf_counter()
    n = sum(1 for _ in replay_lines_configured(pipe, sc.header, lines))
    throughput = n / (time.perf_counter() - t0)
    return {
        "frames": len(total),
        "stage_ms": {
            k: {"p50": _pct(v, 50), "p99": _pct(v, 99), "cpu_p50": _pct(stage_cpu[k], 50)} for k, v in stage_ms.items()
        },
        "total_ms": {"p50": _pct(total, 50), "p99": _pct(total, 99)},
        "floor_ms": {"p50": _pct(floor, 50), "p99": _pct(floor, 99)},
        "total_cpu_ms": {"p50": _pct(total_cpu, 50), "p99": _pct(total_cpu, 99)},
        "floor_cpu_ms": {"p50": _pct(floor_cpu, 50), "p99": _pct(floor_cpu, 99)},
        "floor_n_trans": plan.n_trans,
        "ratio_p50": _pct(total, 50) / _pct(floor, 50),
        "throughput_fps": throughput,
        "configure_s": float(np.median(configure_s)),
        "load_average": os.getloadavg(),
    }


def bench_incremental(n_frames: int, passes: int = 2, baseline: str = "") -> dict:
    """Last line -> pose, whole-frame against line-by-line gridding, and the per-line cost (paper protocol).

    Two pipelines of the same chain take the same lines in the same loop (so a loaded machine slows both
    alike), each through its own FrameAssembler, one reconstructing every frame whole, the other gridding
    each line as it is accepted. The latency of a frame is from handing its last line to the assembler to
    its FrameResult (the pose): the server's share without Zenoh. Per-line cost: ``Pipeline.on_line``.
    ``baseline``: a git revision whose ``pipelines/`` (imported as a second package) runs a third pipeline,
    line by line, in the same loop: the frame's end of this checkout against that revision's, stage by stage.
    """
    from smarttrack.pipelines.assembly import FrameAssembler
    from smarttrack.pipelines.chain import Pipeline, chain_path
    from smarttrack.pipelines.incremental import line_key
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario("spheres-stationary", n_frames=n_frames, seed=0)
    lines = [line for _, line in sc.lines()]
    names: tuple[str, ...] = ("whole_frame", "incremental")
    pipes = {name: Pipeline(_chain("spheres")) for name in names}
    if baseline:
        from .tracker_bench import load_baseline

        then = load_baseline(baseline, "chain")
        path = chain_path("spheres")
        names += ("baseline",)
        pipes["baseline"] = then.Pipeline(then.parse_chain(then.read_chain_data(path), str(path)))
    stage_cpu = _time_stage_cpu(pipes["incremental"])  # what each stage leaves to the frame's end
    baseline_cpu = _time_stage_cpu(pipes["baseline"]) if baseline else {}
    latency: dict[str, list[float]] = {name: [] for name in names}
    latency_cpu: dict[str, list[float]] = {name: [] for name in names}  # thread CPU of the same spans
    paths: dict[str, list[str]] = {name: [] for name in names}
    after_pose: dict[str, list[float]] = {name: [] for name in names}  # ms of each frame's work after its poses
    for _ in range(passes):
        asms = {}
        for name, pipe in pipes.items():
            pipe.configure(sc.header)
            asms[name] = FrameAssembler(sc.header)
        for i, line in enumerate(lines):
            for name in names if i % 2 else names[::-1]:  # each path first every other line
                pipe, asm = pipes[name], asms[name]
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                accepted = asm.counters["lines_accepted"]
                frames = asm.add(line, time.time_ns())
                results = []
                if name != "whole_frame" and asm.counters["lines_accepted"] > accepted:
                    key = line_key(line)
                    if not any((f.plane, f.frame) == key for f in frames):
                        results = [pipe.process_pose(f) for f in frames]
                        frames = []
                    pipe.on_line(line)
                results += [pipe.process_pose(f) for f in frames]
                if results:
                    # to the poses (as the server publishes them); the images after them are timed apart
                    latency[name].append((time.perf_counter_ns() - t0) / 1e6)
                    latency_cpu[name].append((time.thread_time_ns() - c0) / 1e6)
                    paths[name] += [r.recon_path for r in results]
                    completed = pipe.after_pose()
                    if completed is not None:
                        after_pose[name].append(completed.after_pose_ms)
    out: dict = {}
    for name in names:
        v = latency[name]
        out[name] = {
            "last_line_to_pose_ms": {"min": min(v), "p50": _pct(v, 50), "p99": _pct(v, 99), "max": max(v)},
            "last_line_to_pose_cpu_ms": {"p50": _pct(latency_cpu[name], 50), "p99": _pct(latency_cpu[name], 99)},
            "frames": len(v),
            "paths": {p: paths[name].count(p) for p in sorted(set(paths[name]))},
            "after_pose_ms": {"p50": _pct(after_pose[name], 50), "p99": _pct(after_pose[name], 99)},
        }
    line_ms = list(pipes["incremental"].line_ms)
    out["incremental"]["on_line_ms"] = {"p50": _pct(line_ms, 50), "p99": _pct(line_ms, 99), "max": max(line_ms)}
    out["incremental"]["stage_cpu_ms"] = {k: _pct(v, 50) for k, v in stage_cpu.items()}
    if baseline:
        out["baseline"]["revision"] = baseline
        out["baseline"]["on_line_ms"] = {
            "p50": _pct(list(pipes["baseline"].line_ms), 50),
            "p99": _pct(list(pipes["baseline"].line_ms), 99),
        }
        out["baseline"]["stage_cpu_ms"] = {k: _pct(v, 50) for k, v in baseline_cpu.items()}
    out["frame_end"] = bench_frame_end(pipes["incremental"])
    out["spreading"] = bench_spreading()
    return out


def bench_frame_end(pipe, repeats: int = 30) -> dict:
    """What the frame's end costs on each path: finufft's batched type 1 of a frame (10 transforms:
    spreading, FFT, deapodization) against the incremental grid's batched FFT, deapodization and crop."""
    pc = next(s for s in pipe.stages if s.name == "phase_correlation")
    gridder = pc.gridder
    plan, data = _floor_plan(pipe, pipe.header)
    grid = gridder.grid.new_grid(plan.n_trans)
    times: dict = {"grid_backend": gridder.grid.backend}
    for name, fn in (("finufft_type1", lambda: plan(data)), ("grid_fft_deapodize", lambda: gridder.grid.images(grid))):
        fn()
        t = []
        for _ in range(repeats):
            grid.fill(1.0)  # the grid is transformed in place
            t0 = time.perf_counter_ns()
            fn()
            t.append((time.perf_counter_ns() - t0) / 1e6)
        times[name] = {"min": min(t), "p50": _pct(t, 50), "p99": _pct(t, 99)}
    return times


def bench_spreading(n_lines: int = 400) -> dict:
    """One line's spreading (paper protocol: 192 samples, 4 rows = 2 PC coils + 2 anatomical coils) onto
    finufft's 240^2 fine grid: the precomputed sparse matrix per profile against finufft's
    ``spreadinterponly`` (a plan per profile, points set once; its output grid added to the frame's)."""
    from smarttrack.forward.planner import Plan
    from smarttrack.pipelines.incremental import FineGrid
    from smarttrack.pipelines.nufft import NufftPoints
    from smarttrack.pipelines.patterns import spoke_points

    shape, n, rows = (192, 192), 192, 4
    grid = FineGrid(shape, 1e-3, 1.25)
    rng = np.random.default_rng(0)
    pts = NufftPoints(spoke_points(rng.uniform(0, 2 * np.pi, 1), np.array([96.0]), n))
    op = grid.operator(pts.x_phase, pts.x_read)
    acc = np.zeros((rows, grid.n_cells), np.complex64)
    data = (rng.standard_normal((rows, n)) + 1j * rng.standard_normal((rows, n))).astype(np.complex64)
    plan = Plan(1, grid.nf, n_trans=rows, eps=1e-3, isign=+1, dtype="complex64", upsampfac=1.25, spreadinterponly=1)
    plan.setpts(pts.x_phase, pts.x_read)
    out_grid = np.empty((rows, *grid.nf), np.complex64)

    def sparse() -> None:
        op.spread(acc, slice(0, rows), data)

    def spreadinterp() -> None:
        plan.execute(data, out=out_grid)
        np.add(acc, out_grid.reshape(rows, -1), out=acc)

    times: dict = {}
    for name, fn in (("sparse_matrix", sparse), ("spreadinterponly", spreadinterp)):
        for _ in range(20):
            fn()
        t = []
        for _ in range(n_lines):
            t0 = time.perf_counter_ns()
            fn()
            t.append((time.perf_counter_ns() - t0) / 1e6)
        times[name] = {"p50": _pct(t, 50), "p99": _pct(t, 99)}
    return times


def _print_incremental(r: dict, floor_ms: float | None, floor_cpu_ms: float | None = None) -> None:
    print("\n== last line -> pose: whole-frame vs line-by-line gridding (paper protocol, in-process) ==")
    print(f"{'path':14s} {'min ms':>8s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}  x floor (p50)  frames by path")
    for name in ("whole_frame", "incremental"):
        v = r[name]["last_line_to_pose_ms"]
        ratio = f"{v['p50'] / floor_ms:13.2f}" if floor_ms else f"{'':13s}"
        print(
            f"{name:14s} {v['min']:8.3f} {v['p50']:8.3f} {v['p99']:8.3f} {v['max']:8.3f}  {ratio}  {r[name]['paths']}"
        )
    if floor_ms:
        print(f"{'compute floor':14s} {'':8s} {floor_ms:8.3f}   (one finufft execute of a frame, p50)")
    for name in ("whole_frame", "incremental"):
        c = r[name]["last_line_to_pose_cpu_ms"]
        ratio = f", {c['p50'] / floor_cpu_ms:.2f}x the floor's CPU {floor_cpu_ms:.3f} ms" if floor_cpu_ms else ""
        print(f"  thread CPU, {name}: p50 {c['p50']:.3f} ms, p99 {c['p99']:.3f} ms{ratio}")
    for name in ("whole_frame", "incremental"):
        a = r[name]["after_pose_ms"]
        print(f"  after the poses (the images, not in the latency), {name}: p50 {a['p50']:.3f} / p99 {a['p99']:.3f} ms")
    cpu = r["incremental"].get("stage_cpu_ms", {})
    if cpu:
        print(
            "  at the frame's end, line by line, thread CPU p50 ms: "
            + ", ".join(f"{k} {v:.3f}" for k, v in cpu.items())
        )
    on = r["incremental"]["on_line_ms"]
    print(f"per-line work (Pipeline.on_line): p50 {on['p50']:.3f} ms, p99 {on['p99']:.3f} ms, max {on['max']:.3f} ms")
    fe = r["frame_end"]
    print(
        "frame end: finufft type 1 of the frame min {:.3f} / p50 {:.3f} ms; grid FFT ({}) + deapodize + crop min"
        " {:.3f} / p50 {:.3f} ms".format(
            fe["finufft_type1"]["min"],
            fe["finufft_type1"]["p50"],
            fe["grid_backend"],
            fe["grid_fft_deapodize"]["min"],
            fe["grid_fft_deapodize"]["p50"],
        )
    )
    if "baseline" in r:
        _print_against_baseline(r)
    sp = r["spreading"]
    print(
        "one line's spreading (4 rows x 192 samples): sparse matrix p50 "
        f"{sp['sparse_matrix']['p50']:.3f} / p99 {sp['sparse_matrix']['p99']:.3f} ms, finufft spreadinterponly "
        f"p50 {sp['spreadinterponly']['p50']:.3f} / p99 {sp['spreadinterponly']['p99']:.3f} ms"
    )


def _print_against_baseline(r: dict) -> None:
    """This checkout's frame end (line by line) against the baseline revision's, from the same loop."""
    now, then = r["incremental"], r["baseline"]
    rev = then["revision"]
    print(f"  line by line, this checkout against {rev} (the same lines, alternating), thread CPU p50 ms:")
    a, b = now["last_line_to_pose_cpu_ms"], then["last_line_to_pose_cpu_ms"]
    print(
        f"    last line -> pose {a['p50']:.3f} against {b['p50']:.3f} ({a['p50'] / b['p50']:.3f}x); p99 {a['p99']:.3f}"
        f" against {b['p99']:.3f}; per line p50 {now['on_line_ms']['p50']:.3f} / p99 {now['on_line_ms']['p99']:.3f}"
        f" against {then['on_line_ms']['p50']:.3f} / {then['on_line_ms']['p99']:.3f} ms (wall)"
    )
    for name, v in now["stage_cpu_ms"].items():
        if name in then["stage_cpu_ms"]:
            w = then["stage_cpu_ms"][name]
            print(f"    {name:32s} {v:7.3f} against {w:7.3f}  ({v / w if w else float('nan'):.2f}x)")


def replay_lines_configured(pipe, header, lines):
    """Like replay_lines for an already configured pipeline (no second configure)."""
    from smarttrack.pipelines.assembly import FrameAssembler

    asm = FrameAssembler(header)
    for line in lines:
        for f in asm.add(line, time.time_ns()):
            yield pipe.process(f)
    for f in asm.flush():
        yield pipe.process(f)


def bench_mrd(n_frames: int, scenario: str = "spheres-linear") -> dict:
    """Offline replay of an MRD file of the paper protocol, MRD reading included, against the compute floor.

    Writes the scenario's lines to a temporary MRD file (``write_mrd``), then: reading it with the batch reader
    and with the per-line reference reader (us a line); the per-line ingest (next line from the file, its
    validation, ``FrameAssembler.add``) p50 / p99 / max, batch reads included in the line that triggers them;
    and frames/s of the whole replay (open, read, assemble, process; configure excluded) with ms a frame next
    to the finufft floor of the same frames.
    """
    import tempfile

    from smarttrack.pipelines.assembly import FrameAssembler
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.replay import prefetched
    from smarttrack.protocol.mrd import read_mrd, write_mrd
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario(scenario, n_frames=n_frames, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "replay.h5"
        write_mrd(path, sc.header, (line for _, line in sc.lines()))
        read_us, read_cpu_us, open_ms = {}, {}, []
        for name, bulk in (("batch", True), ("per_line", False)):
            t0 = time.perf_counter()
            _, it = read_mrd(path, bulk=bulk)
            t1, c1 = time.perf_counter(), time.thread_time()
            n_lines = sum(1 for _ in it)
            read_us[name] = (time.perf_counter() - t1) * 1e6 / n_lines
            read_cpu_us[name] = (time.thread_time() - c1) * 1e6 / n_lines
            open_ms.append((t1 - t0) * 1e3)
        header, it = read_mrd(path)
        asm = FrameAssembler(header)
        ingest_ms, ingest_cpu_ms, frames = [], [], []
        while True:
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            line = next(it, None)
            if line is None:
                break
            done = asm.add(line, time.time_ns())
            ingest_ms.append((time.perf_counter_ns() - t0) / 1e6)
            ingest_cpu_ms.append((time.thread_time_ns() - c0) / 1e6)
            frames += done
        frames += asm.flush()
        # the live path's per-line work: decode a wire message, validate it, assemble
        from smarttrack.protocol.codec import decode, encode
        from smarttrack.protocol.messages import ReadoutLine

        payloads = [encode(line) for _, line in sc.lines()]
        asm = FrameAssembler(header)
        wire_ms, wire_cpu_ms = [], []
        for payload in payloads:
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            asm.add(decode(payload, ReadoutLine), time.time_ns())
            wire_ms.append((time.perf_counter_ns() - t0) / 1e6)
            wire_cpu_ms.append((time.thread_time_ns() - c0) / 1e6)
        pipe = Pipeline(_chain("spheres"))
        pipe.configure(header)
        plan, data = _floor_plan(pipe, header)
        for _ in range(3):
            plan(data)
        floor = []
        for _ in range(len(frames)):
            t1 = time.perf_counter_ns()
            plan(data)
            floor.append((time.perf_counter_ns() - t1) / 1e6)
        replays: dict[str, dict] = {}
        # Alternating, twice each, so that a change of the machine's load hits both alike.
        for name in ("sequential", "prefetched", "sequential", "prefetched"):
            pipe.configure(header)
            t0 = time.perf_counter()
            header, it = read_mrd(path)
            pc_ms = proc_ms = 0.0
            n = 0
            source = prefetched(it) if name == "prefetched" else it
            for res in replay_lines_configured(pipe, header, source):
                n += 1
                pc_ms += res.stage_ms.get("phase_correlation", 0.0)  # the batched NUFFT runs inside it
                proc_ms += res.processing_ms
            replay_s = time.perf_counter() - t0
            best = replays.get(name)
            if best is None or replay_s < best["s"]:
                replays[name] = {"s": replay_s, "pc_ms": pc_ms / n, "pipeline_ms": proc_ms / n, "frames": n}
    seq, pre = replays["sequential"], replays["prefetched"]
    replay_s, n, pc_ms = seq["s"], seq["frames"], seq["pc_ms"] * seq["frames"]
    frame_ms = 1e3 * replay_s / n
    return {
        "scenario": scenario,
        "frames": n,
        "lines": len(ingest_ms),
        "read_us_per_line": read_us,
        "read_cpu_us_per_line": read_cpu_us,
        "open_ms": float(np.median(open_ms)),
        "ingest_ms": {"p50": _pct(ingest_ms, 50), "p99": _pct(ingest_ms, 99), "max": max(ingest_ms)},
        "ingest_cpu_ms": {"p50": _pct(ingest_cpu_ms, 50), "p99": _pct(ingest_cpu_ms, 99)},
        "ingest_ms_per_frame": sum(ingest_ms) / n,
        "ingest_cpu_ms_per_frame": sum(ingest_cpu_ms) / n,
        "wire_ingest_ms": {"p50": _pct(wire_ms, 50), "p99": _pct(wire_ms, 99), "max": max(wire_ms)},
        "wire_ingest_cpu_ms": {"p50": _pct(wire_cpu_ms, 50), "p99": _pct(wire_cpu_ms, 99)},
        "replay_fps": n / replay_s,
        "replay_ms_per_frame": frame_ms,
        "replay_pipeline_ms_per_frame": seq["pipeline_ms"],
        "prefetched_fps": pre["frames"] / pre["s"],
        "prefetched_ms_per_frame": 1e3 * pre["s"] / pre["frames"],
        "prefetched_pipeline_ms_per_frame": pre["pipeline_ms"],
        "load_average": os.getloadavg(),
        "replay_pc_ms_per_frame": pc_ms / n,
        "replay_other_ms_per_frame": frame_ms - pc_ms / n,
        "floor_ms": {"p50": _pct(floor, 50)},
        "ratio_to_floor": frame_ms / _pct(floor, 50),
    }


def _print_mrd(r: dict) -> None:
    print(
        f"\n== MRD replay: {r['scenario']}, {r['frames']} frames, {r['lines']} lines (write_mrd file, "
        f"configs/spheres.toml) =="
    )
    wall, cpu = r["read_us_per_line"], r["read_cpu_us_per_line"]
    print(
        f"open (XML + header survey): {r['open_ms']:.0f} ms; read + validate a line: batch reader "
        f"{wall['batch']:.1f} us ({cpu['batch']:.1f} us thread CPU), per-line reader {wall['per_line']:.1f} us "
        f"({cpu['per_line']:.1f} us CPU)"
    )
    for title, wall, cpu in (
        ("MRD (read + validate + assemble)", r["ingest_ms"], r["ingest_cpu_ms"]),
        ("live (decode + validate + assemble)", r["wire_ingest_ms"], r["wire_ingest_cpu_ms"]),
    ):
        print(
            f"per-line ingest, {title:36s} p50 {wall['p50']:.3f} ms  p99 {wall['p99']:.3f} ms  max "
            f"{wall['max']:.3f} ms   thread CPU p50 {cpu['p50']:.3f} p99 {cpu['p99']:.3f} ms   (goal p99 <= 0.3 ms)"
        )
    floor = r["floor_ms"]["p50"]
    print(
        f"MRD ingest a frame: {r['ingest_ms_per_frame']:.2f} ms = {r['ingest_ms_per_frame'] / floor:.2f}x the "
        f"floor ({r['ingest_cpu_ms_per_frame']:.2f} ms thread CPU = {r['ingest_cpu_ms_per_frame'] / floor:.2f}x)"
    )
    print(
        f"replay, MRD reading included: {r['replay_fps']:.0f} frames/s = {r['replay_ms_per_frame']:.2f} ms a frame, "
        f"{r['ratio_to_floor']:.2f}x the floor {r['floor_ms']['p50']:.3f} ms   (goal >= 200 frames/s)"
    )
    print(
        f"replay with a reader thread (pipelines.replay.prefetched): {r['prefetched_fps']:.0f} frames/s = "
        f"{r['prefetched_ms_per_frame']:.2f} ms a frame, {r['prefetched_ms_per_frame'] / floor:.2f}x the floor; "
        f"the pipeline alone {r['prefetched_pipeline_ms_per_frame']:.2f} ms a frame in it "
        f"({r['replay_pipeline_ms_per_frame']:.2f} ms in the sequential one)   (best of two runs each, alternating; "
        f"load average {r['load_average'][0]:.1f})"
    )
    print(
        f"  of which the phase_correlation stage (NUFFT inside) {r['replay_pc_ms_per_frame']:.2f} ms, everything "
        f"else (reading, validation, assembly, the other stages) {r['replay_other_ms_per_frame']:.2f} ms = "
        f"{r['replay_other_ms_per_frame'] / floor:.2f}x the floor"
    )


def tracker_frames(n_frames: int, scenario: str = "spheres-linear") -> tuple:
    """The header and the frames (outputs of the whole shipped spheres chain) that :func:`bench_tracker` times."""
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.replay import replay_lines
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario(scenario, n_frames=n_frames, seed=0)
    return sc.header, [f for f, _ in replay_lines(Pipeline(_chain("spheres")), sc.header, (ln for _, ln in sc.lines()))]


def bench_tracker(
    n_frames: int,
    scenario: str = "spheres-linear",
    passes: int = 5,
    measurement_noise: str = "fixed",
    frames: tuple | None = None,
) -> dict:
    """The tracker stage alone (5 devices, IMM, integrity checks, poses) on the frames of ``scenario``.

    The frames go through the whole chain once (or come as ``frames``, :func:`tracker_frames`); then the stage
    of a freshly configured chain (its ``measurement_noise``: "fisher" takes each refined candidate's
    ``candidates_cov_mm2``) runs on copies of their outputs ``passes`` times (its state reset each pass), timed
    per frame (wall and thread CPU), the initializing frame left out.
    """
    import dataclasses

    from smarttrack.pipelines.chain import Pipeline

    header, frames_ = frames if frames is not None else tracker_frames(n_frames, scenario)
    tracker = {"measurement_noise": measurement_noise}
    if measurement_noise == "fisher":  # the needle chain's floor (configs/needle.toml)
        pipe = Pipeline(_chain("spheres", tracker=tracker, ml_refinement={"cov_floor_mm": 0.05}))
    else:
        pipe = Pipeline(_chain("spheres", tracker=tracker))
    pipe.configure(header)
    stage = next(s for s in pipe.stages if s.name == "tracker")
    wall, cpu = [], []
    for _ in range(passes):
        stage.configure(pipe.ctx)
        for k, f in enumerate(frames_):
            copy = dataclasses.replace(f, outputs=dict(f.outputs))
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            stage.process(copy, pipe.ctx)
            if k:
                wall.append((time.perf_counter_ns() - t0) / 1e6)
                cpu.append((time.thread_time_ns() - c0) / 1e6)
    return {
        "scenario": scenario,
        "measurement_noise": measurement_noise,
        "devices": stage.tracker.n_devices,
        "frames": len(frames_),
        "calls": len(wall),
        "wall_ms": {"p50": _pct(wall, 50), "p99": _pct(wall, 99)},
        "cpu_ms": {"p50": _pct(cpu, 50), "p99": _pct(cpu, 99)},
    }


def _print_tracker(r: dict) -> None:
    print(
        f"\n== tracker stage alone: {r['scenario']}, {r['devices']} devices, {r['frames']} frames x "
        f"{r['calls'] // max(r['frames'] - 1, 1)} passes, measurement_noise = {r['measurement_noise']!r} =="
    )
    print(
        f"per frame p50 {r['wall_ms']['p50']:.3f} ms  p99 {r['wall_ms']['p99']:.3f} ms   thread CPU p50 "
        f"{r['cpu_ms']['p50']:.3f} p99 {r['cpu_ms']['p99']:.3f} ms   (goal p50 <= 0.3 ms)"
    )


def bench_eps(n_frames: int) -> list[dict]:
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario("spheres-stationary", n_frames=n_frames, seed=0)
    frames = _frames(sc.header, [line for _, line in sc.lines()])

    def run(eps, upsampfac=None):
        ov = {"eps": eps} if upsampfac is None else {"eps": eps, "upsampfac": upsampfac}
        pipe = Pipeline(_chain("spheres", phase_correlation=ov, anatomical_image=ov))
        pipe.configure(sc.header)
        out, ms = [], []
        for f in frames:
            res = pipe.process(_fresh(f))
            ms.append(res.stage_ms["phase_correlation"])
            c = res.outputs["candidates"]
            out.append(np.stack([c.rows[:5], c.cols[:5]], axis=-1))
        return out, ms

    ref, _ = run(1e-6, upsampfac=2.0)  # the reference needs the wider grid at float32's precision floor
    rows = []
    for eps in (1e-2, 1e-3, 1e-4, 1e-5):
        got, ms = run(eps)
        shift = max(
            float(np.abs(a - b).max()) if a.shape == b.shape else float("inf") for a, b in zip(got, ref, strict=True)
        )
        rows.append({"eps": eps, "pc_ms_p50": _pct(ms, 50), "max_peak_shift_px": shift})
    return rows


def _evaluate(name: str, config: str, n_frames: int | None, seed: int = 0, **overrides):
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.evaluation import evaluate_poses
    from smarttrack.pipelines.replay import pose_record, replay_lines
    from smarttrack.pipelines.result import pose_frame
    from smarttrack.simulation.scenarios import make_scenario

    sc = make_scenario(name, n_frames=n_frames, seed=seed)
    lines = [line for _, line in sc.lines()]
    results = {}
    variants = overrides or {"": {}}
    for label, ov in variants.items():
        pipe = Pipeline(_chain(config, **ov))
        poses, ms = [], []
        for frame, res in replay_lines(pipe, sc.header, lines):
            poses.append(pose_record(pose_frame(frame, res)))
            ms.append(res.processing_ms)
        results[label] = (evaluate_poses(sc.truth, poses), _pct(ms, 50), sc.n_frames)
    return results


def bench_accuracy(n_frames: int | None, names: list[str] | None = None) -> list[dict]:
    rows = []
    for case in load_cases():
        if names and case.scenario not in names:
            continue
        ev, p50, n = _evaluate(case.scenario, case.chain, n_frames)[""]
        rows.append(
            {
                "scenario": case.scenario,
                "config": case.chain,
                "frames": n,
                "goal": case.goal,
                "pass": not case.failures(ev),
                "ms_p50": p50,
                **ev.as_dict(),
            }
        )
    return rows


def bench_integrity(n_frames: int, rates: list[int], scenarios: list[str]) -> list[dict]:
    """Input ``rate`` times faster than the server: every ``rate``-th frame processed (latest frame wins),
    what navigation would have been told against the truth (pipelines.evaluation.Integrity)."""
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.evaluation import evaluate_integrity
    from smarttrack.pipelines.replay import pose_record, replay_lines
    from smarttrack.pipelines.result import pose_frame
    from smarttrack.simulation.scenarios import make_scenario

    chains = {case.scenario: case.chain for case in load_cases()}
    rows = []
    for name in scenarios:
        sc = make_scenario(name, n_frames=n_frames, seed=1)
        lines = [line for _, line in sc.lines()]
        for rate in rates:
            pipe = Pipeline(_chain(chains.get(name, "spheres")))  # each scenario through its accuracy chain
            poses, codes = [], []
            for frame, res in replay_lines(pipe, sc.header, lines, every=rate):
                poses.append(pose_record(pose_frame(frame, res)))
                codes += [e.code for e in res.events]
            rows.append(
                {
                    "scenario": name,
                    "rate": rate,
                    "frames": n_frames,
                    **evaluate_integrity(sc.truth, poses, codes).as_dict(),
                }
            )
    return rows


def bench_kalman(n_frames: int | None) -> list[dict]:
    variants = {
        "paper (fixed noise, Appendix A)": {"tracker": {"model": "paper"}},
        "white-noise acceleration 400 mm/s^2": {"tracker": {"model": "white_noise_acceleration"}},
        "IMM 5 / 400 mm/s^2 (default)": {"tracker": {"model": "imm"}},
    }
    out = _evaluate("spheres-linear", "spheres", n_frames, **variants)
    return [{"model": k, "frames": v[2], **v[0].as_dict()} for k, v in out.items()]


def bench_metrics(n_frames: int = 20000, lines_per_frame: int = 48, n_devices: int = 5) -> dict:
    """Cost of :class:`~smarttrack.server.prometheus.ServerMetrics` observations, in microseconds.

    A real frame (small protocol, assembled) and a FrameResult with the spheres chain's stage names and
    ``n_devices`` poses; per frame: ``lines_per_frame`` line observations (ingest), the frame's assembly
    observation and its sink observation (latency, 9 + 1 stage histograms, processed counter, devices).
    """
    from prometheus_client import generate_latest

    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.result import FrameResult
    from smarttrack.protocol.messages import DevicePose
    from smarttrack.server.prometheus import ServerMetrics
    from smarttrack.server.worker import Processed
    from smarttrack.simulation.scenarios import make_scenario
    from smarttrack.simulation.sequence import small_header

    sc = make_scenario("spheres-stationary", n_frames=1, header=small_header("bench-metrics"))
    (frame,) = _frames(sc.header, [line for _, line in sc.lines()])
    stages = [s.name for s in Pipeline(_chain("spheres")).stages]
    poses = tuple(
        DevicePose(i, (0.0, 0.0, 0.0), (0.0, 0.0), (0.0, 0.0, 0.0), 1.0, "tracking") for i in range(n_devices)
    )
    result = FrameResult(
        frame.header.measurement_uid,
        frame.frame,
        frame.plane,
        frame.time_s,
        poses,
        (),
        {name: 1.0 + i for i, name in enumerate(stages)},
        (),
        10.0,
    )
    p = Processed(item=frame, result=result, processing_ms=10.0, queue_wait_ms=0.05, depth_behind=0, n_dropped=0)
    m = ServerMetrics()
    published_ns = frame.last_line_ns + 10_000_000
    per_line, per_frame = [], []
    for _ in range(n_frames):
        t0 = time.perf_counter_ns()
        for _ in range(lines_per_frame):
            m.line_received("scanner0")
        t1 = time.perf_counter_ns()
        m.frame_assembled("scanner0", frame, None, 0)
        m.frame_published("scanner0", p, published_ns)
        t2 = time.perf_counter_ns()
        per_line.append((t1 - t0) / lines_per_frame / 1e3)
        per_frame.append((t2 - t1) / 1e3)
    scrape_ms = []
    for _ in range(50):
        t0 = time.perf_counter_ns()
        text = generate_latest(m.registry)
        scrape_ms.append((time.perf_counter_ns() - t0) / 1e6)
    total = [f + n * lines_per_frame for f, n in zip(per_frame, per_line, strict=True)]
    return {
        "frames": n_frames,
        "lines_per_frame": lines_per_frame,
        "stages": len(stages) + 1,
        "devices": n_devices,
        "line_us": {"p50": _pct(per_line, 50), "p99": _pct(per_line, 99)},
        "frame_us": {"p50": _pct(per_frame, 50), "p99": _pct(per_frame, 99)},
        "total_per_frame_us": {"p50": _pct(total, 50), "p99": _pct(total, 99)},
        "scrape_ms": {"p50": _pct(scrape_ms, 50), "p99": _pct(scrape_ms, 99)},
        "scrape_bytes": len(text),
    }


def _print_metrics(r: dict) -> None:
    print(
        f"\n== Prometheus observations: {r['frames']} frames of {r['lines_per_frame']} lines, {r['stages']} stage "
        f"histograms, {r['devices']} devices =="
    )
    for what, key in (
        ("per line (ingest)", "line_us"),
        ("per frame (assembly + sink)", "frame_us"),
        ("per frame, lines included", "total_per_frame_us"),
    ):
        print(f"{what:30s} p50 {r[key]['p50']:7.2f} us   p99 {r[key]['p99']:7.2f} us")
    print(
        f"{'one scrape':30s} p50 {r['scrape_ms']['p50']:7.2f} ms   p99 {r['scrape_ms']['p99']:7.2f} ms   "
        f"({r['scrape_bytes']} bytes)"
    )


def _print_speed(s: dict) -> None:
    print(
        f"\n== speed: paper protocol, {s['frames']} frames (spheres-stationary, configs/spheres.toml); load average "
        f"{' / '.join(f'{v:.1f}' for v in s['load_average'])} =="
    )
    print(f"{'stage':24s} {'p50 ms':>8s} {'p99 ms':>8s} {'CPU p50':>8s}")
    for k, v in s["stage_ms"].items():
        print(f"{k:24s} {v['p50']:8.3f} {v['p99']:8.3f} {v['cpu_p50']:8.3f}")
    print(f"{'per frame (all stages)':24s} {s['total_ms']['p50']:8.3f} {s['total_ms']['p99']:8.3f}")
    print(
        f"{'compute floor':24s} {s['floor_ms']['p50']:8.3f} {s['floor_ms']['p99']:8.3f}"
        f"   (one finufft execute of the frame's {s['floor_n_trans']} transforms, measured after each frame)"
    )
    tc, fc = s["total_cpu_ms"], s["floor_cpu_ms"]
    print(
        f"{'thread CPU: per frame':24s} {tc['p50']:8.3f} {tc['p99']:8.3f}   floor {fc['p50']:.3f} / {fc['p99']:.3f}: "
        f"{tc['p50'] / fc['p50']:.2f}x the floor (p50)"
    )
    print(
        f"ratio to floor (p50): {s['ratio_p50']:.2f}x   offline replay throughput: {s['throughput_fps']:.0f} frames/s"
        f" ({1e3 / s['throughput_fps'] / s['floor_ms']['p50']:.2f}x the floor)   configure: {s['configure_s']:.2f} s"
    )


def main(argv: list[str] | None = None) -> int:
    prefer_passive_wait()  # as smart-server runs its pipelines, and before finufft loads
    parser = argparse.ArgumentParser(prog="smarttrack.client.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=None, help="frames per accuracy scenario (default: each's own)")
    parser.add_argument("--speed-frames", type=int, default=48, help="frames of the speed stream (default 48)")
    parser.add_argument("--only", default="speed,tracker,mrd,eps,accuracy,kalman,lag", help="sections to run")
    parser.add_argument("--scenarios", default="", help="comma-separated subset of the accuracy table")
    parser.add_argument(
        "--tracker-baseline",
        default="",
        metavar="REV",
        help="tracker section: also this checkout's tracker stage against git revision REV's on the same frames "
        "(identical output, thread CPU p50 / p99 and the ratio, alternating)",
    )
    parser.add_argument(
        "--speed-baseline",
        default="",
        metavar="REV",
        help="speed section: also git revision REV's pipelines/ line by line in the same loop (last line -> pose "
        "and each stage's thread CPU at the frame's end, this checkout against REV)",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    parser.add_argument("--crlb-snr", default="10,15,20,25,40,60", help="SNRs of the crlb section")
    parser.add_argument("--crlb-figure", metavar="FILE", help="crlb section: also draw error and ratio vs SNR")
    parser.add_argument(
        "--crlb-floor",
        action="store_true",
        help="crlb section: also split ml_refinement's noise-free floor into its causes (bench_ml_floor)",
    )
    parser.add_argument("--lag-snr", type=float, default=25.0, help="SNR of the lag section (default 25)")
    parser.add_argument(
        "--lag-mismatch", default=None, help="lag section: a template mismatch of every scenario (e.g. radius-80)"
    )
    parser.add_argument(
        "--mismatch-variants", default="", help="mismatch section: comma-separated chain variants (default all)"
    )
    parser.add_argument("--mismatch-seeds", default="0,1", help="mismatch section: scenario seeds (default 0,1)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    sections = {s.strip() for s in args.only.split(",") if s.strip()}
    report: dict = {}
    t_start = time.perf_counter()
    if "speed" in sections:
        report["speed"] = bench_speed(args.speed_frames)
        _print_speed(report["speed"])
        report["incremental"] = bench_incremental(args.speed_frames, baseline=args.speed_baseline)
        _print_incremental(
            report["incremental"], report["speed"]["floor_ms"]["p50"], report["speed"]["floor_cpu_ms"]["p50"]
        )
    if "tracker" in sections:
        frames = tracker_frames(args.speed_frames)
        report["tracker"] = bench_tracker(args.speed_frames, frames=frames)
        _print_tracker(report["tracker"])
        report["tracker_fisher"] = bench_tracker(args.speed_frames, measurement_noise="fisher", frames=frames)
        _print_tracker(report["tracker_fisher"])
        if args.tracker_baseline:
            from . import tracker_bench

            names = [s for s in args.scenarios.split(",") if s]
            # --scenarios: those of the accuracy table, each through its shipped chain
            pairs = tuple((c.scenario, c.chain) for c in load_cases() if c.scenario in names) if names else None
            report["tracker_baseline"] = tracker_bench.bench_against(
                args.tracker_baseline, args.speed_frames, pairs or tracker_bench.SCENARIOS
            )
            tracker_bench.print_against(report["tracker_baseline"])
    if "mrd" in sections:
        report["mrd"] = bench_mrd(args.speed_frames)
        _print_mrd(report["mrd"])
    if "eps" in sections:
        report["eps"] = bench_eps(16)
        print("\n== finufft eps, chosen by measurement (PC stage, 16 frames; 5 strongest peaks vs eps 1e-6) ==")
        for r in report["eps"]:
            print(
                f"eps {r['eps']:7.0e}   PC p50 {r['pc_ms_p50']:6.3f} ms   "
                f"max peak shift {r['max_peak_shift_px']:.4f} px"
            )
    if "accuracy" in sections:
        names = [s for s in args.scenarios.split(",") if s] or None
        report["accuracy"] = bench_accuracy(args.frames, names)
        print("\n== accuracy against ground truth (error vs truth at frame mid-time) ==")
        print(
            f"{'scenario':20s} {'frames':>6s} {'mean':>6s} {'p95':>6s} {'max':>6s} {'swaps':>5s} {'lost':>5s} "
            f"{'reacq':>5s}  goal"
        )
        for r in report["accuracy"]:
            print(
                f"{r['scenario']:20s} {r['frames']:6d} {r['mean_mm']:6.3f} {r['p95_mm']:6.3f} {r['max_mm']:6.3f} "
                f"{r['identity_swaps']:5d} {r['frames_lost']:5d} {r['max_reacquire_frames']:5d}  {r['goal']}"
                f"  [{'PASS' if r['pass'] else 'FAIL'}]"
            )
        print("(mm; lost = frames with a device > 2 mm off or lost; reacq = longest loss in frames)")
    if "kalman" in sections:
        report["kalman"] = bench_kalman(args.frames)
        print("\n== Kalman motion model on spheres-linear (40 mm/s back and forth) ==")
        for r in report["kalman"]:
            print(
                f"{r['model']:38s} mean {r['mean_mm']:6.3f}  p95 {r['p95_mm']:6.3f}  max {r['max_mm']:6.3f} mm  "
                f"lost {r['frames_lost']}  swaps {r['identity_swaps']}"
            )
    if "lag" in sections:
        from . import lag_bench

        report["lag"] = lag_bench.bench_lag(snr=args.lag_snr, n_frames=args.frames, mismatch=args.lag_mismatch)
        lag_bench.print_lag(report["lag"])
    if "metrics" in sections:
        report["metrics"] = bench_metrics()
        _print_metrics(report["metrics"])
    if "integrity" in sections:
        scen = [s for s in args.scenarios.split(",") if s] or ["spheres-linear", "spheres-chaos"]
        report["integrity"] = bench_integrity(args.frames or 128, [1, 6], scen)
        print("\n== integrity: input k times faster than the server (every k-th frame processed) ==")
        print(
            f"{'scenario':16s} {'k':>2s} {'posed':>5s} {'reports':>7s} {'tracking':>8s} {'off>2mm':>7s} "
            f"{'p50':>6s} {'p99':>6s} {'max':>6s} {'silent':>6s} {'resets':>6s} {'diverged':>8s}"
        )
        for r in report["integrity"]:
            print(
                f"{r['scenario']:16s} {r['rate']:2d} {r['frames_posed']:5d} {r['device_reports']:7d} "
                f"{r['tracking_reports']:8d} {r['tracking_off']:7d} {r['tracking_p50_mm']:6.3f} "
                f"{r['tracking_p99_mm']:6.3f} {r['tracking_max_mm']:6.3f} {r['silent_swaps']:6d} "
                f"{r['identity_resets']:6d} {r['diverged']:8d}"
            )
        print(
            "(mm, error of `tracking` reports to the nearest true device; silent = id moved to another device "
            "without identity_reset)"
        )
    if "resume" in sections:
        from . import resume_bench

        report["resume"] = resume_bench.bench_resume(*([args.scenarios.split(",")[0]] if args.scenarios else []))
        resume_bench.print_resume(report["resume"])
    if "crlb" in sections:
        from . import crlb_bench

        scen = [s for s in args.scenarios.split(",") if s] or list(crlb_bench.DEFAULT_SCENARIOS)
        snrs = [float(v) for v in args.crlb_snr.split(",") if v]
        report["crlb"] = crlb_bench.bench_crlb(scen, snrs, args.frames)
        crlb_bench.print_crlb(report["crlb"])
        if args.crlb_figure:
            crlb_bench.plot_crlb(report["crlb"], args.crlb_figure)
            print(f"figure: {args.crlb_figure}")
        report["crlb_interference"] = crlb_bench.bench_interference(scen[0])
        crlb_bench.print_interference(report["crlb_interference"])
        report["crlb_ml_cost"] = crlb_bench.bench_ml_cost(scen[0])
        crlb_bench.print_ml_cost(report["crlb_ml_cost"])
        if args.crlb_floor:
            floor = crlb_bench.bench_ml_floor(scen[0], args.frames or 16)
            crlb_bench.print_ml_floor(floor)
            report["crlb_ml_floor"] = {
                **floor,
                "rows": [{k: v for k, v in r.items() if k != "errors"} for r in floor["rows"]],
            }
    if "mismatch" in sections:
        from . import mismatch_bench

        keys = [s for s in args.scenarios.split(",") if s] or None
        variants = [s.strip() for s in args.mismatch_variants.split(",") if s.strip()] or None
        seeds = [int(v) for v in args.mismatch_seeds.split(",") if v.strip()]
        report["mismatch"] = mismatch_bench.bench_mismatch(keys, variants, args.frames, seeds)
        mismatch_bench.print_mismatch(report["mismatch"])
    print(f"\nbench took {time.perf_counter() - t_start:.0f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
