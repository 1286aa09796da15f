"""Frame assembly: readout lines in, undersampled frames out, each with the spoke of every profile.

Accumulating readouts is its own step (Gadgetron's AcquisitionAccumulateTriggerGadget), shared by the
server and the offline replay. A frame is the set of lines with one ``(idx.slice, idx.repetition)``, with
any profile numbering: lines take profile slots in arrival order, at most ``profiles_per_frame`` distinct
profiles, and the frame lists them in acquisition order (by time stamp).

Lines of a frame may arrive in any order, and a few frames may be open at once (``reorder_frames`` + 1).
Frames are ordered as they open (their first line), which is acquisition order; a line of a frame of a
plane older than that plane's newest open frame cannot start a frame any more. A frame completes

- as soon as all its expected lines are in (an in-order frame at its last line, without waiting);
- when more than ``reorder_frames`` newer frames have opened after it (a line of the frame after the next);
- when a newer frame opens after its ACQ_LAST_IN_REPETITION line came (the flag is a hint: it never closes a
  frame by itself, as a reordered frame's lines may still be in flight; it only shortens the wait to the
  start of the next frame);
- when a line of a newer frame arrives ``straggle_ms`` after the frame's own last line (by the receive
  clock): what was still in flight has come by then, so a frame whose flagged line is lost does not wait
  for the frame after the next;
- on :meth:`FrameAssembler.flush` (the stream went quiet, or ended).

Completing a frame completes every older open frame, and frames leave in acquisition order: a whole frame
waits behind an older one still filling. A line of a frame that has already left is refused as late
(:class:`LateLine`), counted, and never put in another frame. ACQ_LAST_IN_MEASUREMENT is no completion of its
own for the same reason: nothing newer follows it, so its frames complete when whole or at the flush.

Each line's spoke (angle, k = 0 sample) comes from its ``traj`` when it has one (fitted with
:func:`~smarttrack.protocol.trajectory.fit_radial_line`), else from the header's table. The scanner's
time base is the header's ``tick_us``, checked against TR; when the header has none, it is inferred from
the stamps of the first TRs (:mod:`smarttrack.protocol.timebase`). What the assembler learns about the
stream this way it reports as :class:`AssemblyNote`\\ s.
"""

from __future__ import annotations

from collections import Counter, OrderedDict
from dataclasses import dataclass, field

import numpy as np

from smarttrack.protocol.consistency import POSITION_TOLERANCE_MM, PlaneRotated, line_checker, line_geometry
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import AcqFlag, Event, Level, PlaneGeometry, ReadoutLine, SequenceHeader
from smarttrack.protocol.timebase import MIN_TRS, TICK_TOLERANCE, infer_tick_us, tick_error
from smarttrack.protocol.trajectory import RADIAL_FIT_TOLERANCE, fit_radial_line

from .frame import Frame

_REVERSE_BIT = AcqFlag.IS_REVERSE.bit
_LAST_IN_REPETITION_BIT = AcqFlag.LAST_IN_REPETITION.bit

__all__ = [
    "ANGLE_TOLERANCE_RAD",
    "MAX_HELD_FRAMES",
    "MIN_STRAGGLE_MS",
    "REORDER_FRAMES",
    "STRAGGLE_TRS",
    "AssemblyNote",
    "FrameAssembler",
    "LateLine",
]

# The echoes of one profile share its spoke. At |k| = 0.5 this angle moves a sample by the fit tolerance.
ANGLE_TOLERANCE_RAD = 2 * RADIAL_FIT_TOLERANCE
# Frames held back while an unknown tick is being inferred; past this the frame times count TRs instead.
MAX_HELD_FRAMES = 8
_FIT_CACHE_SIZE = 4096  # fitted traj of repeated lines (a file repeats its trajectory every full frame)
# Frames that may open after a frame before it completes with lines missing. One tolerates lines of a frame that
# arrive after the next frame started (a multi-threaded adapter) and costs an incomplete frame one frame of
# latency when its ACQ_LAST_IN_REPETITION line is lost too; whole frames never wait for it.
REORDER_FRAMES = 1
# How long after a frame's last line its stragglers may still come, once a newer frame has begun: two TRs, and
# at least a scheduler's hiccup at the adapter. A frame that lost its flagged line used to wait for the frame
# after the next: in the 30-minute chaos soak the longest pose gaps outside restarts, 213-214 ms (the server
# holding the frame 109 ms).
MIN_STRAGGLE_MS = 20.0
STRAGGLE_TRS = 2.0
# Completed frames whose received lines are remembered, to tell a late line from a resent copy.
_DONE_HISTORY = 64
_MAX_GAPS = 16  # runs of unseen frames listed (all are counted)


