"""Template provider measurements for a device and a header: build time, ``spokes()`` cost and accuracy.

``smart-client templates --device sphere|needle --bench [--quick]`` runs them on the paper protocol and prints:

- the table build (:func:`~smarttrack.forward.provider.build_table`) against today's per-profile template
  (:func:`~smarttrack.forward.templates.build_template`);
- the cost of ``spokes()`` for 12 spokes x 4 echoes, on table angles and centres and off them;
- the interpolation error against exact FORECAST (:class:`~smarttrack.forward.templates.DevicePerturbation`
  at the same k and times): in angle at random off-table angles for several ``n_theta`` and both kernels,
  and along the readout for spokes whose k = 0 is off the table's, split into the interpolation and the
  sample-time mismatch. Errors are ``||T - T_exact|| / ||T_exact||`` over all the spokes of an echo.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from smarttrack.protocol.messages import SequenceHeader
from smarttrack.protocol.trajectory import radial_trajectory

from .devices import DeviceModel
from .provider import TableSettings, TemplateProvider, build_table, choose_n_theta, nyquist_n_theta
from .templates import DevicePerturbation, TemplateTable, build_template
from .timing import sample_times_s

__all__ = ["bench_build", "bench_spokes", "bench_accuracy", "format_report"]


def bench_build(device: DeviceModel, header: SequenceHeader, repeats: int = 1) -> dict:
    """Median wall time of the table build and of the per-profile template (:func:`build_template`), plane 0."""
    tables, templates = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        table = build_table(device, header)
        tables.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        build_template(DevicePerturbation(device, header))
        templates.append(time.perf_counter() - t0)
    return {
        "device": device.name,
        "table_s": statistics.median(tables),
        "template_s": statistics.median(templates),
        "table_shape": list(table.samples.shape),
        "table_mb": table.samples.nbytes / 2**20,
        "nyquist_n_theta": nyquist_n_theta(header, TableSettings().grid, table.pad),
    }


def _sliced(table: TemplateTable, step: int) -> TemplateTable:
    """Every ``step``-th row of a table: the table of ``n_theta / step`` angles, without rebuilding it."""
    settings = {**table.settings, "n_theta": table.n_theta // step}
    return TemplateTable(
        np.ascontiguousarray(table.samples[:, ::step]),
        table.echoes,
        table.centers,
        table.pad,
        table.device,
        table.device_params,
        table.header_hash,
        table.plane,
        table.header_fields,
        settings,
    )


def bench_spokes(provider: TemplateProvider, repeats: int = 200) -> dict:
    """Median cost of ``spokes()`` for 12 spokes x all echoes: header spokes, off-table angles, off-centre."""
    header = provider.header
    rng = np.random.default_rng(0)
    p = header.profiles_per_frame
    centers = np.array([[header.echo_center(e)] * p for e in range(header.n_echoes)])
    cases = {
        "table_angles_ms": (np.asarray(header.angles_rad[:p]), centers),
        "off_table_angles_ms": (rng.uniform(0, 2 * np.pi, p), centers),
        "off_table_angles_and_centres_ms": (rng.uniform(0, 2 * np.pi, p), centers + rng.uniform(-1, 1, centers.shape)),
    }
    out = {}
    for name, (angles, c) in cases.items():
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            provider.spokes(0, angles, c)
            times.append((time.perf_counter_ns() - t0) / 1e6)
        out[name] = statistics.median(times)
    out["per_spoke_us"] = 1e3 * max(out.values()) / p
    return out


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def bench_accuracy(device: DeviceModel, header: SequenceHeader, n_angles: int = 24, steps=(16, 8, 4, 2, 1)) -> dict:
    """Interpolation error against exact FORECAST, plane 0 (see the module docstring).

    One table of ``4 x choose_n_theta`` angles is built; the coarser tables are its every ``step``-th rows.
    """
    base = TableSettings()
    n_fine = 4 * choose_n_theta(header, base.grid, base.pad)
    t0 = time.perf_counter()
    physics = DevicePerturbation(device, header)
    fine = build_table(device, header, settings=TableSettings(n_theta=n_fine))
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    n = header.n_samples
    angles = rng.uniform(0, 2 * np.pi, n_angles)
    # Off-centre spokes on table angles (so only the readout is interpolated): k = 0 shifted by `shifts`.
    shifts = np.array([0.25, 0.5, 1.0, 2.0])
    on_table = 2 * np.pi * rng.integers(0, n_fine // max(steps), 6) / (n_fine // max(steps))
    out: dict = {"device": device.name, "build_s": build_s, "n_angles": n_angles, "angle": {}, "center": {}}
    exact_angle, exact_center, exact_center_table_time = [], [], []
    for e in range(header.n_echoes):
        c = header.echo_center(e)
        times = sample_times_s(header)[e]
        k_a = radial_trajectory(angles, n, c)
        k_c = np.concatenate([radial_trajectory(on_table, n, c + d) for d in shifts])
        # The readout interpolation keeps each sample's time; what it approximates is the table's sample at
        # the same k, i.e. acquired (c_table - c_spoke) samples earlier or later.
        dwell = times[1] - times[0]
        t_table = np.concatenate([np.broadcast_to(times - d * dwell, (on_table.size, n)) for d in shifts])
        k = np.concatenate([k_a, k_c, k_c])
        t = np.concatenate([np.broadcast_to(times, (n_angles + k_c.shape[0], n)), t_table])
        got = physics.echo(e, k, t)
        exact_angle.append(got[:n_angles])
        exact_center.append(got[n_angles : n_angles + k_c.shape[0]])
        exact_center_table_time.append(got[n_angles + k_c.shape[0] :])
    for step in steps:
        table = _sliced(fine, step) if step > 1 else fine
        for kind in ("linear", "cubic"):
            prov = TemplateProvider(header, [table], interpolation=kind)
            centers = np.array([[header.echo_center(e)] * n_angles for e in range(header.n_echoes)])
            t = prov.spokes(0, angles, centers)
            out["angle"][f"{kind}_n_theta_{table.n_theta}"] = [_rel(t[e], exact_angle[e]) for e in range(len(t))]
    prov = TemplateProvider(header, [fine])
    for j, d in enumerate(shifts):
        sl = slice(j * on_table.size, (j + 1) * on_table.size)
        centers = np.array([[header.echo_center(e) + d] * on_table.size for e in range(header.n_echoes)])
        t = prov.spokes(0, on_table, centers)
        out["center"][f"shift_{d}"] = {
            "total": [_rel(t[e], exact_center[e][sl]) for e in range(len(t))],
            "interpolation": [_rel(t[e], exact_center_table_time[e][sl]) for e in range(len(t))],
            "sample_time": [_rel(exact_center_table_time[e][sl], exact_center[e][sl]) for e in range(len(t))],
        }
    return out


def _fmt(values) -> str:
    return " ".join(f"{v:.1e}" for v in values)


def format_report(build: dict, spokes: dict, accuracy: dict | None) -> list[str]:
    """Printable lines of :func:`bench_build`, :func:`bench_spokes` and :func:`bench_accuracy` results."""
    lines = [
        f"{build['device']}: table {build['table_shape']} ({build['table_mb']:.1f} MB, Nyquist "
        f"{build['nyquist_n_theta']:.0f} angles) built in {build['table_s']:.2f} s; per-profile template "
        f"{build['template_s']:.2f} s",
        "spokes(), 12 spokes x all echoes: " + ", ".join(f"{k} {v:.3f}" for k, v in spokes.items()),
    ]
    if accuracy is not None:
        lines.append(f"accuracy ({accuracy['n_angles']} random angles; relative error per echo):")
        lines += [f"  angle {name}: {_fmt(errs)}" for name, errs in accuracy["angle"].items()]
        lines += [
            f"  centre {name} samples: " + "; ".join(f"{k} {_fmt(v)}" for k, v in parts.items())
            for name, parts in accuracy["center"].items()
        ]
    return lines
