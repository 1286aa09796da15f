"""The Frame: one undersampled frame of one plane, carried through the stages of a pipeline."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from smarttrack.protocol.messages import SequenceHeader


@dataclass
class Frame:
    """Readouts of one undersampled frame (all echoes, coils and profiles of one ``(plane, repetition)``).

    Attributes
    ----------
    header : SequenceHeader
        The measurement this frame belongs to.
    frame : int
        ``idx.repetition``: the undersampled frame counter of this plane.
    plane : int
        ``idx.slice``: index into ``header.planes``.
    profiles : (P,) int64
        Profile numbers (``kspace_encode_step_1``) of this frame, ascending.
    kspace : (n_echoes, n_coils, P, n_samples) complex64
        Readouts as acquired: ACQ_IS_REVERSE lines still in time order, zeros where a line is missing.
    reversed : (n_echoes, P) bool
        ACQ_IS_REVERSE of each line (as flagged by the scanner; meaningless where not received).
    received : (n_echoes, P) bool
        Which lines arrived.
    traj : (P, n_samples, 2) float32 or None
        Forward-order k (cycles/pixel, (read, phase)) when the lines carried a trajectory; otherwise the
        stages derive it from ``header.angles_rad``.
    time_s : float
        Mid-frame acquisition time, seconds since the start of the measurement.
    first_line_ns, last_line_ns : int
        Receive clock (Unix-epoch ns) of the first and the last line of the frame.
    lines_duplicate : int
        Lines that arrived a second time (the first copy was kept).
    outputs : dict
        Where stages put their results for later stages, keyed by a short name (see each stage).
    """

    header: SequenceHeader
    frame: int
    plane: int
    profiles: np.ndarray
    kspace: np.ndarray
    reversed: np.ndarray
    received: np.ndarray
    traj: np.ndarray | None
    time_s: float
    first_line_ns: int
    last_line_ns: int
    lines_duplicate: int = 0
    outputs: dict[str, Any] = field(default_factory=dict)

    @property
    def measurement_uid(self) -> str:
        return self.header.measurement_uid

    @property
    def lines_expected(self) -> int:
        return int(self.received.size)

    @property
    def lines_received(self) -> int:
        return int(np.count_nonzero(self.received))

    @property
    def lines_missing(self) -> int:
        return self.lines_expected - self.lines_received

    @property
    def complete(self) -> bool:
        return self.lines_missing == 0

    @property
    def segment(self) -> int:
        """Which of the ``acceleration`` undersampling patterns this frame uses."""
        return self.frame % self.header.acceleration