class LateLine(ProtocolError):
    """A line of a frame that has already completed: refused, never folded into another frame.

    ``late`` is True when the frame completed without this line (it came too late to be used, or the frame
    is too old to tell), False for a copy of a line the frame had (resent).
    """

    def __init__(self, message: str, late: bool):
        super().__init__("idx.repetition", message)
        self.late = late


@dataclass(frozen=True)
class AssemblyNote:
    """Something the assembler learned about the stream that the operator should know.

    ``code``: ``tick_inferred`` (info: the header had no tick; context ``tick_us``, ``n_trs``, ``tr_ms``),
    ``tick_mismatch`` (warning, once per measurement: the declared tick and TR disagree with the stamps by
    more than ``TICK_TOLERANCE``; context ``tick_us``, ``implied_tick_us``, ``relative_error``,
    ``frame``, ``plane``; every such frame is counted in ``frames_tick_mismatch``), ``tick_unknown``
    (warning: no tick declared and none could be inferred; frame times count TRs instead).
    """

    level: str
    code: str
    message: str
    context: dict[str, str | int | float | bool] = field(default_factory=dict)

    def to_event(self, time_ns: int = 0) -> Event:
        """The protocol Event that reports this note."""
        return Event(
            level=self.level, code=self.code, message=self.message, time_ns=time_ns, context=dict(self.context)
        )


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


