"""The Frame: one undersampled frame of one plane, carried through the stages of a pipeline."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from smarttrack.protocol.messages import PlaneGeometry, SequenceHeader

__all__ = ["Frame", "header_spokes"]


def header_spokes(header: SequenceHeader, profiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The header table's spokes of ``profiles``: ``angles_rad (P,)`` and forward raw centres ``(n_echoes, P)``.

    What a line without ``traj`` is taken to sample: ``angles_rad[kspace_encode_step_1]``, and k = 0 at
    ``header.echo_center(echo)``.
    """
    profiles = np.asarray(profiles, dtype=np.int64)
    angles = np.asarray(header.angles_rad, dtype=np.float64)[profiles]
    centers = np.repeat([[header.echo_center(e)] for e in range(header.n_echoes)], profiles.size, axis=1)
    return angles, centers.astype(np.float64)


@dataclass
class Frame:
    """Readouts of one undersampled frame: the lines of one ``(idx.slice, idx.repetition)``.

    Every profile of the frame is one radial spoke, ``k[s] = (s - centers[e, j]) / n_samples * (cos, sin)
    (angles_rad[j])`` in forward sample order at the raw (oversampled) samples; the stages derive the k
    points of the working readout from these numbers, never from the profile number.

    Attributes
    ----------
    header : SequenceHeader
        The measurement this frame belongs to.
    frame : int
        ``idx.repetition``: the undersampled frame counter of this plane.
    plane : int
        ``idx.slice``: index into ``header.planes``.
    profiles : (P,) int64
        Profile numbers (``kspace_encode_step_1``) that arrived, any numbering, in acquisition order (by
        time stamp, then arrival): the same acquisition numbered otherwise gives the same spokes in the same
        order. ``P`` is at most ``header.profiles_per_frame`` (less when a profile is wholly missing).
    kspace : (n_echoes, n_coils, P, n_samples) complex64
        Readouts as acquired: ACQ_IS_REVERSE lines still in time order, zeros where a line is missing.
    reversed : (n_echoes, P) bool
        ACQ_IS_REVERSE of each line (as flagged by the scanner; meaningless where not received).
    received : (n_echoes, P) bool
        Which lines arrived.
    angles_rad : (P,) float64
        Forward direction of each profile's spoke: from its ``traj`` when the lines carried one, else the
        header's ``angles_rad[profile]``.
    centers : (n_echoes, P) float64
        Forward raw-sample index of k = 0 of each line: from its ``traj``, else ``header.echo_center(echo)``
        (a missing line takes its echo's centre in this frame).
    tr_index : (P,) int64
        The TR each profile was acquired in, counted from the frame's first TR (ascending; from the time
        stamps, so a wholly missing profile leaves its gap).
    time_s : float
        Mid-frame acquisition time in seconds on the scanner's clock (``acquisition_time_stamp`` x tick).
    first_line_ns, last_line_ns : int
        Receive clock (Unix-epoch ns) of the first and the last line of the frame.
    lines_duplicate : int
        Lines that arrived a second time (the first copy was kept).
    line_geometry : PlaneGeometry or None
        The plane as the frame's lines carry it (``position``, ``read_dir``, ``phase_dir``, ``slice_dir``):
        where this frame was acquired, which may differ from ``header.planes[plane]`` by a translation when
        the scanner moved the plane during the measurement. None: the header's plane (a hand-built frame).
        Stages read :attr:`geometry`.
    outputs : dict
        Where stages put their results for later stages, keyed by a short name (see each stage).
    previous : dict
        What earlier frames left for this one: the latest value of each key a stage declares in
        ``consumes_previous`` (the Pipeline fills it before the stages run; absent before any frame set it).
    bridged : bool
        Lines of a changed header, processed by the previous header's pipeline while the new one configures
        (the server's bridge); its PoseFrame says so.
    """

    header: SequenceHeader
    frame: int
    plane: int
    profiles: np.ndarray
    kspace: np.ndarray
    reversed: np.ndarray
    received: np.ndarray
    angles_rad: np.ndarray
    centers: np.ndarray
    tr_index: np.ndarray
    time_s: float
    first_line_ns: int
    last_line_ns: int
    lines_duplicate: int = 0
    outputs: dict[str, Any] = field(default_factory=dict)
    previous: dict[str, Any] = field(default_factory=dict)
    bridged: bool = False
    line_geometry: PlaneGeometry | None = None

    @property
    def geometry(self) -> PlaneGeometry:
        """The plane this frame was acquired in: its lines' geometry, else the header's ``planes[plane]``.

        Every in-plane position of this frame maps to scanner coordinates through this geometry, never
        through the header's: a plane moved between frames (automatic slice tracking) keeps the tracks in
        scanner coordinates right.
        """
        return self.line_geometry if self.line_geometry is not None else self.header.planes[self.plane]

    @property
    def measurement_uid(self) -> str:
        return self.header.measurement_uid

    @property
    def n_profiles(self) -> int:
        """Profiles that arrived (``P``)."""
        return int(self.profiles.size)

    @property
    def lines_expected(self) -> int:
        """``profiles_per_frame x n_echoes`` from the header: a wholly missing profile counts too."""
        return self.header.profiles_per_frame * self.header.n_echoes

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
    def tau_s(self) -> np.ndarray:
        """(P,) float64 seconds from the frame's mid-time to each profile's TR."""
        return tau_from_tr_index(self.tr_index, self.header.tr_ms)


def tau_from_tr_index(tr_index: np.ndarray, tr_ms: float) -> np.ndarray:
    """(P,) float64 seconds of each TR from the middle of the first and the last one."""
    tr = np.asarray(tr_index, dtype=np.float64)
    if tr.size == 0:
        return tr
    return (tr - 0.5 * (tr.min() + tr.max())) * tr_ms * 1e-3
