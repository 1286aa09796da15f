"""``smart-client figures``: the paper's Figures 2-4 made from the simulator (matplotlib, Agg backend).

- ``fig2_echoes.png``: per-echo images of a steel sphere and a needle tip, anatomical echo 1 vs white-marker
  echoes 2-4; FORECAST simulation (uniform background) next to the simulated scan.
- ``fig3_contrast.png``: images and PC maps with anatomical contrast in all echoes vs white-marker contrast.
- ``fig4_undersampling.png``: images, PC maps and the running product over echoes, fully sampled vs one
  16x undersampled frame.

Figure modules register in :data:`FIGURES`; ``--only`` picks some.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .plotting import pyplot

log = logging.getLogger(__name__)

FIGURES: dict[str, Callable] = {}


def register_figure(name: str):
    def deco(fn):
        FIGURES[name] = fn
        return fn

    return deco


@dataclass
class Case:
    """A simulated stationary measurement of one device kind, its template and where to look."""

    name: str
    header: object
    kspace: np.ndarray  # (echoes, coils, profiles, samples) forward order, all profiles of plane 0
    template: object
    centre_px: np.ndarray  # (col, row) of the device to crop around
    frame_profiles: np.ndarray  # profiles of undersampled frame 0


def _case(scenario: str, small: bool, seed: int, anatomical_only: bool = False) -> Case:
    from smarttrack.forward.spins import SimulationGrid
    from smarttrack.forward.templates import DevicePerturbation, build_template
    from smarttrack.protocol.messages import AcqFlag
    from smarttrack.protocol.trajectory import forward_order
    from smarttrack.simulation.scenarios import make_scenario
    from smarttrack.simulation.sequence import frame_profiles, paper_header, small_header

    extra = {"white_marker_first_echo": 4} if anatomical_only else {}
    header = small_header(**extra) if small else paper_header(f"fig-{scenario}", **extra)
    sc = make_scenario(scenario, n_frames=header.acceleration, seed=seed, header=header)
    ks = np.zeros((header.n_echoes, header.n_coils, header.n_profiles, header.n_samples), np.complex64)
    for _, ln in sc.lines():
        ks[ln.idx.contrast, :, ln.idx.kspace_encode_step_1] = forward_order(ln.data, ln.has(AcqFlag.IS_REVERSE))
    grid = SimulationGrid(spacing_mm=0.15, box_mm=(25.0, 25.0))
    tpl = build_template(DevicePerturbation(sc.device, header, grid=grid))
    centre = sc.truth.frames[0].plane_mm[0] / np.array(header.pixel_mm) + np.array(header.matrix) // 2
    return Case(scenario, header, ks, tpl, centre, frame_profiles(header, 0))


def _recon(header, data: np.ndarray, profiles: np.ndarray) -> np.ndarray:
    """Density-compensated adjoint NUFFT of ``(..., len(profiles), n_samples)`` -> ``(..., ny, nx)``."""
    from smarttrack.pipelines.density import pipe_menon_dcf
    from smarttrack.pipelines.nufft import nufft_adjoint
    from smarttrack.protocol.trajectory import radial_trajectory

    k = radial_trajectory(np.asarray(header.angles_rad), header.n_samples)[profiles]
    w = pipe_menon_dcf(k, header.matrix)
    lead = data.shape[:-2]
    flat = (data * w).reshape(-1, len(profiles), header.n_samples).astype(np.complex64)
    ny, nx = header.matrix[1], header.matrix[0]
    return nufft_adjoint(k, flat, (ny, nx)).reshape(*lead, ny, nx)


def _pc_maps(case: Case, profiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coil-combined echo images and PC maps ``(echoes, ny, nx)`` from the given profiles."""
    from smarttrack.pipelines.correlation import coil_combine_sos, phase_correlate

    ks = case.kspace[:, :, profiles]
    images = coil_combine_sos(_recon(case.header, ks, profiles))
    pc = coil_combine_sos(_recon(case.header, phase_correlate(ks, case.template.kspace[:, profiles]), profiles))
    return images, pc


def _crop(img: np.ndarray, centre, half: int) -> np.ndarray:
    c, r = (int(round(v)) for v in centre)
    pad = np.pad(img, half, mode="constant")
    return pad[r : r + 2 * half, c : c + 2 * half]


def _show(ax, img, title=None, vmax=None):
    ax.imshow(img, cmap="gray", origin="lower", vmin=0, vmax=vmax if vmax is not None else np.percentile(img, 99.5))
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=8)


def _template_images(case: Case) -> np.ndarray:
    """Simulated per-echo magnitude images of the device in a uniform unit background (template + background)."""
    h = case.header
    img = _recon(h, case.template.kspace, np.arange(h.n_profiles))
    t2 = case.template.settings.get("t2star_ms") or np.inf
    for e in range(h.n_echoes):
        if e < h.white_marker_first_echo:
            img[e] += np.exp(-h.te_ms[e] / t2)  # the uniform background, which the template leaves out
    return np.abs(img)