class _OpenFrame:
    """Buffers of a frame being filled; profile slots are taken in arrival order."""

    def __init__(self, header: SequenceHeader, plane: int, repetition: int, first_ns: int, geometry: PlaneGeometry):
        p, e = header.profiles_per_frame, header.n_echoes
        self.plane = plane
        self.geometry = geometry  # its first line's plane: every line of the frame must carry the same
        self.repetition = repetition
        self.slots: dict[int, int] = {}  # profile number -> slot
        self.kspace = np.zeros((e, header.n_coils, p, header.n_samples), np.complex64)
        self.reversed = np.zeros((e, p), bool)
        self.received = np.zeros((e, p), bool)
        self.angles = np.zeros(p, np.float64)
        self.centers = np.zeros((e, p), np.float64)
        self.traj_centers = np.zeros((e, p), bool)  # centre measured from a traj
        self.stamps = np.zeros(p, np.int64)  # earliest stamp of each profile's lines: its TR
        self.tr_ordinal = np.zeros(p, np.int64)  # TR count in the stream (for a frame time without a tick)
        self.n_lines = 0
        self.stamp_min = np.inf
        self.stamp_max = -np.inf
        self.first_ns = first_ns
        self.last_ns = first_ns
        self.duplicates = 0
        self.flagged = False  # its ACQ_LAST_IN_REPETITION line came: done once a newer frame opens
        self.closed = False  # completed (by a newer frame); leaves once the older frames have

    @property
    def n_profiles(self) -> int:
        return len(self.slots)

    def has(self, profile: int, echo: int) -> bool:
        j = self.slots.get(profile)
        return j is not None and bool(self.received[echo, j])

    def check_fits(self, profile: int, angle: float, position_mm: tuple[float, float, float]) -> None:
        """ProtocolError if the line's profile would be one too many, its spoke contradicts its echoes', or its
        plane position is not the frame's (a plane moves between frames, never within one)."""
        moved = max(abs(float(a) - float(b)) for a, b in zip(position_mm, self.geometry.position_mm, strict=True))
        if moved > POSITION_TOLERANCE_MM:
            raise ProtocolError(
                "position",
                (
                    f"{tuple(position_mm)} differs from {self.geometry.position_mm} of the other lines of frame "
                    f"{self.repetition} of plane {self.plane}: a plane may move between frames, not within one"
                ),
            )
        j = self.slots.get(profile)
        if j is None:
            if len(self.slots) >= self.angles.size:
                raise ProtocolError(
                    "idx.kspace_encode_step_1",
                    (
                        f"profile {profile} would be profile {len(self.slots) + 1} of frame {self.repetition} of plane "
                        f"{self.plane}, which holds profiles_per_frame = {self.angles.size} already "
                        f"({sorted(self.slots)})"
                    ),
                )
            return
        if _angle_diff(angle, self.angles[j]) > ANGLE_TOLERANCE_RAD:
            raise ProtocolError(
                "traj",
                (
                    f"spoke angle {np.degrees(angle):.4f} deg of profile {profile} differs from "
                    f"{np.degrees(self.angles[j]):.4f} deg of its other echoes by more than "
                    f"{np.degrees(ANGLE_TOLERANCE_RAD):.3f} deg"
                ),
            )

    def put(
        self, line: ReadoutLine, angle: float, center: float, measured: bool, received_ns: int, tr_ordinal: int
    ) -> bool:
        """Store a line that passed :meth:`check_fits`; True when it opened a new profile slot (a new TR)."""
        profile, e = line.idx.kspace_encode_step_1, line.idx.contrast
        j = self.slots.get(profile)
        new_tr = j is None
        stamp = int(line.acquisition_time_stamp)
        if j is None:
            j = self.slots[profile] = len(self.slots)
            self.angles[j] = angle
            self.stamps[j] = stamp
            self.tr_ordinal[j] = tr_ordinal
        self.last_ns = max(self.last_ns, received_ns)
        self.kspace[e, :, j] = line.data
        self.reversed[e, j] = bool(line.flags & _REVERSE_BIT)
        self.received[e, j] = True
        self.centers[e, j] = center
        self.traj_centers[e, j] = measured
        self.stamps[j] = min(self.stamps[j], stamp)
        self.stamp_min = min(self.stamp_min, stamp)
        self.stamp_max = max(self.stamp_max, stamp)
        self.n_lines += 1
        return new_tr

    @property
    def full(self) -> bool:
        return self.n_lines == self.received.size

    def received_keys(self) -> frozenset[tuple[int, int]]:
        """(profile, echo) of every line the frame got."""
        profiles = list(self.slots)  # slots are numbered in the order the profiles came
        echoes, slots = np.nonzero(self.received)
        return frozenset((profiles[j], e) for e, j in zip(echoes.tolist(), slots.tolist(), strict=True))

    def tr_stamps(self) -> np.ndarray:
        """(P,) int64 stamps of the frame's TRs in acquisition order."""
        n = self.n_profiles
        return np.sort(self.stamps[:n], kind="stable")

    def close(self, header: SequenceHeader, tick_us: float | None) -> Frame:
        """The Frame, profiles in acquisition order; ``tick_us`` None: times from TR counting (no tick known)."""
        n = self.n_profiles
        profiles = np.fromiter(self.slots, dtype=np.int64, count=n)
        # Acquisition order: by TR stamp, then arrival. Whatever the numbering, the same acquisition gives
        # the same spokes in the same order, so its pattern is found in the cache.
        order = np.lexsort((np.arange(n), self.stamps[:n]))
        sort = not np.array_equal(order, np.arange(n))
        pick = order if sort else slice(0, n)
        if sort:
            kspace = self.kspace[:, :, order]
        elif n < self.angles.size:
            kspace = np.ascontiguousarray(self.kspace[:, :, :n])
        else:
            kspace = self.kspace
        centers = self.centers[:, pick].copy()
        received = self.received[:, pick]
        measured = self.traj_centers[:, pick]
        for e in np.nonzero(~received.all(axis=1))[0]:
            # A missing line takes its echo's centre, so the frame's pattern stays its echoes' pattern.
            have = received[e] & measured[e]
            centers[e, ~received[e]] = np.median(centers[e, have]) if have.any() else header.echo_center(int(e))
        # TR of each profile: the stamp gap in TRs when the tick is known (a missing TR leaves its gap),
        # else (or when two profiles would share a TR) the acquisition rank.
        stamps = self.stamps[:n][order]
        tr_index = np.arange(n, dtype=np.int64)
        if tick_us is not None and n:
            gap = np.rint((stamps - stamps[0]) * tick_us / (header.tr_ms * 1e3)).astype(np.int64)
            if np.all(np.diff(gap) > 0):
                tr_index = gap
        if tick_us is not None:
            time_s = 0.5 * (self.stamp_min + self.stamp_max) * tick_us * 1e-6
        else:
            ordinals = self.tr_ordinal[:n]
            time_s = 0.5 * (ordinals.min() + ordinals.max()) * header.tr_ms * 1e-3
        return Frame(
            header=header,
            frame=self.repetition,
            plane=self.plane,
            profiles=profiles[order],
            kspace=kspace,
            reversed=self.reversed[:, pick],
            received=received,
            angles_rad=self.angles[:n][order],
            centers=centers,
            tr_index=tr_index,
            time_s=float(time_s),
            first_line_ns=self.first_ns,
            last_line_ns=self.last_ns,
            lines_duplicate=self.duplicates,
            line_geometry=self.geometry,
        )


