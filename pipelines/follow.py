"""Automatic slice tracking: the ``plane_follow`` stage moves the imaging planes with the tracked device tip.

The maths are plain functions (:func:`plane_correction`, :func:`clamp_move`); :class:`PlaneFollow` holds the
parameters and the per-plane state (what it last requested, when, and how often in a row the tip was off
centre) and turns the tracker's poses into :class:`~smarttrack.protocol.messages.PlaneRequest` messages in
``frame.outputs["plane_requests"]``, which the Pipeline puts in ``FrameResult.plane_requests`` and the
server publishes on ``<prefix>/<scanner>/plane_request``.

Only translations are requested: each plane keeps its orientation (read / phase / slice directions), so
the templates, which depend on the device's direction relative to the plane, stay valid. Turning a plane
along the needle axis would need templates of the new orientation (one table per orientation, built at
configure or on demand) or must be refused; this stage never asks for it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from smarttrack.protocol.messages import DevicePose, DeviceState, Level, PlaneGeometry, PlaneRequest

from .frame import Frame
from .registry import ChainContext, Stage, check, event, param, register_stage

__all__ = ["PlaneFollow", "clamp_move", "plane_correction"]


def plane_correction(geometry: PlaneGeometry, tip_mm: np.ndarray, in_plane: bool = False) -> np.ndarray:
    """(3,) scanner mm move of ``geometry``'s centre that puts ``tip_mm`` at the slab's through-plane centre.

    Along ``slice_dir`` only; with ``in_plane`` also along read and phase, so that the tip lands at the FOV
    centre too. The orientation is unchanged.
    """
    d = np.asarray(tip_mm, dtype=np.float64) - np.asarray(geometry.position_mm)
    if in_plane:
        return d
    n = np.asarray(geometry.slice_dir, dtype=np.float64)
    return (d @ n) * n


def clamp_move(move_mm: np.ndarray, limit_mm: float) -> tuple[np.ndarray, bool]:
    """``move_mm`` scaled down to length ``limit_mm`` when longer (direction kept); and whether it was."""
    move_mm = np.asarray(move_mm, dtype=np.float64)
    length = float(np.linalg.norm(move_mm))
    if length <= limit_mm:
        return move_mm, False
    return move_mm * (limit_mm / length), True


def _moved(geometry: PlaneGeometry, position_mm: np.ndarray) -> PlaneGeometry:
    x, y, z = (float(v) for v in position_mm)
    return replace(geometry, position_mm=(x, y, z))


@register_stage("plane_follow")
class PlaneFollow(Stage):
    """Keep the tracked tip of one device at the centre of each imaging slab by requesting plane moves.

    Per frame, for every followed plane, from the device's 3D track (scanner mm, as the tracker gives it for
    dual-plane chains): the tip's offset from the plane the stage last requested (or, before any, the
    plane the frames use). A request goes out when the offset is outside ``dead_band_mm`` in
    ``confirm_frames`` evaluations in a row on the same side, at most one per plane per ``min_interval_s``
    of acquisition time, moving the plane at most ``max_step_mm`` and never farther than
    ``max_offset_mm`` from its prescribed position (a cut request says so with ``plane_request_clamped``).

    Safety: nothing is requested while the device is not ``tracking`` (coasting, lost, re-acquired under a
    new identity, absent); a pause and its end are events. A direction along which the tip's position SD
    is above ``max_position_sd_mm`` is not followed (through-plane in a single-plane measurement, which
    does not measure it). A frame whose stages failed never reaches this stage (the Pipeline stops there and its
    result has no requests).
    """

    consumes = ("poses",)
    produces = ("plane_requests", "events")

    @dataclass(frozen=True)
    class Params:
        device: int = param(
            -1,
            "id of the device whose tip is followed; -1: the chain's only device "
            "(n_devices 1), whatever id the tracker gave it",
        )
        planes: tuple[int, ...] = param((), "planes to move (indices into the header's planes); empty: all")
        dead_band_mm: float = param(
            1.5,
            "no request while the tip is within this of the slab centre (mm); "
            "a tenth of the 15 mm slab: the white marker signal barely changes",
        )
        in_plane: bool = param(False, "also move the FOV centre onto the tip (in-plane translation)")
        in_plane_dead_band_mm: float = param(
            10.0, "with in_plane: no in-plane move while the tip is within this of the FOV centre (mm)"
        )
        max_step_mm: float = param(
            3.0,
            "largest move of a plane in one request (mm); a larger one is cut to "
            "this, with a plane_request_clamped event",
        )
        max_offset_mm: float = param(
            40.0,
            "farthest a plane may be moved from its prescribed position (mm); "
            "a request beyond is cut back, with a plane_request_clamped event",
        )
        min_interval_s: float = param(0.5, "at most one request per plane per this much acquisition time (s)")
        confirm_frames: int = param(
            2,
            "evaluations in a row with the tip off centre, on the same side, before "
            "a plane moves: one outlier that passed the tracker's gate moves nothing",
        )
        max_position_sd_mm: float = param(
            1.0,
            "a direction (through-plane, in-plane) along which the tip's "
            "position SD is above this (mm) is not followed",
        )

        def __post_init__(self) -> None:
            check(self.device >= -1, "device", f"must be a device id or -1, got {self.device}")
            check(all(0 <= p < 8 for p in self.planes), "planes", f"plane indices are 0..7, got {self.planes}")
            check(self.dead_band_mm >= 0, "dead_band_mm", f"must be >= 0, got {self.dead_band_mm}")
            check(
                self.in_plane_dead_band_mm >= 0,
                "in_plane_dead_band_mm",
                f"must be >= 0, got {self.in_plane_dead_band_mm}",
            )
            check(self.max_step_mm > 0, "max_step_mm", f"must be > 0, got {self.max_step_mm}")
            check(self.max_offset_mm >= 0, "max_offset_mm", f"must be >= 0, got {self.max_offset_mm}")
            check(self.min_interval_s >= 0, "min_interval_s", f"must be >= 0, got {self.min_interval_s}")
            check(self.confirm_frames >= 1, "confirm_frames", f"must be >= 1, got {self.confirm_frames}")
            check(self.max_position_sd_mm > 0, "max_position_sd_mm", f"must be > 0, got {self.max_position_sd_mm}")

    def configure(self, ctx: ChainContext) -> None:
        p = self.params
        n_planes = len(ctx.header.planes)
        bad = [i for i in p.planes if i >= n_planes]
        if bad:
            raise ValueError(f"stage {self.name!r}: planes {bad} not in the header's {n_planes} planes")
        if p.device == -1 and ctx.n_devices != 1:
            raise ValueError(
                f"stage {self.name!r}: device -1 (the only device) needs n_devices 1, "
                f"the chain has {ctx.n_devices}; name the device id"
            )
        self._planes = p.planes or tuple(range(n_planes))
        self._uid = ctx.header.measurement_uid
        self._prescribed = {i: ctx.header.planes[i] for i in self._planes}
        # What the stage last asked for, per plane: the next move starts from there, not from the plane the
        # frames still show (a scanner applies a request some frames later; starting from the old plane
        # would ask for the same move again and overshoot once both arrive).
        self._commanded: dict[int, PlaneGeometry] = dict(self._prescribed)
        self._observed: dict[int, PlaneGeometry] = dict(self._prescribed)
        self._last_request_s: dict[int, float] = {}
        self._off_count: dict[int, int] = dict.fromkeys(self._planes, 0)
        self._off_sign: dict[int, int] = dict.fromkeys(self._planes, 0)
        self._unfinished: set[int] = set()  # planes whose last move was cut by the step limit
        self._started = False  # the device has been tracking in some frame
        self._paused_since: int | None = None
        self._paused_frames = 0
        self.n_requests = 0
        self.n_clamped = 0
        self.n_refused = 0  # frames with no request because the device was not tracking
        self.n_uncertain = 0  # plane evaluations with a direction not followed: the tip too uncertain along it

    def _pose(self, frame: Frame) -> DevicePose | None:
        poses: tuple[DevicePose, ...] = frame.outputs.get("poses", ())
        if self.params.device == -1:
            return poses[0] if len(poses) == 1 else None
        return next((d for d in poses if d.id == self.params.device), None)

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        p = self.params
        events = frame.outputs.setdefault("events", [])
        requests: list[PlaneRequest] = []
        frame.outputs["plane_requests"] = requests
        pose = self._pose(frame)
        device = p.device if pose is None else pose.id
        why = "absent" if pose is None else pose.state if pose.state != DeviceState.TRACKING else None
        if why is not None and not self._started:
            self.n_refused += 1  # not tracked yet (the tracker initializes): nothing to pause
            return
        if why is not None:
            self.n_refused += 1
            self._paused_frames += 1
            if self._paused_since is None:
                self._paused_since = frame.frame
                events.append(
                    event(
                        Level.WARNING,
                        "plane_follow_paused",
                        f"device {device} is {why}: no plane requests until it is tracking",
                        device=device,
                        state=why,
                        frame=frame.frame,
                        plane=frame.plane,
                    )
                )
            # Nothing seen this frame counts towards a move: the confirmation starts again afterwards.
            for i in self._planes:
                self._off_count[i] = 0
            self._unfinished.clear()
            return
        self._started = True
        if self._paused_since is not None:
            events.append(
                event(
                    Level.INFO,
                    "plane_follow_resumed",
                    f"device {device} is tracking again",
                    device=device,
                    paused_frames=self._paused_frames,
                    frame=frame.frame,
                    plane=frame.plane,
                )
            )
            self._paused_since, self._paused_frames = None, 0
        assert pose is not None  # why is None only for a present, tracking device
        self._observe(frame, ctx)
        tip = np.asarray(pose.position_mm, dtype=np.float64)
        sd = np.asarray(pose.position_sd_mm if pose.position_sd_mm is not None else (0.0, 0.0, 0.0))
        for i in self._planes:
            req = self._request(i, tip, sd, frame, device, events)
            if req is not None:
                requests.append(req)

    def _observe(self, frame: Frame, ctx: ChainContext) -> None:
        """A plane whose frames show a geometry not seen before was moved by the scanner (our request applied,
        or the operator's own): later moves start from where it is."""
        i = frame.plane
        if i not in self._commanded:
            return
        seen = frame.geometry
        if seen != self._observed.get(i):
            self._observed[i] = seen
            self._commanded[i] = seen

    def _certain(self, sd_mm: np.ndarray, direction: np.ndarray | tuple[float, float, float]) -> bool:
        """Whether the tip is known to ``max_position_sd_mm`` along ``direction`` (per-axis SDs projected)."""
        return float(np.sqrt(np.sum((sd_mm * np.asarray(direction)) ** 2))) <= self.params.max_position_sd_mm

    def _request(
        self, i: int, tip: np.ndarray, sd_mm: np.ndarray, frame: Frame, device: int, events: list
    ) -> PlaneRequest | None:
        p = self.params
        current = self._commanded[i]
        # A direction along which the tip is not known well enough is not followed: through-plane in a
        # single-plane measurement (nothing measures it), or anywhere after a long coast.
        follow_through = self._certain(sd_mm, current.slice_dir)
        follow_lateral = (
            p.in_plane and self._certain(sd_mm, current.read_dir) and self._certain(sd_mm, current.phase_dir)
        )
        if not follow_through or (p.in_plane and not follow_lateral):
            self.n_uncertain += 1
        # A move cut by the step limit is finished without waiting for the dead band or a confirmation: the
        # plane stops at the centre, not at the band's edge.
        unfinished = i in self._unfinished
        band, in_band = (0.0, 0.0) if unfinished else (p.dead_band_mm, p.in_plane_dead_band_mm)
        through = plane_correction(current, tip)
        offset = float(np.asarray(current.slice_dir) @ through)
        move = through if follow_through and abs(offset) > band else np.zeros(3)
        if follow_lateral:
            lateral = plane_correction(current, tip, in_plane=True) - through
            if float(np.linalg.norm(lateral)) > in_band:
                move = move + lateral
        if float(np.linalg.norm(move)) < 1e-3:
            self._off_count[i] = 0
            self._unfinished.discard(i)
            return None
        sign = int(np.sign(offset)) if follow_through and abs(offset) > band else 0
        if sign != self._off_sign[i]:
            self._off_count[i] = 0
        self._off_sign[i] = sign
        self._off_count[i] += 1
        if self._off_count[i] < p.confirm_frames and not unfinished:
            return None
        last = self._last_request_s.get(i)
        if last is not None and frame.time_s - last < p.min_interval_s:
            return None
        wanted = float(np.linalg.norm(move))
        move, clamped = clamp_move(move, p.max_step_mm)
        if clamped:
            self._clamped(events, "step", wanted, p.max_step_mm, device, i, frame)
            self._unfinished.add(i)
        else:
            self._unfinished.discard(i)
        prescribed = np.asarray(self._prescribed[i].position_mm)
        target = np.asarray(current.position_mm) + move
        excursion, cut = clamp_move(target - prescribed, p.max_offset_mm)
        if cut:
            self._clamped(
                events, "range", float(np.linalg.norm(target - prescribed)), p.max_offset_mm, device, i, frame
            )
            target = prescribed + excursion
            clamped = True
            self._unfinished.discard(i)  # at the limit: nothing left to finish
            if float(np.linalg.norm(target - np.asarray(current.position_mm))) < 1e-6:
                return None  # already at the limit: asking again changes nothing
        geometry = _moved(current, target)
        self._commanded[i] = geometry
        self._last_request_s[i] = frame.time_s
        self._off_count[i] = 0
        self.n_requests += 1
        return PlaneRequest(
            plane=i,
            geometry=geometry,
            source=f"plane_follow device {device}",
            time_ns=time.time_ns(),
            reason="follow_clamped" if clamped else "follow",
            measurement_uid=self._uid,
            frame=frame.frame,
            from_plane=frame.plane,
        )

    def _clamped(
        self, events: list, limit: str, wanted_mm: float, limit_mm: float, device: int, i: int, frame: Frame
    ) -> None:
        self.n_clamped += 1
        events.append(
            event(
                Level.WARNING,
                "plane_request_clamped",
                f"plane {i} request cut to its {limit} limit: {wanted_mm:.2f} mm wanted, {limit_mm:.2f} mm allowed",
                limit=limit,
                wanted_mm=wanted_mm,
                limit_mm=limit_mm,
                device=device,
                request_plane=i,
                frame=frame.frame,
                plane=frame.plane,
            )
        )
