"""Frame assembly: readout lines in, complete undersampled frames out.

Accumulating readouts is its own step (Gadgetron's AcquisitionAccumulateTriggerGadget), shared by the
server and the offline replay. A frame is the set of lines with one ``(idx.slice, idx.repetition)``; it
completes on its ACQ_LAST_IN_REPETITION line, or when a line of another frame arrives, or on
:meth:`FrameAssembler.flush`. Lines may arrive in any order within their frame.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from smarttrack.protocol.consistency import check_line
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import AcqFlag, ReadoutLine, SequenceHeader
from smarttrack.protocol.trajectory import forward_order

from .frame import Frame


class _OpenFrame:
    """Buffers of the frame being filled."""

    def __init__(self, header: SequenceHeader, plane: int, repetition: int, first_ns: int):
        p = header.profiles_per_frame
        self.plane = plane
        self.repetition = repetition
        self.first_profile = (repetition % header.acceleration) * p
        self.kspace = np.zeros((header.n_echoes, header.n_coils, p, header.n_samples), np.complex64)
        self.reversed = np.zeros((header.n_echoes, p), bool)
        self.received = np.zeros((header.n_echoes, p), bool)
        self.traj: np.ndarray | None = None
        self.stamp_min = np.inf
        self.stamp_max = -np.inf
        self.first_ns = first_ns
        self.last_ns = first_ns
        self.duplicates = 0

    def put(self, line: ReadoutLine, received_ns: int) -> bool:
        """Store ``line``; False if that (echo, profile) was already there (a duplicate, not stored)."""
        e, j = line.idx.contrast, line.idx.kspace_encode_step_1 - self.first_profile
        self.last_ns = max(self.last_ns, received_ns)
        if self.received[e, j]:
            self.duplicates += 1
            return False
        self.kspace[e, :, j] = line.data
        reverse = line.has(AcqFlag.IS_REVERSE)
        self.reversed[e, j] = reverse
        self.received[e, j] = True
        if line.traj is not None:
            if self.traj is None:
                self.traj = np.zeros(self.kspace.shape[2:] + (2,), np.float32)
            self.traj[j] = forward_order(line.traj.T, reverse).T
        self.stamp_min = min(self.stamp_min, line.acquisition_time_stamp)
        self.stamp_max = max(self.stamp_max, line.acquisition_time_stamp)
        return True

    def close(self, header: SequenceHeader) -> Frame:
        p = header.profiles_per_frame
        mid_tick = 0.5 * (self.stamp_min + self.stamp_max)
        return Frame(
            header=header,
            frame=self.repetition,
            plane=self.plane,
            profiles=np.arange(self.first_profile, self.first_profile + p, dtype=np.int64),
            kspace=self.kspace,
            reversed=self.reversed,
            received=self.received,
            traj=self.traj,
            time_s=float(mid_tick * header.tick_us * 1e-6),
            first_line_ns=self.first_ns,
            last_line_ns=self.last_ns,
            lines_duplicate=self.duplicates,
        )


class FrameAssembler:
    """Accumulates the lines of one measurement into frames.

    Parameters
    ----------
    header : SequenceHeader
        The measurement's header; every line is checked against it.

    Attributes
    ----------
    counters : collections.Counter
        ``lines_accepted``, ``lines_duplicate``, ``lines_stale`` (a line of a frame already completed),
        ``lines_rejected`` (contradicts the header), ``frames_completed``, ``frames_incomplete``.
    """

    def __init__(self, header: SequenceHeader):
        self.header = header
        self.counters: Counter[str] = Counter()
        self._open: _OpenFrame | None = None
        self._done_through: dict[int, int] = {}  # plane -> highest completed repetition

    def add(self, line: ReadoutLine, received_ns: int) -> list[Frame]:
        """Accumulate one line; return the frames it completed (zero, one or two).

        Raises
        ------
        ProtocolError
            The line contradicts the header, or belongs to a frame that already completed. It is counted
            and not stored; the assembler stays usable.
        """
        try:
            check_line(line, self.header)
        except ProtocolError:
            self.counters["lines_rejected"] += 1
            raise
        plane, rep = line.idx.slice, line.idx.repetition
        if rep <= self._done_through.get(plane, -1):
            self.counters["lines_stale"] += 1
            raise ProtocolError("idx.repetition", f"frame {rep} of plane {plane} already completed "
                                                  f"(line arrived too late or was resent)")
        done: list[Frame] = []
        if self._open is not None and (self._open.plane, self._open.repetition) != (plane, rep):
            done.append(self._finish())
        if self._open is None:
            self._open = _OpenFrame(self.header, plane, rep, received_ns)
        if self._open.put(line, received_ns):
            self.counters["lines_accepted"] += 1
        else:
            self.counters["lines_duplicate"] += 1
        if line.has(AcqFlag.LAST_IN_REPETITION) or line.has(AcqFlag.LAST_IN_MEASUREMENT):
            done.append(self._finish())
        return done

    def flush(self) -> list[Frame]:
        """Complete the open frame, if any (end of stream, or the stream went quiet)."""
        return [self._finish()] if self._open is not None else []

    @property
    def open_frame(self) -> tuple[int, int] | None:
        """``(plane, repetition)`` of the frame being filled."""
        return None if self._open is None else (self._open.plane, self._open.repetition)

    def _finish(self) -> Frame:
        assert self._open is not None
        frame = self._open.close(self.header)
        self._open = None
        self._done_through[frame.plane] = max(frame.frame, self._done_through.get(frame.plane, -1))
        self.counters["frames_completed"] += 1
        if not frame.complete:
            self.counters["frames_incomplete"] += 1
        return frame