class FrameAssembler:
    """Accumulates the lines of one measurement into frames.

    Parameters
    ----------
    header : SequenceHeader
        The measurement's header; every line is checked against it.
    reorder_frames : int
        Frames that may open after a frame before it completes with lines missing (see the module
        docstring); at most ``reorder_frames + 1`` frames are open at once. 0: the next frame completes it.
    straggle_ms : float or None
        Once a newer frame has begun, a frame whose last line came this long before (receive times, the
        ``received_ns`` of :meth:`add`) completes, lines missing or not; None: ``STRAGGLE_TRS`` TRs, at least
        ``MIN_STRAGGLE_MS``; 0: never by time.

    Attributes
    ----------
    counters : collections.Counter
        ``lines_accepted``, ``lines_duplicate`` (a copy of a line its frame had, while the frame was open),
        ``lines_stale`` (a line of a frame already completed: refused), ``lines_late`` (those of them their
        frame lacked when it completed, or whose frame is too old to tell: they came too late; the rest of
        ``lines_stale`` were resent copies), ``lines_rejected`` (contradicts the header, one profile too
        many, a traj that is no radial line, a plane position not its frame's), ``lines_rotated`` (those of them whose
        plane was rotated away from the header's), ``frames_completed``, ``frames_incomplete``,
        ``frames_tick_mismatch``, ``lines_missing`` (lines the completed frames lacked).
    notes : list of AssemblyNote
        Everything learned about the stream so far, in order (see :meth:`take_notes`).
    tick_source : str
        ``"header"``, ``"inferred"``, ``"tr_count"`` (none could be inferred) or ``"pending"``.
    """

    def __init__(self, header: SequenceHeader, reorder_frames: int = REORDER_FRAMES, straggle_ms: float | None = None):
        if reorder_frames < 0:
            raise ValueError(f"reorder_frames must be >= 0, got {reorder_frames}")
        if straggle_ms is None:
            straggle_ms = max(MIN_STRAGGLE_MS, STRAGGLE_TRS * header.tr_ms)
        if not straggle_ms >= 0:
            raise ValueError(f"straggle_ms must be >= 0, got {straggle_ms}")
        self.header = header
        self._check = line_checker(header)  # check_line against this header
        self.reorder_frames = int(reorder_frames)
        self.straggle_ns = int(straggle_ms * 1e6)
        self.counters: Counter[str] = Counter()
        self.notes: list[AssemblyNote] = []
        self._notes_taken = 0
        self._tick_us = header.tick_us
        self.tick_source = "header" if header.tick_us is not None else "pending"
        self._open: dict[tuple[int, int], _OpenFrame] = {}  # (plane, repetition), in acquisition order
        self._newest: dict[int, int] = {}  # plane -> highest repetition opened
        self._first: dict[int, int] = {}  # plane -> first (lowest) repetition opened
        self._opened: Counter[int] = Counter()  # plane -> frames opened (each repetition opens at most once)
        # (plane, first, last repetition) of the first runs of frames of which no line arrived: repetitions
        # open in ascending order only (a line of an older one is refused as late), so a repetition skipped
        # when a newer one opened never got a line here, the whole frame was lost before the server.
        self.gaps: list[tuple[int, int, int]] = []
        self._done: OrderedDict[tuple[int, int], frozenset[tuple[int, int]]] = OrderedDict()  # recent, received
        self._held: list[_OpenFrame] = []  # closed while the tick is unknown
        self._tr_run: list[int] = []  # stamps of consecutive TRs of whole frames, for the time base
        self._tr_count = 0
        self._mismatch_noted = False
        self._angles = np.asarray(header.angles_rad, dtype=np.float64)
        self._centers = [header.echo_center(e) for e in range(header.n_echoes)]
        self._fits: dict[tuple[bytes, bool], tuple[float, float]] = {}

    @property
    def tick_us(self) -> float | None:
        """The tick frame times use: the header's, or the inferred one; None while unknown."""
        return self._tick_us

    @property
    def held_frames(self) -> int:
        """Completed frames waiting for the tick to be inferred (released by the next frame or flush)."""
        return len(self._held)

    def take_notes(self) -> list[AssemblyNote]:
        """The notes added since the last call (each note is taken once)."""
        new = self.notes[self._notes_taken :]
        self._notes_taken = len(self.notes)
        return new

    def add(self, line: ReadoutLine, received_ns: int) -> list[Frame]:
        """Accumulate one line; return the frames it completed, in acquisition order (usually none or one).

        Raises
        ------
        LateLine
            The line belongs to a frame that already completed (or to a frame older than its plane's newest,
            which would leave out of order). Counted in ``lines_stale`` (and ``lines_late``), not stored.
        ProtocolError
            The line contradicts the header, is one profile too many for its frame, or carries a traj that is
            no straight radial line (or not its profile's spoke). It is counted and not stored; the assembler
            stays usable.
        """
        try:
            self._check(line)
        except ProtocolError as exc:
            self.counters["lines_rejected"] += 1
            if isinstance(exc, PlaneRotated):
                self.counters["lines_rotated"] += 1
            raise
        idx = line.idx
        key = (idx.slice, idx.repetition)
        frame = self._open.get(key)
        if frame is None and idx.repetition <= self._newest.get(idx.slice, -1):
            self._refuse_late(line, key)
        if frame is not None and frame.has(idx.kspace_encode_step_1, idx.contrast):
            frame.duplicates += 1
            frame.last_ns = max(frame.last_ns, received_ns)
            self.counters["lines_duplicate"] += 1
        else:
            try:
                angle, center, measured = self._spoke(line)
                if frame is not None:
                    frame.check_fits(idx.kspace_encode_step_1, angle, line.position)
            except ProtocolError:
                self.counters["lines_rejected"] += 1
                raise
            if frame is None:
                frame = self._open[key] = _OpenFrame(
                    self.header, idx.slice, idx.repetition, received_ns, line_geometry(line, self.header)
                )
                newest = self._newest.get(idx.slice)
                if newest is not None and idx.repetition > newest + 1 and len(self.gaps) < _MAX_GAPS:
                    self.gaps.append((idx.slice, newest + 1, idx.repetition - 1))
                self._newest[idx.slice] = idx.repetition
                self._first.setdefault(idx.slice, idx.repetition)
                self._opened[idx.slice] += 1
            if frame.put(line, angle, center, measured, received_ns, self._tr_count):
                self._tr_count += 1
            self.counters["lines_accepted"] += 1
        if line.flags & _LAST_IN_REPETITION_BIT:
            frame.flagged = True
        return self._complete(received_ns)

    def flush(self) -> list[Frame]:
        """Complete every open frame and any held back (end of stream, or the stream went quiet)."""
        for frame in self._open.values():
            frame.closed = True
        done = self._complete()
        if self._held:
            self._give_up_tick()
            done += self._release()
        return done

    @property
    def open_frame(self) -> tuple[int, int] | None:
        """``(plane, repetition)`` of the oldest frame being filled, None when none is."""
        return next(iter(self._open), None)

    @property
    def open_frames(self) -> list[tuple[int, int]]:
        """``(plane, repetition)`` of every frame being filled, in acquisition order."""
        return list(self._open)

    def line_account(self) -> dict[str, int]:
        """Lines this measurement should have had against what arrived, over the frames it spanned.

        ``frames_spanned``: per plane, first to newest repetition that opened; ``frames_unseen``: those of
        which no line arrived; ``lines_expected`` = ``frames_spanned`` x lines per frame;
        ``lines_missing_in_frames``: lines the completed frames lacked; ``lines_missing_unseen`` = the
        unseen frames' lines; ``lines_missing`` the two together (the first runs of unseen frames are in
        :attr:`gaps`). Frames before the first or after the newest that opened cannot be seen here: the
        sender's count must say those.
        """
        per_frame = self.header.profiles_per_frame * self.header.n_echoes
        spanned = sum(self._newest[pl] - first + 1 for pl, first in self._first.items())
        unseen = spanned - sum(self._opened.values())
        in_frames = int(self.counters["lines_missing"])
        return {
            "frames_spanned": spanned,
            "frames_unseen": unseen,
            "lines_expected": spanned * per_frame,
            "lines_accepted": int(self.counters["lines_accepted"]),
            "lines_missing_in_frames": in_frames,
            "lines_missing_unseen": unseen * per_frame,
            "lines_missing": in_frames + unseen * per_frame,
        }

    def _refuse_late(self, line: ReadoutLine, key: tuple[int, int]) -> None:
        """Count and refuse a line whose frame has completed (or could only leave out of order)."""
        plane, rep = key
        received = self._done.get(key)
        late = received is None or (line.idx.kspace_encode_step_1, line.idx.contrast) not in received
        self.counters["lines_stale"] += 1
        if late:
            self.counters["lines_late"] += 1
        if received is not None:
            what = (
                f"frame {rep} of plane {plane} already completed without this line (profile "
                f"{line.idx.kspace_encode_step_1}, echo {line.idx.contrast}): it arrived too late"
                if late
                else f"frame {rep} of plane {plane} already completed with this line (profile "
                f"{line.idx.kspace_encode_step_1}, echo {line.idx.contrast}): resent"
            )
        else:
            what = (
                f"frame {rep} of plane {plane} already completed, or would start after frame "
                f"{self._newest[plane]} of its plane (out of acquisition order): the line arrived too late"
            )
        raise LateLine(what, late)

    # -- spokes ------------------------------------------------------------------------------------
    def _spoke(self, line: ReadoutLine) -> tuple[float, float, bool]:
        """(angle rad, forward raw centre, from traj) of a line; ProtocolError for a traj that is no spoke."""
        if line.traj is None:
            return float(self._angles[line.idx.kspace_encode_step_1]), self._centers[line.idx.contrast], False
        reverse = bool(line.flags & _REVERSE_BIT)
        key = (line.traj.tobytes(), reverse)
        fit = self._fits.get(key)
        if fit is None:
            k = np.asarray(line.traj, dtype=np.float64)
            try:
                angle, center, residual = fit_radial_line(k[::-1] if reverse else k)
            except ValueError as exc:
                raise ProtocolError("traj", str(exc)) from None
            if not residual <= RADIAL_FIT_TOLERANCE:
                raise ProtocolError(
                    "traj",
                    (
                        f"not a straight radial line k[s] = (s - c) / {line.number_of_samples} (cos, sin): it departs "
                        f"{residual:.3g} cycles/pixel from the best such spoke (angle {np.degrees(angle):.3f} deg, "
                        f"c = {center:.3f}), more than {RADIAL_FIT_TOLERANCE}"
                    ),
                )
            if len(self._fits) >= _FIT_CACHE_SIZE:
                self._fits.clear()
            fit = self._fits[key] = (angle, center)
        return fit[0], fit[1], True

    # -- completion and time base --------------------------------------------------------------------
    def _complete(self, now_ns: int = 0) -> list[Frame]:
        """Close the frames the rules close (``now_ns``: the receive time of the line just added), then let
        every closed or whole frame at the head leave."""
        frames = list(self._open.values())
        n = len(frames)
        last = -1
        for i, frame in enumerate(frames):
            newer = n - 1 - i
            straggled = self.straggle_ns > 0 and now_ns - frame.last_ns > self.straggle_ns
            if newer > self.reorder_frames or (newer > 0 and (frame.flagged or straggled)) or frame.closed:
                last = i
        for frame in frames[: last + 1]:
            frame.closed = True  # completing a frame completes every older one: frames leave in order
        done: list[Frame] = []
        for frame in frames:
            if not (frame.closed or frame.full):
                break
            del self._open[(frame.plane, frame.repetition)]
            done += self._finish(frame)
        return done

    def _finish(self, done: _OpenFrame) -> list[Frame]:
        self._done[(done.plane, done.repetition)] = done.received_keys()
        while len(self._done) > _DONE_HISTORY:
            self._done.popitem(last=False)
        self.counters["frames_completed"] += 1
        if not done.full:
            self.counters["frames_incomplete"] += 1
            self.counters["lines_missing"] += done.received.size - done.n_lines
        self._learn_time(done)
        self._held.append(done)
        if self.tick_source == "pending" and len(self._held) <= MAX_HELD_FRAMES:
            return []
        if self.tick_source == "pending":
            self._give_up_tick()
        return self._release()

    def _release(self) -> list[Frame]:
        held, self._held = self._held, []
        return [f.close(self.header, self._tick_us) for f in held]

    def _learn_time(self, done: _OpenFrame) -> None:
        """Infer the tick from, or check it against, the TRs of whole frames (one stamp per TR)."""
        if done.n_profiles < self.header.profiles_per_frame:
            self._tr_run.clear()  # a wholly missing profile is a missing TR: the run would miscount
            return
        if self.tick_source not in ("pending", "header"):
            return
        self._tr_run.extend(done.tr_stamps().tolist())
        if len(self._tr_run) < MIN_TRS:
            return
        run, self._tr_run = self._tr_run, []
        tr_ms = self.header.tr_ms
        if self.tick_source == "pending":
            tick = infer_tick_us(run, tr_ms)
            if tick is None:
                return
            self._tick_us, self.tick_source = tick, "inferred"
            self.notes.append(
                AssemblyNote(
                    Level.INFO,
                    "tick_inferred",
                    f"the header declares no acquisition tick: {tick:.4g} us per tick, inferred from the stamps of "
                    f"{len(run)} TRs against TR {tr_ms} ms",
                    {"tick_us": tick, "n_trs": len(run), "tr_ms": tr_ms},
                )
            )
            return
        tick_us = self._tick_us
        assert tick_us is not None  # tick_source "header": the header declared it
        err = tick_error(run, tr_ms, tick_us)
        if err is None or abs(err) <= TICK_TOLERANCE:
            return
        self.counters["frames_tick_mismatch"] += 1
        if not self._mismatch_noted:
            self._mismatch_noted = True
            implied = infer_tick_us(run, tr_ms)
            assert implied is not None  # the stamps that gave err give a slope, so a tick
            self.notes.append(
                AssemblyNote(
                    Level.WARNING,
                    "tick_mismatch",
                    f"time stamps step {1 + err:.3g} x TR {tr_ms} ms at the declared tick of {tick_us:g} us "
                    f"(the stamps imply {implied:.4g} us): frame times and velocities are off by that factor",
                    {
                        "tick_us": float(tick_us),
                        "implied_tick_us": float(implied),
                        "relative_error": float(err),
                        "frame": done.repetition,
                        "plane": done.plane,
                    },
                )
            )

    def _give_up_tick(self) -> None:
        if self.tick_source != "pending":
            return
        self.tick_source = "tr_count"
        self.notes.append(
            AssemblyNote(
                Level.WARNING,
                "tick_unknown",
                f"the header declares no acquisition tick and none could be inferred from the stamps of "
                f"{len(self._held)} frames: frame times count TRs of {self.header.tr_ms} ms instead",
                {"frames": len(self._held), "tr_ms": self.header.tr_ms},
            )
        )
