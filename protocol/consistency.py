"""Checks of a decoded ReadoutLine against the SequenceHeader of its measurement.

A line that decodes is valid on its own; whether it fits the measurement needs the header, which the
decoder does not have. Receivers call :func:`check_line` before accumulating a line.

What is checked (protocol/README.md, "ReadoutLine", states the same rules): the uid, the coil and sample
counts, the ``idx`` ranges (any profile numbering: a profile in range belongs to any frame), ACQ_IS_REVERSE
against ``header.is_echo_reversed(contrast)``, the centre sample against ``header.echo_center(contrast)``
for lines without ``traj`` (a line with ``traj`` is placed by its traj, which is the truth; its
``center_sample`` is informational), and the plane directions.
"""

from __future__ import annotations

from .errors import ProtocolError
from .messages import AcqFlag, ReadoutLine, SequenceHeader

__all__ = ["check_line", "CENTER_TOLERANCE", "DIRECTION_TOLERANCE"]

DIRECTION_TOLERANCE = 1e-3
# A line's integer centre matches a (possibly fractional) header centre when it is less than one sample away:
# an integer header centre must match exactly, a fractional one (64.5) by either neighbour.
CENTER_TOLERANCE = 1.0


def check_line(line: ReadoutLine, header: SequenceHeader) -> None:
    """Raise ProtocolError naming the first field of ``line`` that contradicts ``header``."""
    if line.measurement_uid != header.measurement_uid:
        raise ProtocolError(
            "measurement_uid", f"{line.measurement_uid!r} is not the header's {header.measurement_uid!r}"
        )
    if line.active_channels != header.n_coils:
        raise ProtocolError("active_channels", f"{line.active_channels}, the header has {header.n_coils} coils")
    if line.number_of_samples != header.n_samples:
        raise ProtocolError("number_of_samples", f"{line.number_of_samples}, the header has {header.n_samples}")
    idx = line.idx
    if idx.kspace_encode_step_1 >= header.n_profiles:
        raise ProtocolError(
            "idx.kspace_encode_step_1", f"profile {idx.kspace_encode_step_1} >= n_profiles {header.n_profiles}"
        )
    if idx.contrast >= header.n_echoes:
        raise ProtocolError("idx.contrast", f"echo {idx.contrast} >= {header.n_echoes} echoes")
    if idx.slice >= len(header.planes):
        raise ProtocolError("idx.slice", f"plane {idx.slice} >= {len(header.planes)} planes")
    reversed_ = header.is_echo_reversed(idx.contrast)
    if line.has(AcqFlag.IS_REVERSE) != reversed_:
        raise ProtocolError(
            "flags",
            f"ACQ_IS_REVERSE is {'clear' if reversed_ else 'set'}, but the header has echo "
            f"{idx.contrast} acquired {'backwards' if reversed_ else 'forwards'} "
            f"(echo_reversed)",
        )
    if line.traj is None:
        center = header.echo_center(idx.contrast)
        if abs(line.center_sample - center) >= CENTER_TOLERANCE:
            raise ProtocolError(
                "center_sample",
                f"{line.center_sample} (forward order), the header has {center:g} for echo {idx.contrast}",
            )
    plane = header.planes[idx.slice]
    for name in ("read_dir", "phase_dir", "slice_dir"):
        got, want = getattr(line, name), getattr(plane, name)
        if max(abs(float(a) - float(b)) for a, b in zip(got, want, strict=True)) > DIRECTION_TOLERANCE:
            raise ProtocolError(name, f"{tuple(got)} differs from plane {idx.slice}'s {tuple(want)}")
