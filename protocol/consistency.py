"""Checks of a decoded ReadoutLine against the SequenceHeader of its measurement.

A line that decodes is valid on its own; whether it fits the measurement needs the header, which the
decoder does not have. Receivers call :func:`check_line` before accumulating a line.

What is checked (protocol/README.md, "ReadoutLine", states the same rules): the uid, the coil and sample
counts, the ``idx`` ranges (any profile numbering: a profile in range belongs to any frame), ACQ_IS_REVERSE
against ``header.is_echo_reversed(contrast)``, the centre sample against ``header.echo_center(contrast)``
for lines without ``traj`` (a line with ``traj`` is placed by its traj, which is the truth; its
``center_sample`` is informational), and the plane directions.

The plane's geometry may change during a measurement by a translation only (protocol/README.md, "Plane
geometry during a measurement"): a line's ``position`` is where its plane is now, and may differ from the
header's; its directions must be the header's plane's (:data:`DIRECTION_TOLERANCE`), as the templates were
simulated for that orientation. A rotated plane is refused (:class:`PlaneRotated`); a rotation needs a new
measurement (a new header).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from .errors import ProtocolError
from .messages import AcqFlag, PlaneGeometry, ReadoutLine, SequenceHeader

__all__ = [
    "CENTER_TOLERANCE",
    "DIRECTION_TOLERANCE",
    "POSITION_TOLERANCE_MM",
    "PlaneRotated",
    "check_line",
    "line_checker",
    "line_geometry",
    "moved_planes",
]

# Largest difference of a unit direction component from the header's plane (about 0.06 degrees): what float32
# geometry in an MRD file keeps, far below any rotation that would change a template.
DIRECTION_TOLERANCE = 1e-3
# Lines of one frame whose plane centres differ by more than this (mm, per axis) were not acquired in one plane:
# float32 positions of a plane 200 mm off-centre keep 2e-5 mm.
POSITION_TOLERANCE_MM = 0.01
# A line's integer centre matches a (possibly fractional) header centre when it is less than one sample away:
# an integer header centre must match exactly, a fractional one (64.5) by either neighbour.
CENTER_TOLERANCE = 1.0


class PlaneRotated(ProtocolError):
    """A line's plane directions are not its header plane's: the scanner rotated the plane mid-measurement."""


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
            raise PlaneRotated(
                name,
                f"{tuple(got)} differs from plane {idx.slice}'s {tuple(want)}: the templates cover the header's "
                "orientation only; a rotated plane needs a new measurement (header)",
            )


def line_geometry(line: ReadoutLine, header: SequenceHeader) -> PlaneGeometry:
    """The plane a line that passed :func:`check_line` was acquired in: its ``position``, and the header's
    plane directions (equal to the line's within :data:`DIRECTION_TOLERANCE`; the header's exact ones keep the
    orientation the templates were made for). The header's own geometry object when nothing moved."""
    plane = header.planes[line.idx.slice]
    position = tuple(float(v) for v in line.position)
    if max(abs(a - b) for a, b in zip(position, plane.position_mm, strict=True)) <= POSITION_TOLERANCE_MM / 10:
        return plane
    return PlaneGeometry((position[0], position[1], position[2]), plane.read_dir, plane.phase_dir, plane.slice_dir)


def moved_planes(old: SequenceHeader, new: SequenceHeader) -> tuple[int, ...] | None:
    """Indices of the planes ``new`` moves if it differs from ``old`` only in plane positions (a re-sent header
    after a translation), else None (also when nothing differs, or the directions do)."""
    if old.measurement_uid != new.measurement_uid or len(old.planes) != len(new.planes):
        return None
    moved = tuple(i for i, (a, b) in enumerate(zip(old.planes, new.planes, strict=True)) if a != b)
    if not moved or replace(new, planes=old.planes) != old:
        return None
    for i in moved:
        a, b = old.planes[i], new.planes[i]
        for name in ("read_dir", "phase_dir", "slice_dir"):
            got, want = getattr(b, name), getattr(a, name)
            if max(abs(float(x) - float(y)) for x, y in zip(got, want, strict=True)) > DIRECTION_TOLERANCE:
                return None
    return moved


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
