"""The batch reader of MRD files against the per-line reader (``read_mrd(..., bulk=False)``), its oracle.

Both must give identical lines, notes and errors on our own files and on the foreign conventions of
tests/foreign_mrd.py (written with the ismrmrd library directly).
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from foreign_mrd import CONVENTIONS, write_foreign_mrd

from smarttrack.forward.spins import SimulationGrid
from smarttrack.protocol.errors import ProtocolError
from smarttrack.protocol.messages import AcqFlag
from smarttrack.protocol.mrd import read_mrd, write_mrd
from smarttrack.simulation.scenarios import make_scenario
from smarttrack.simulation.sequence import golden_angle_header, offcentre_reversed_echoes, small_header

TINY_GRID = SimulationGrid(spacing_mm=0.5, box_mm=(8.0, 8.0))


@pytest.fixture(scope="module")
def stream():
    h = offcentre_reversed_echoes(small_header("bulk-small"))
    sc = make_scenario("needle-stationary", header=h, n_frames=8, grid=TINY_GRID, seed=4)
    return h, list(sc.lines())


@pytest.fixture(scope="module")
def files(stream, tmp_path_factory):
    h, lines = stream
    d = tmp_path_factory.mktemp("bulk")
    out = {name: write_foreign_mrd(d / f"{name}.h5", h, lines, conv).path for name, conv in CONVENTIONS.items()}
    golden = golden_angle_header(8, h)
    sc = make_scenario("needle-stationary", header=golden, n_frames=8, grid=TINY_GRID, seed=5)
    out["golden"] = write_foreign_mrd(d / "golden.h5", golden, sc.lines(), CONVENTIONS["vendor"]).path
    write_mrd(d / "ours.h5", h, (line for _, line in lines))
    out["ours"] = d / "ours.h5"
    return out


def _read_all(path, bulk):
    header, it = read_mrd(path, bulk=bulk)
    lines = list(it)
    return header, lines, it


def _assert_same_line(a, b):
    for name in (
        "measurement_uid",
        "scan_counter",
        "acquisition_time_stamp",
        "sent_ns",
        "flags",
        "idx",
        "center_sample",
        "position",
        "read_dir",
        "phase_dir",
        "slice_dir",
        "sample_time_us",
    ):
        va, vb = getattr(a, name), getattr(b, name)
        assert va == vb and type(va) is type(vb), name
    for name in ("position", "read_dir", "phase_dir", "slice_dir"):
        assert [type(x) for x in getattr(a, name)] == [type(x) for x in getattr(b, name)], name
    assert a.data.dtype == b.data.dtype and a.data.shape == b.data.shape
    assert np.array_equal(a.data, b.data)
    assert not a.data.flags.writeable and not b.data.flags.writeable
    assert (a.traj is None) == (b.traj is None)
    if a.traj is not None:
        assert a.traj.dtype == b.traj.dtype and a.traj.shape == b.traj.shape
        assert np.array_equal(a.traj, b.traj)


@pytest.mark.parametrize("name", [*sorted(CONVENTIONS), "golden", "ours"])
def test_batch_reader_gives_the_per_line_readers_lines(files, name):
    h_bulk, bulk, it_bulk = _read_all(files[name], True)
    h_ref, ref, it_ref = _read_all(files[name], False)
    assert h_bulk == h_ref
    assert it_bulk.notes == it_ref.notes and it_bulk.skipped == it_ref.skipped
    assert len(bulk) == len(ref) > 0
    assert it_bulk.n_per_line == 0  # every line of a clean file came from its checked batch
    assert it_ref.n_per_line == len(ref)
    for a, b in zip(bulk, ref, strict=True):
        _assert_same_line(a, b)


def _corrupt(path, row, change):
    with h5py.File(path, "r+") as h5:
        dset = h5["dataset/data"]
        acq = dset[row]
        change(acq)
        dset[row] = acq


def _set_nan(acq):
    acq["data"][3] = np.nan


def _flip_reverse(acq):
    acq["head"]["flags"] ^= np.uint64(AcqFlag.IS_REVERSE.bit)


def _tilt_read_dir(acq):
    acq["head"]["read_dir"][1] += np.float32(0.01)


def _wrong_channels(acq):
    acq["head"]["active_channels"] += 1


def _traj_too_far(acq):
    acq["traj"][0] = np.float32(3.0)


@pytest.mark.parametrize("change", [_set_nan, _flip_reverse, _tilt_read_dir, _wrong_channels, _traj_too_far])
@pytest.mark.parametrize("name", ["ours", "vendor"])
def test_batch_reader_refuses_a_bad_line_as_the_per_line_reader_does(files, tmp_path, name, change):
    path = tmp_path / "bad.h5"
    path.write_bytes(files[name].read_bytes())
    with h5py.File(path, "r") as h5:
        n = len(h5["dataset/data"])
        has_traj = int(h5["dataset/data"][n - 7]["head"]["trajectory_dimensions"]) > 0
    if change is _traj_too_far and not has_traj:
        pytest.skip("this file's lines carry no traj")
    _corrupt(path, n - 7, change)
    outcomes = []
    for bulk in (True, False):
        header, it = read_mrd(path, bulk=bulk)
        good = []
        with pytest.raises(ProtocolError) as exc:
            for line in it:
                good.append(line)
        outcomes.append((good, exc.value.field, exc.value.reason))
    (good_b, field_b, reason_b), (good_r, field_r, reason_r) = outcomes
    assert field_b == field_r and reason_b == reason_r
    assert field_b.startswith(f"acquisition[{n - 7}]")
    assert len(good_b) == len(good_r) > 0
    for a, b in zip(good_b, good_r, strict=True):
        _assert_same_line(a, b)


def test_batch_reader_reads_a_traj_of_three_dimensions_as_the_per_line_reader(files, tmp_path):
    """Gadgetron-style traj (kx, ky, density weight): the weight may exceed 1 and is not the line's traj."""
    import ismrmrd

    with ismrmrd.File(str(files["vendor"]), "r") as f:
        container = f["dataset"]
        doc = container.header
        acqs = list(container.acquisitions)
    out = []
    for acq in acqs:
        traj = None
        if acq.traj.size:
            weight = np.full((acq.number_of_samples, 1), 2.5, np.float32)
            traj = np.hstack([acq.traj[:, :2], weight])
        new = ismrmrd.Acquisition.from_array(acq.data, traj)
        head = acq.getHead()
        head.trajectory_dimensions = 0 if traj is None else 3
        new.setHead(head)
        out.append(new)
    path = tmp_path / "traj3.h5"
    with ismrmrd.File(str(path), "w") as f:
        f["dataset"].acquisitions = out
        f["dataset"].header = doc
    _, bulk, it_bulk = _read_all(path, True)
    _, ref, _ = _read_all(path, False)
    assert any(line.traj is not None for line in bulk)
    assert it_bulk.n_per_line == 0
    for a, b in zip(bulk, ref, strict=True):
        _assert_same_line(a, b)
