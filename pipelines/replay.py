"""Offline replay: a recorded or simulated line stream through FrameAssembler and a Pipeline, in-process.

The same path the server takes (lines -> frames -> Pipeline), without a network: used by
``smart-client replay``, the benchmarks and the end-to-end tests.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import Level, PoseFrame, ReadoutLine, SequenceHeader

from .assembly import FrameAssembler
from .chain import Pipeline
from .frame import Frame
from .incremental import line_key
from .result import FrameResult

__all__ = ["pose_record", "replay_lines", "write_jsonl"]

log = logging.getLogger(__name__)


def replay_lines(
    pipeline: Pipeline,
    header: SequenceHeader,
    lines: Iterable[ReadoutLine],
    every: int = 1,
    incremental: bool = True,
) -> Iterator[tuple[Frame, FrameResult]]:
    """Configure ``pipeline`` for ``header`` and run every frame the lines complete, in order.

    Lines that contradict the header are skipped (and counted by the assembler), as the server does; what
    the assembler notes about the stream (an inferred or mismatching tick) is logged.
    Yields ``(frame, result)``; the frame's ``outputs`` hold the stages' intermediate results.

    ``every``: process only every ``every``-th completed frame (the first always), as a server that is
    ``every`` times too slow for the stream drops the others (latest frame wins): input faster than real time.

    ``incremental``: run the stages' per-line work as each line is accepted (the server's path); False: every
    frame is reconstructed whole at its end (the reference path).
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    pipeline.configure(header)
    assembler = FrameAssembler(header)
    n_done = 0

    def run(frames: list[Frame]) -> Iterator[tuple[Frame, FrameResult]]:
        nonlocal n_done
        for frame in frames:
            n_done += 1
            if (n_done - 1) % every == 0:
                yield frame, pipeline.process(frame)

    per_line = incremental and pipeline.handles_lines
    for line in lines:
        accepted = assembler.counters["lines_accepted"]
        try:
            frames = assembler.add(line, time.time_ns())
        except ProtocolError as exc:
            log.warning("skipped a line: %s", exc)
            continue
        _log_notes(assembler)
        if per_line and assembler.counters["lines_accepted"] > accepted:
            # The line's own frame after its per-line work; older frames it completed before it (their
            # tracker updates the motion hint this frame's lines use).
            key = line_key(line)
            if any((f.plane, f.frame) == key for f in frames):
                pipeline.on_line(line)
                yield from run(frames)
            else:
                yield from run(frames)
                pipeline.on_line(line)
            continue
        yield from run(frames)
    frames = assembler.flush()
    _log_notes(assembler)
    yield from run(frames)


def _log_notes(assembler: FrameAssembler) -> None:
    for note in assembler.take_notes():
        level = logging.WARNING if note.level in (Level.WARNING, Level.ERROR) else logging.INFO
        log.log(level, "%s: %s", note.code, note.message)


def pose_record(pose: PoseFrame) -> dict:
    """A PoseFrame as a JSON-ready dict with the message's field names (tuples become lists)."""
    return dataclasses.asdict(pose)


def write_jsonl(records: Iterable[dict], out: IO[str] | str | Path) -> int:
    """Write dicts as JSON lines to a path or an open text file; returns the count."""
    if isinstance(out, str | Path):
        with open(out, "w") as fh:
            return write_jsonl(records, fh)
    n = 0
    for rec in records:
        out.write(json.dumps(rec) + "\n")
        n += 1
    return n
