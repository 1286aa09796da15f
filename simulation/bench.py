"""Simulation benchmarks: template build time at the paper's protocol and stream speed vs real time.

``python -m smarttrack.simulation.bench [--repeats N] [--quick]`` prints medians; :func:`run_benchmarks`
returns them for the project's bench runner. Targets: sphere template <= 10 s and needle tip
<= 30 s on 2 cores, stream >= 5x real time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from smarttrack.forward.devices import make_device
from smarttrack.forward.spins import SimulationGrid, device_spins
from smarttrack.forward.templates import DevicePerturbation, build_template
from smarttrack.forward.timing import sample_times_s, white_marker_kz_rad_per_mm

from .scenarios import make_scenario
from .sequence import paper_header

__all__ = ["bench_template", "bench_stream", "run_benchmarks", "main"]


def bench_template(device_name: str, repeats: int = 3, **params) -> dict:
    """Median build time of a template at the paper's protocol and grid, and its split into stages."""
    from smarttrack.forward.forecast import forecast_echo
    from smarttrack.protocol.trajectory import radial_trajectory

    header = paper_header()
    device = make_device(device_name, **params)
    totals, fields, transforms = [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        build_template(DevicePerturbation(device, header))
        totals.append(time.perf_counter() - t0)
        # The stages again, timed apart: field (rasterize + dipole kernel) and one echo's type-3 transform.
        t0 = time.perf_counter()
        spins = device_spins(device, header, 0, SimulationGrid())
        fields.append(time.perf_counter() - t0)
        k = radial_trajectory(np.asarray(header.angles_rad), header.n_samples)
        keep = (spins.fraction < 1).ravel()
        t0 = time.perf_counter()
        forecast_echo(
            (spins.weight * (1 - spins.fraction)).ravel()[keep],
            spins.positions_px().reshape(-1, 2)[keep],
            np.broadcast_to(spins.z_mm, spins.shape).ravel()[keep],
            spins.offres_hz.ravel()[keep],
            k,
            np.broadcast_to(sample_times_s(header)[3], k.shape[:-1]),
            white_marker_kz_rad_per_mm(header)[3],
        )
        transforms.append(time.perf_counter() - t0)
    return {
        "name": f"template_{device_name}_paper_s",
        "median_s": statistics.median(totals),
        "field_s": statistics.median(fields),
        "per_echo_transform_s": statistics.median(transforms),
        "n_spins": int(np.prod(spins.shape)),
        "max_offres_khz": float(np.abs(spins.offres_hz).max() / 1e3),
    }


def bench_stream(scenario: str = "spheres-stationary", n_frames: int = 48, repeats: int = 3) -> dict:
    """Stream speed at the paper's protocol: first pass (simulating the device neighbourhoods) and after."""
    sc = make_scenario(scenario, n_frames=n_frames)
    t0 = time.perf_counter()
    n = sum(1 for _ in sc.lines())
    first = time.perf_counter() - t0
    steady = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in sc.lines():
            pass
        steady.append(time.perf_counter() - t0)
    med = statistics.median(steady)
    return {
        "name": f"stream_{scenario}_x_realtime",
        "lines": n,
        "scan_s": sc.duration_s,
        "first_pass_s": first,
        "neighbourhoods_s": sc.simulator.state_seconds,
        "steady_s": med,
        "x_realtime_steady": sc.duration_s / med,
        "x_realtime_first_pass": sc.duration_s / first,
        "ms_per_frame": 1e3 * med / n_frames,
    }


def run_benchmarks(repeats: int = 3, quick: bool = False) -> list[dict]:
    """All simulation benchmarks; ``quick`` uses one repeat and a short stream."""
    r = 1 if quick else repeats
    return [
        bench_template("sphere", repeats=r),
        bench_template("needle", repeats=r, direction=(0.0, 0.0, 1.0)),
        bench_template("needle", repeats=r, direction=(np.sqrt(0.5), 0.0, np.sqrt(0.5))),
        bench_stream("spheres-stationary", n_frames=16 if quick else 48, repeats=r),
        bench_stream("needle-straight", n_frames=16 if quick else 48, repeats=r),
    ]


def _print(results: list[dict]) -> None:
    for res in results:
        name = res["name"]
        rest = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in res.items() if k != "name")
        print(f"{name}: {rest}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m smarttrack.simulation.bench", description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    _print(run_benchmarks(args.repeats, args.quick))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
