"""Checks of a decoded ReadoutLine against the SequenceHeader of its measurement.

A line that decodes is valid on its own; whether it fits the measurement needs the header, which the
decoder does not have. Receivers call :func:`check_line` before accumulating a line.
"""

from __future__ import annotations

import numpy as np

from .errors import ProtocolError
from .messages import ReadoutLine, SequenceHeader

_DIRECTION_TOLERANCE = 1e-3


def check_line(line: ReadoutLine, header: SequenceHeader) -> None:
    """Raise ProtocolError naming the first field of ``line`` that contradicts ``header``."""
    if line.measurement_uid != header.measurement_uid:
        raise ProtocolError("measurement_uid", f"{line.measurement_uid!r} is not the header's "
                                               f"{header.measurement_uid!r}")
    if line.active_channels != header.n_coils:
        raise ProtocolError("active_channels", f"{line.active_channels}, the header has {header.n_coils} coils")
    if line.number_of_samples != header.n_samples:
        raise ProtocolError("number_of_samples", f"{line.number_of_samples}, the header has {header.n_samples}")
    if line.center_sample != header.readout_center:
        raise ProtocolError("center_sample", f"{line.center_sample}, the header has {header.readout_center}")
    idx = line.idx
    if idx.kspace_encode_step_1 >= header.n_profiles:
        raise ProtocolError("idx.kspace_encode_step_1", f"profile {idx.kspace_encode_step_1} >= n_profiles "
                                                        f"{header.n_profiles}")
    if idx.contrast >= header.n_echoes:
        raise ProtocolError("idx.contrast", f"echo {idx.contrast} >= {header.n_echoes} echoes")
    if idx.slice >= len(header.planes):
        raise ProtocolError("idx.slice", f"plane {idx.slice} >= {len(header.planes)} planes")
    plane = header.planes[idx.slice]
    for name in ("read_dir", "phase_dir", "slice_dir"):
        got, want = np.asarray(getattr(line, name)), np.asarray(getattr(plane, name))
        if np.abs(got - want).max() > _DIRECTION_TOLERANCE:
            raise ProtocolError(name, f"{tuple(got)} differs from plane {idx.slice}'s {tuple(want)}")
