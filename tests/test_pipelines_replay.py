"""Offline replay helpers: the reader thread that reads an MRD file's lines ahead of the reconstruction."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from smarttrack.forward.spins import SimulationGrid
from smarttrack.pipelines.replay import prefetched
from smarttrack.protocol.mrd import read_mrd, write_mrd
from smarttrack.simulation.scenarios import make_scenario
from smarttrack.simulation.sequence import small_header

TINY_GRID = SimulationGrid(spacing_mm=0.5, box_mm=(8.0, 8.0))  # a needle's few spins: the lines, not the image


def _prefetch_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "prefetch" and t.is_alive()]


def test_every_item_comes_in_order_through_a_short_queue():
    assert list(prefetched(iter(range(1000)), chunk=7, max_chunks=2)) == list(range(1000))
    assert list(prefetched([], chunk=3)) == []
    with pytest.raises(ValueError, match="chunk"):
        next(prefetched([1], chunk=0))


def test_a_source_error_is_raised_where_its_item_would_have_come():
    def source():
        yield from range(5)
        raise ValueError("acquisition[5].data: not finite")

    got = []
    with pytest.raises(ValueError, match="acquisition"):
        for item in prefetched(source(), chunk=2):
            got.append(item)
    assert got == [0, 1, 2, 3, 4]
    assert not _prefetch_threads()


def test_closing_early_stops_the_reader_and_closes_the_source_in_its_thread():
    closed_in: list[str] = []

    class Source:
        def __init__(self):
            self.i = 0

        def __iter__(self):
            return self

        def __next__(self):
            self.i += 1
            return self.i

        def close(self):
            closed_in.append(threading.current_thread().name)

    it = prefetched(Source(), chunk=4, max_chunks=2)  # an endless source, two chunks ahead at most
    assert [next(it) for _ in range(6)] == [1, 2, 3, 4, 5, 6]
    it.close()
    assert closed_in == ["prefetch"]
    assert not _prefetch_threads()


def test_an_mrd_files_lines_are_read_ahead_unchanged(tmp_path):
    header = small_header("prefetch")
    lines = [line for _, line in make_scenario("needle-stationary", header=header, n_frames=1, grid=TINY_GRID).lines()]
    path = tmp_path / "r.h5"
    write_mrd(path, header, lines)
    _, direct = read_mrd(path)
    expected = list(direct)  # exhausted: the file is closed before the second reader opens it
    _, reader = read_mrd(path)
    got = list(prefetched(reader, chunk=5))
    assert len(got) == len(expected) == len(lines)
    for a, b in zip(got, expected, strict=True):
        assert (a.idx, a.flags, a.acquisition_time_stamp) == (b.idx, b.flags, b.acquisition_time_stamp)
        np.testing.assert_array_equal(a.data, b.data)
