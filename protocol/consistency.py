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

from collections.abc import Callable

from .errors import ProtocolError
from .messages import AcqFlag, ReadoutLine, SequenceHeader

__all__ = ["check_line", "line_checker", "CENTER_TOLERANCE", "DIRECTION_TOLERANCE"]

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


def line_checker(header: SequenceHeader) -> Callable[[ReadoutLine], None]:
    """:func:`check_line` against one header, as a function of the line: what it compares is read from the
    header once (a receiver checks every line of a measurement against the same header).

    A line that passes every comparison on the quick path (its directions exactly the plane's, the usual case)
    is accepted there; any other goes through :func:`check_line`, which raises the same error or accepts a line
    within the tolerances, so both say the same of every line.
    """
    uid, n_coils, n_samples = header.measurement_uid, header.n_coils, header.n_samples
    n_profiles, n_echoes, n_planes = header.n_profiles, header.n_echoes, len(header.planes)
    reverse_bit = AcqFlag.IS_REVERSE.bit
    reversed_ = [header.is_echo_reversed(e) for e in range(n_echoes)]
    centers = [header.echo_center(e) for e in range(n_echoes)]
    dirs = [(tuple(p.read_dir), tuple(p.phase_dir), tuple(p.slice_dir)) for p in header.planes]

    def check(line: ReadoutLine) -> None:
        idx = line.idx
        e, pl = idx.contrast, idx.slice
        if (
            line.measurement_uid == uid
            and line.active_channels == n_coils
            and line.number_of_samples == n_samples
            and idx.kspace_encode_step_1 < n_profiles
            and e < n_echoes
            and pl < n_planes
            and bool(line.flags & reverse_bit) == reversed_[e]
            and (line.traj is not None or abs(line.center_sample - centers[e]) < CENTER_TOLERANCE)
            and (tuple(line.read_dir), tuple(line.phase_dir), tuple(line.slice_dir)) == dirs[pl]
        ):
            return
        check_line(line, header)

    return check
