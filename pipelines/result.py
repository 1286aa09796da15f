"""What one processed frame gives: the :class:`FrameResult` of a Pipeline and its PoseFrame message.

Kept apart from the chain so that whoever publishes or records results (the server, offline replay, the
benchmarks) builds the same PoseFrame from a FrameResult without reaching into the replay module.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from smarttrack.protocol.messages import DevicePose, Event, Image, Latency, PlaneRequest, PoseFrame

from .frame import Frame

__all__ = ["STALE_AFTER_MS", "FrameResult", "is_stale", "pose_frame"]


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What one frame produced: poses, images to publish, per-stage wall time (ms), events, and the plane
    moves a ``plane_follow`` stage asks for (published on ``plane_request``; empty for a failed frame)."""

    measurement_uid: str
    frame: int
    plane: int
    time_s: float
    poses: tuple[DevicePose, ...]
    images: tuple[Image, ...]
    stage_ms: dict[str, float]
    events: tuple[Event, ...]
    processing_ms: float
    outputs: dict[str, Any] = field(default_factory=dict, repr=False)
    plane_requests: tuple[PlaneRequest, ...] = ()
    # Which reconstruction served the frame: "incremental" (gridded line by line) or "whole_frame:<why>"
    # (pipelines/incremental.py); empty for a chain without phase_correlation.
    recon_path: str = ""
    # The work after the poses (Pipeline.after_pose: images), ms; processing_ms is the poses' own.
    after_pose_ms: float = 0.0


STALE_AFTER_MS = 500.0  # a pose published later than this after its frame's last line is marked stale


def pose_frame(
    frame: Frame,
    result: FrameResult,
    published_ns: int | None = None,
    processing_ms: float | None = None,
    stale_after_ms: float | None = None,
) -> PoseFrame:
    """The PoseFrame message of one processed frame (offline replay and the server alike).

    ``processing_ms`` defaults to the pipeline's own time; the server passes its worker's measurement.
    With ``stale_after_ms`` (the server: :data:`STALE_AFTER_MS`), a frame published more than that after its
    last line arrived has ``stale`` set: its positions are where the devices were, not where they are.
    Offline replay leaves it out (no live clock to be late against). ``bridged`` is the frame's
    (:attr:`Frame.bridged`).
    """
    published_ns = time.time_ns() if published_ns is None else published_ns
    return PoseFrame(
        measurement_uid=result.measurement_uid,
        frame=result.frame,
        plane=result.plane,
        acquisition_time_s=result.time_s,
        devices=result.poses,
        latency=Latency(
            last_line_received_ns=frame.last_line_ns,
            published_ns=published_ns,
            processing_ms=result.processing_ms if processing_ms is None else processing_ms,
        ),
        stale=stale_after_ms is not None and is_stale(frame.last_line_ns, published_ns, stale_after_ms),
        bridged=frame.bridged,
    )


def is_stale(last_line_ns: int, published_ns: int, stale_after_ms: float = STALE_AFTER_MS) -> bool:
    """Whether a frame whose last line arrived at ``last_line_ns`` is stale when published at ``published_ns``
    (offline replay of old recordings has no arrival time to compare: ``last_line_ns`` 0 is never stale)."""
    return bool(last_line_ns) and (published_ns - last_line_ns) / 1e6 > stale_after_ms
