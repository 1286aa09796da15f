"""Offline replay: a recorded or simulated line stream through FrameAssembler and a Pipeline, in-process.

The same path the server takes (lines -> frames -> Pipeline), without a network: used by
``smart-client replay``, the benchmarks and the end-to-end tests.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, TypeVar

from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import Level, PoseFrame, ReadoutLine, SequenceHeader

from .assembly import FrameAssembler
from .chain import Pipeline
from .frame import Frame
from .incremental import line_key
from .result import FrameResult

__all__ = ["pose_record", "prefetched", "replay_lines", "write_jsonl"]

log = logging.getLogger(__name__)

T = TypeVar("T")

_END = object()  # the reader thread's last item: the source is exhausted


def prefetched(items: Iterable[T], chunk: int = 48, max_chunks: int = 16) -> Iterator[T]:
    """``items`` read ahead in a thread of their own, in chunks through a bounded queue.

    An MRD file's lines are read, checked and built in the reader thread while the caller's thread
    reconstructs: HDF5 reads, numpy and finufft release the GIL, so on two cores the reading hides behind the
    processing. The reader stays at most ``max_chunks`` chunks of ``chunk`` items ahead (bounded memory). An
    exception of the source is raised in the caller's thread where its item would have come. Closing the
    generator early (``close()``, or dropping it) stops the reader at its next chunk; the source's own
    ``close`` (an :class:`~smarttrack.protocol.mrd.MrdLines` closes its file) runs in the reader thread when it
    stops, so the file is never used by two threads at once.
    """
    if chunk < 1 or max_chunks < 1:
        raise ValueError(f"chunk and max_chunks must be >= 1, got {chunk}, {max_chunks}")
    q: queue.Queue = queue.Queue(maxsize=max_chunks)
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        it = iter(items)
        batch: list = []
        try:
            for item in it:
                batch.append(item)
                if len(batch) >= chunk:
                    if not put(batch):
                        return
                    batch = []
            if batch and not put(batch):
                return
            put(_END)
        except BaseException as exc:  # handed to the caller's thread after the items before it
            if not batch or put(batch):
                put(exc)
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    reader = threading.Thread(target=read, name="prefetch", daemon=True)
    reader.start()
    try:
        while True:
            got = q.get()
            if got is _END:
                return
            if isinstance(got, BaseException):
                raise got
            yield from got
    finally:
        stop.set()
        reader.join()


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
