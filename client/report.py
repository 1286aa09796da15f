"""Live-run reports: latency statistics and histogram, server memory over time, accuracy plots.

Used by ``smart-client soak`` and the demo. End-to-end latency of a frame = the scanner-side ``sent_ns`` of
its last line -> the moment its PoseFrame arrived at the client; both are ``time.time_ns()`` of the same
host, so no clock offset enters.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from smarttrack.protocol.messages import PoseFrame
from smarttrack.server.metrics import percentiles_ms

from .outputs import Received
from .plotting import pyplot

log = logging.getLogger(__name__)


def read_rss_kb(pid: int) -> int | None:
    """Resident set size of process ``pid`` in KiB from ``/proc/<pid>/status`` (None if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    return None


def rss_growth(samples: Sequence[tuple[float, int]], warmup_s: float) -> dict[str, float | None]:
    """RSS at the end of warm-up, at the end and the relative growth in between (samples: (t_s, KiB))."""
    after = [(t, kb) for t, kb in samples if t >= warmup_s]
    if len(after) < 2:
        return {"rss_warm_kb": None, "rss_end_kb": None, "rss_max_kb": None, "growth_pct": None}
    warm = float(np.median([kb for _, kb in after[:5]]))
    end = float(np.median([kb for _, kb in after[-5:]]))
    return {
        "rss_warm_kb": warm,
        "rss_end_kb": end,
        "rss_max_kb": float(max(kb for _, kb in after)),
        "growth_pct": 100.0 * (end - warm) / warm if warm else None,
    }


def end_to_end_latency_ms(poses: Sequence[Received], last_sent_ns: Mapping[tuple[int, int], int]) -> np.ndarray:
    """Per received PoseFrame: receive time minus the sent time of its frame's last line (ms)."""
    out = []
    for r in poses:
        p: PoseFrame = r.message
        sent = last_sent_ns.get((p.plane, p.frame))
        if sent is not None:
            out.append((r.received_ns - sent) / 1e6)
    return np.asarray(out, dtype=np.float64)


def server_latency_ms(poses: Sequence[Received]) -> np.ndarray:
    """Server-side latency of each PoseFrame: last line received -> pose published (ms)."""
    return np.asarray(
        [(r.message.latency.published_ns - r.message.latency.last_line_received_ns) / 1e6 for r in poses],
        dtype=np.float64,
    )


def latency_summary(values_ms: np.ndarray) -> dict[str, float]:
    return percentiles_ms(values_ms.tolist(), qs=(50.0, 90.0, 99.0))


def plot_latency_histogram(e2e_ms: np.ndarray, server_ms: np.ndarray, path: Path, title: str) -> Path:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7, 4))
    hi = float(np.percentile(e2e_ms, 99.9)) * 1.2 if e2e_ms.size else 1.0
    bins = np.linspace(0.0, max(hi, 1.0), 80)
    if e2e_ms.size:
        ax.hist(
            np.clip(e2e_ms, 0, bins[-1]), bins=bins, alpha=0.7, label="end to end (last line sent -> pose received)"
        )
    if server_ms.size:
        ax.hist(np.clip(server_ms, 0, bins[-1]), bins=bins, alpha=0.6, label="server (last line received -> pose sent)")
    for q, ls in ((50, "--"), (99, ":")):
        if e2e_ms.size:
            v = float(np.percentile(e2e_ms, q))
            ax.axvline(v, color="k", ls=ls, lw=1, label=f"end to end p{q} = {v:.1f} ms")
    ax.set_xlabel("latency (ms)")
    ax.set_ylabel("frames")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_rss(samples: Sequence[tuple[float, int]], path: Path, warmup_s: float) -> Path:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7, 3))
    if samples:
        t, kb = np.asarray(samples, dtype=np.float64).T
        ax.plot(t, kb / 1024.0)
    ax.axvline(warmup_s, color="k", ls="--", lw=1, label="end of warm-up")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("server RSS (MiB)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_position_error(
    times_s: np.ndarray,
    truth: np.ndarray,
    estimate: np.ndarray,
    path: Path,
    axis_names: Sequence[str] = ("x", "y", "z"),
) -> Path:
    """Tracked vs true position per coordinate and the error per device over time.

    ``truth``/``estimate``: (n_frames, n_devices, d) mm, tracks already matched to devices.
    """
    plt = pyplot()

    d = truth.shape[-1]
    fig, axes = plt.subplots(d + 1, 1, figsize=(8, 2.0 * (d + 1)), sharex=True)
    colors = plt.get_cmap("tab10")
    for k in range(d):
        ax = axes[k]
        for dev in range(truth.shape[1]):
            ax.plot(times_s, truth[:, dev, k], "-", color=colors(dev % 10), lw=1)
            ax.plot(times_s, estimate[:, dev, k], ".", color=colors(dev % 10), ms=2)
        ax.set_ylabel(f"{axis_names[k]} (mm)")
    err = np.linalg.norm(estimate - truth, axis=-1)
    for dev in range(truth.shape[1]):
        axes[-1].plot(times_s, err[:, dev], color=colors(dev % 10), lw=1, label=f"device {dev}")
    axes[-1].set_ylabel("error (mm)")
    axes[-1].set_xlabel("acquisition time (s)")
    axes[-1].legend(fontsize=7, ncol=min(5, truth.shape[1]))
    axes[0].set_title("tracked (dots) vs true (lines) position")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_report(report: Mapping[str, Any]) -> str:
    """Plain-text rendering of a soak/demo report dict (nested maps become indented blocks)."""
    lines: list[str] = []

    def emit(d: Mapping[str, Any], indent: int) -> None:
        for k, v in d.items():
            if isinstance(v, Mapping):
                lines.append(" " * indent + f"{k}:")
                emit(v, indent + 2)
            elif isinstance(v, float):
                lines.append(" " * indent + f"{k}: {v:.3f}")
            else:
                lines.append(" " * indent + f"{k}: {v}")

    emit(report, 0)
    return "\n".join(lines) + "\n"
