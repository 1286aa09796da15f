"""A stream of pure noise lines, flagged and timed as a scanner acquires them: no phantom, no devices.

What a server, a client or a bench needs when the content of the lines does not matter (sessions, workers,
publishers, routers, resource attacks): the wire-level shape of a real stream at the cost of a random draw.
"""

from __future__ import annotations

import numpy as np

from smarttrack.protocol.messages import AcqFlag, EncodingIdx, ReadoutLine, SequenceHeader


def noise_lines(
    header: SequenceHeader,
    n_frames: int,
    seed: int = 0,
    plane: int = 0,
    first_frame: int = 0,
    last_in_measurement: bool = False,
) -> list[tuple[float, ReadoutLine]]:
    """Lines of ``n_frames`` frames of complex Gaussian noise, in acquisition order.

    Parameters
    ----------
    header : SequenceHeader
        The protocol; its ``tick_us`` stamps the lines (a header without a tick cannot be stamped).
    n_frames : int
        Frames to build, repetitions ``first_frame`` to ``first_frame + n_frames - 1``.
    seed : int
        Seed of the noise.
    plane : int
        Index of the plane in ``header.planes`` the lines belong to (their ``idx.slice`` and geometry).
    first_frame : int
        Repetition of the first frame; profiles and times follow from it as if the frames before it were sent.
    last_in_measurement : bool
        Flag the last line ACQ_LAST_IN_MEASUREMENT (the measurement ends with it).

    Returns
    -------
    list of (float, ReadoutLine)
        ``(acquisition_time_s, line)``: profile-major, echo-minor, one TR per profile, each line at its TR
        start plus its echo's TE; odd echoes ACQ_IS_REVERSE; FIRST/LAST_IN_REPETITION on the first/last line
        of each frame; ``scan_counter`` counts from 0.
    """
    if not header.tick_us:
        raise ValueError(f"noise_lines needs a header with a tick to stamp lines, got tick_us={header.tick_us}")
    rng = np.random.default_rng(seed)
    per = header.profiles_per_frame
    g = header.planes[plane]
    tr_s = header.tr_ms * 1e-3
    last_rep = first_frame + n_frames - 1
    out: list[tuple[float, ReadoutLine]] = []
    for rep in range(first_frame, first_frame + n_frames):
        first = (rep % header.acceleration) * per
        for j in range(per):
            for e in range(header.n_echoes):
                flags = 0
                if j == 0 and e == 0:
                    flags |= AcqFlag.FIRST_IN_REPETITION.bit
                if j == per - 1 and e == header.n_echoes - 1:
                    flags |= AcqFlag.LAST_IN_REPETITION.bit
                    if last_in_measurement and rep == last_rep:
                        flags |= AcqFlag.LAST_IN_MEASUREMENT.bit
                if e % 2:
                    flags |= AcqFlag.IS_REVERSE.bit
                t = (rep * per + j) * tr_s + header.te_ms[e] * 1e-3
                data = (
                    rng.standard_normal((header.n_coils, header.n_samples))
                    + 1j * rng.standard_normal((header.n_coils, header.n_samples))
                ).astype(np.complex64)
                line = ReadoutLine(
                    measurement_uid=header.measurement_uid,
                    scan_counter=len(out),
                    acquisition_time_stamp=int(round(t * 1e6 / header.tick_us)),
                    sent_ns=0,
                    flags=flags,
                    idx=EncodingIdx(first + j, e, rep, plane),
                    data=data,
                    center_sample=header.readout_center,
                    position=g.position_mm,
                    read_dir=g.read_dir,
                    phase_dir=g.phase_dir,
                    slice_dir=g.slice_dir,
                    sample_time_us=header.sample_time_us,
                )
                out.append((t, line))
    return out