@register_figure("fig2_echoes")
def fig2(cases: dict[str, Case], out: Path) -> Path:
    import matplotlib.pyplot as plt

    rows = []
    for key in ("spheres", "needle"):
        c = cases[key]
        sim = _template_images(c)
        scan, _ = _pc_maps(c, np.arange(c.header.n_profiles))
        mid = np.array(c.header.matrix) / 2
        rows.append((f"{key}: FORECAST", [_crop(s, mid, 12) for s in sim]))
        rows.append((f"{key}: simulated scan", [_crop(s, c.centre_px, 12) for s in scan]))
    n_e = len(rows[0][1])
    fig, axes = plt.subplots(len(rows), n_e, figsize=(2 * n_e, 2 * len(rows)))
    for i, (label, imgs) in enumerate(rows):
        vmax = np.percentile(np.stack(imgs), 99.5)
        for e, img in enumerate(imgs):
            _show(axes[i, e], img, f"echo {e + 1}" if i == 0 else None, vmax)
        axes[i, 0].set_ylabel(label, fontsize=8)
    fig.suptitle("Echo 1 anatomical, echoes 2-4 white marker (cf. paper Fig. 2)", fontsize=9)
    return _save(fig, out / "fig2_echoes.png")


@register_figure("fig3_contrast")
def fig3(cases: dict[str, Case], out: Path) -> Path:
    import matplotlib.pyplot as plt

    rows = []
    for key, label in (("spheres_anatomical", "anatomical"), ("spheres", "white marker")):
        c = cases[key]
        img, pc = _pc_maps(c, np.arange(c.header.n_profiles))
        rows.append((f"MRI, {label}", [_crop(x, c.centre_px, 24) for x in img]))
        rows.append((f"PC, {label}", [_crop(x, c.centre_px, 24) for x in pc]))
    n_e = len(rows[0][1])
    fig, axes = plt.subplots(len(rows), n_e, figsize=(2 * n_e, 2 * len(rows)))
    for i, (label, imgs) in enumerate(rows):
        for e, img in enumerate(imgs):
            _show(axes[i, e], img, f"echo {e + 1}" if i == 0 else None)
        axes[i, 0].set_ylabel(label, fontsize=8)
    fig.suptitle("Anatomical vs white-marker contrast, five steel markers (cf. paper Fig. 3)", fontsize=9)
    return _save(fig, out / "fig3_contrast.png")


@register_figure("fig4_undersampling")
def fig4(cases: dict[str, Case], out: Path) -> Path:
    import matplotlib.pyplot as plt

    rows = []
    for key in ("spheres", "needle"):
        c = cases[key]
        for label, profiles in (
            ("full", np.arange(c.header.n_profiles)),
            (f"{c.header.acceleration}x under", c.frame_profiles),
        ):
            img, pc = _pc_maps(c, profiles)
            prod = np.cumprod(pc / pc.reshape(pc.shape[0], -1).max(axis=1)[:, None, None], axis=0)
            half = 24
            rows.append((f"{key} {label}: MRI", [_crop(x, c.centre_px, half) for x in img]))
            rows.append((f"{key} {label}: PC", [_crop(x, c.centre_px, half) for x in pc]))
            rows.append((f"{key} {label}: product", [_crop(x, c.centre_px, half) for x in prod]))
    n_e = len(rows[0][1])
    fig, axes = plt.subplots(len(rows), n_e, figsize=(1.8 * n_e, 1.8 * len(rows)))
    for i, (label, imgs) in enumerate(rows):
        for e, img in enumerate(imgs):
            _show(axes[i, e], img, f"echo {e + 1}" if i == 0 else None)
        axes[i, 0].set_ylabel(label, fontsize=6)
    fig.suptitle(
        "Fully sampled vs one undersampled frame; product of PC maps up to each echo (cf. paper Fig. 4)", fontsize=8
    )
    return _save(fig, out / "fig4_undersampling.png")


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def make_figures(out: str | Path, *, small: bool = False, seed: int = 0, only: list[str] | None = None) -> list[Path]:
    """Simulate the cases and write the registered figures to ``out``; returns the written paths."""
    pyplot()  # Agg, or a clear error when matplotlib is missing
    names = list(FIGURES) if not only else only
    unknown = [n for n in names if n not in FIGURES]
    if unknown:
        raise ValueError(f"unknown figures {unknown}; known: {sorted(FIGURES)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    need = {"spheres": "spheres-stationary", "needle": "needle-stationary"}
    if "fig3_contrast" in names:
        need["spheres_anatomical"] = "spheres-stationary"
    cases = {}
    for key, scenario in need.items():
        t0 = time.perf_counter()
        cases[key] = _case(scenario, small, seed, anatomical_only=key.endswith("anatomical"))
        log.info("simulated %s (%s) in %.1f s", key, scenario, time.perf_counter() - t0)
    return [FIGURES[n](cases, out) for n in names]


def run(args: argparse.Namespace) -> int:
    try:
        paths = make_figures(args.out, small=args.small, seed=args.seed, only=args.only)
    except ValueError as exc:
        print(f"figures: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("figures", help="make the paper-style figures from the simulator", description=__doc__)
    p.add_argument("--out", default="docs/figures", metavar="DIR", help="output folder (default %(default)s)")
    p.add_argument("--small", action="store_true", help="the small 64 x 64 protocol (fast)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", action="append", metavar="NAME", help=f"only these figures ({', '.join(FIGURES)})")
    p.set_defaults(func=run)
