"""MRD files written by the ismrmrd library in other tools' conventions (tests/foreign_mrd.py): that they are
valid MRD and hold what their convention says, and that replaying them tracks as well as our own stream.

The accuracy tests replay each file the way ``smart-client replay`` does (``protocol.mrd.read_mrd`` ->
``pipelines.replay.replay_lines`` with the spheres chain) and compare with the same simulated lines in our
own conventions; the goal is the same mean error within 0.02 mm and no identity swaps.
"""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import ismrmrd
import ismrmrd.xsd as mrdxml
import numpy as np
import pytest
from foreign_mrd import (
    ACCURACY_CASES,
    CONVENTIONS,
    accuracy_header,
    acquisition_traj,
    angular_index,
    mrd_center_sample,
    write_foreign_mrd,
    write_scenario,
)

from smarttrack.forward.spins import SimulationGrid
from smarttrack.protocol.messages import AcqFlag
from smarttrack.protocol.timebase import infer_tick_us
from smarttrack.protocol.trajectory import bit_reversed_frame_offsets, radial_angles
from smarttrack.simulation.scenarios import make_scenario
from smarttrack.simulation.sequence import (
    frame_profiles,
    golden_angle_header,
    offcentre_reversed_echoes,
    paper_header,
    small_header,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TINY_GRID = SimulationGrid(spacing_mm=0.5, box_mm=(8.0, 8.0))


@pytest.fixture(scope="module")
def stream():
    """A small off-centre stream covering every profile once (8 frames of acceleration 8)."""
    h = offcentre_reversed_echoes(small_header("foreign-small"))
    sc = make_scenario("needle-stationary", header=h, n_frames=8, grid=TINY_GRID, seed=4)
    return h, list(sc.lines())


@pytest.fixture(scope="module")
def files(stream, tmp_path_factory):
    h, lines = stream
    d = tmp_path_factory.mktemp("foreign")
    return {name: write_foreign_mrd(d / f"{name}.h5", h, lines, conv) for name, conv in CONVENTIONS.items()}


def _read(path):
    with ismrmrd.File(str(path), "r") as f:
        container = f["dataset"]
        doc = container.header
        acqs = list(container.acquisitions)
    with h5py.File(path, "r") as h5:
        groups = set(h5)
        xml = h5["dataset/xml"][0]
    return doc, acqs, groups, xml.decode() if isinstance(xml, bytes) else str(xml)


@pytest.mark.parametrize("name", sorted(CONVENTIONS))
def test_foreign_file_is_plain_mrd_that_ismrmrd_reads(files, stream, name):
    h, lines = stream
    ff = files[name]
    doc, acqs, groups, xml = _read(ff.path)
    assert groups == {"dataset"}  # nothing of ours beside the MRD group
    assert mrdxml.CreateFromDocument(xml).encoding[0].trajectory == mrdxml.trajectoryType.RADIAL
    assert "trajectoryDescription" not in xml and "userParameter" not in xml and "tick" not in xml
    enc = doc.encoding[0]
    assert enc.trajectoryDescription is None and doc.userParameters is None
    assert (enc.encodedSpace.matrixSize.x, enc.encodedSpace.matrixSize.y) == (h.n_samples, h.n_profiles)
    assert enc.encodedSpace.fieldOfView_mm.x == pytest.approx(h.fov_mm[0] * h.oversampling)
    assert (enc.reconSpace.matrixSize.x, enc.reconSpace.matrixSize.y) == h.matrix
    assert enc.encodingLimits.contrast.maximum == h.n_echoes - 1 and enc.encodingLimits.repetition.maximum == 7
    assert doc.sequenceParameters.TE == list(h.te_ms) and doc.sequenceParameters.TR == [h.tr_ms]
    assert doc.acquisitionSystemInformation.receiverChannels == h.n_coils
    assert len(acqs) == ff.n_noise + len(lines) == 2 + 8 * h.profiles_per_frame * h.n_echoes
    noise, imaging = acqs[: ff.n_noise], acqs[ff.n_noise :]
    assert all(a.isFlagSet(ismrmrd.ACQ_IS_NOISE_MEASUREMENT) and a.trajectory_dimensions == 0 for a in noise)
    assert not any(a.isFlagSet(ismrmrd.ACQ_IS_NOISE_MEASUREMENT) for a in imaging)
    assert [a.scan_counter for a in acqs] == list(range(1, len(acqs) + 1))


@pytest.mark.parametrize("name", sorted(CONVENTIONS))
def test_foreign_file_holds_what_its_convention_says(files, stream, name):
    h, lines = stream
    ff = files[name]
    conv = ff.convention
    _, acqs, _, _ = _read(ff.path)
    imaging = acqs[ff.n_noise :]
    for (t, line), acq in zip(lines, imaging, strict=True):
        e, p = line.idx.contrast, line.idx.kspace_encode_step_1
        np.testing.assert_array_equal(acq.data, line.data)  # as acquired: reversed echoes stay reversed
        assert acq.isFlagSet(ismrmrd.ACQ_IS_REVERSE) == line.has(AcqFlag.IS_REVERSE) == (e % 2 == 1)
        assert acq.trajectory_dimensions == 2 and acq.traj.shape == (h.n_samples, 2)
        np.testing.assert_array_equal(acq.traj, acquisition_traj(h, p, e))
        # MRD's centre counts in acquisition order: the traj is at k = 0 exactly there.
        assert acq.center_sample == mrd_center_sample(h, e) == (62 if e % 2 else 64)
        np.testing.assert_allclose(acq.traj[acq.center_sample], 0.0, atol=1e-7)
        assert acq.acquisition_time_stamp == conv.stamp_origin_ticks + math.floor(t * 1e6 / conv.tick_us + 1e-9)
        mask_bits = [acq.isChannelActive(c) for c in range(h.n_coils)]
        assert mask_bits == [conv.channel_mask] * h.n_coils and acq.active_channels == h.n_coils
        assert acq.idx.kspace_encode_step_1 == ff.numbering[p]
        assert (acq.idx.repetition, acq.idx.contrast, acq.idx.slice) == (line.idx.repetition, e, 0)
    k_max = max(float(np.linalg.norm(a.traj, axis=-1).max()) for a in imaging)
    assert k_max == pytest.approx(65 / 128)  # the off-centre reversed echoes reach past 0.5
    profiles = {}
    for a in imaging:
        profiles.setdefault(a.idx.repetition, set()).add(a.idx.kspace_encode_step_1)
    offsets = (bit_reversed_frame_offsets(h.acceleration) * h.acceleration).astype(int)
    for r, got in profiles.items():
        if conv.angle_numbering:
            assert got == {int(offsets[r]) + h.acceleration * j for j in range(h.profiles_per_frame)}
        else:
            assert got == set(frame_profiles(h, r).tolist())


def test_vendor_stamps_give_the_tick_back_against_tr(files, stream):
    h, _ = stream
    ff = files["vendor"]
    _, acqs, _, _ = _read(ff.path)
    first_echo = [a.acquisition_time_stamp for a in acqs[ff.n_noise :] if a.idx.contrast == 0]
    assert first_echo[0] >= 14_400_000  # a clock since midnight, not since the first line
    assert infer_tick_us(first_echo, h.tr_ms) == pytest.approx(2500.0, rel=0.02)


def test_angular_index_numbers_the_paper_protocol_by_angle():
    h = paper_header()
    rank = angular_index(h.angles_rad)
    assert sorted(rank.tolist()) == list(range(192))
    assert rank[frame_profiles(h, 0)].tolist() == list(range(0, 192, 16))  # frame 0: 0, 16, 32, ... 176
    offsets = (bit_reversed_frame_offsets(16) * 16).astype(int)
    for f in range(16):
        assert rank[frame_profiles(h, f)].tolist() == [int(offsets[f]) + 16 * j for j in range(12)]
    # Directions do not matter: the alternate spokes (+ pi) and their unreversed table give one numbering.
    np.testing.assert_array_equal(angular_index(radial_angles(192, 16, alternate=False)), rank)
    with pytest.raises(ValueError, match="share one spoke"):
        angular_index([0.0, np.pi])
    # The paper protocol's reversed echoes one sample off centre reach 193/384 = 0.5026 cycles/pixel.
    off = offcentre_reversed_echoes(h)
    assert float(np.linalg.norm(acquisition_traj(off, 5, 1), axis=-1).max()) == pytest.approx(0.5026, abs=1e-4)
    assert float(np.linalg.norm(acquisition_traj(off, 5, 0), axis=-1).max()) == pytest.approx(0.5)


def test_golden_angle_file_has_a_new_pattern_every_repetition(tmp_path):
    h = golden_angle_header(4, offcentre_reversed_echoes(small_header("foreign-golden")))
    sc = make_scenario("needle-stationary", header=h, n_frames=4, grid=TINY_GRID, seed=5)
    ff = write_scenario(tmp_path / "golden.h5", sc, CONVENTIONS["vendor"])
    assert (tmp_path / "golden.truth.jsonl").exists()
    doc, acqs, _, _ = _read(ff.path)
    assert doc.encoding[0].encodingLimits.kspace_encoding_step_1.maximum == h.n_profiles - 1 == 31
    assert sorted(ff.numbering.tolist()) == list(range(32))
    sets = {}
    for a in acqs[ff.n_noise :]:
        sets.setdefault(a.idx.repetition, set()).add(a.idx.kspace_encode_step_1)
    assert sorted(sets) == [0, 1, 2, 3] and all(len(s) == h.profiles_per_frame for s in sets.values())
    assert set().union(*sets.values()) == set(range(32))


# ------------------------------------------------------------------------------------------------ accuracy
ACCURACY_FRAMES = 16  # two full sets of the small protocol's 8 bit-reversed frames


def _header(kind: str):
    return accuracy_header(kind, small_header(f"foreign-{kind}"), ACCURACY_FRAMES)


@pytest.fixture(scope="module")
def chain():
    from smarttrack.pipelines.chain import load_chain

    return load_chain(CONFIGS / "spheres.toml")


@pytest.fixture(scope="module")
def cache(small_template_cache):
    return small_template_cache  # the session's: the spheres templates of the small protocols, also used elsewhere


@pytest.fixture(scope="module")
def simulated():
    cache = {}

    def get(kind: str):
        if kind not in cache:
            sc = make_scenario("spheres-linear", header=_header(kind), n_frames=ACCURACY_FRAMES, seed=1)
            cache[kind] = (sc, list(sc.lines()))
        return cache[kind]

    return get


def _evaluate(chain, cache, header, lines, truth):
    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.evaluation import evaluate_poses
    from smarttrack.pipelines.replay import pose_record, replay_lines
    from smarttrack.pipelines.result import pose_frame

    results = list(replay_lines(Pipeline(chain, cache_dir=cache), header, lines))
    failures = [e for _, r in results for e in r.events if e.code == "stage_failed"]
    assert not failures, failures
    return evaluate_poses(truth, [pose_record(pose_frame(f, r)) for f, r in results])


@pytest.fixture(scope="module")
def own_accuracy(simulated, chain, cache):
    """Our own stream's accuracy, per protocol kind: replayed once and compared with each convention's file."""
    done = {}

    def get(kind: str):
        if kind not in done:
            sc, lines = simulated(kind)
            done[kind] = _evaluate(chain, cache, sc.header, (ln for _, ln in lines), sc.truth)
        return done[kind]

    return get


@pytest.mark.slow  # two full-stream replays through the spheres chain per case
@pytest.mark.parametrize("case", sorted(ACCURACY_CASES))
def test_foreign_file_tracks_as_well_as_our_own_stream(case, simulated, own_accuracy, chain, cache, tmp_path):
    from smarttrack.protocol.mrd import read_mrd

    convention, kind = ACCURACY_CASES[case]
    sc, lines = simulated(kind)
    ours = own_accuracy(kind)
    ff = write_foreign_mrd(tmp_path / f"{case}.h5", sc.header, lines, CONVENTIONS[convention])
    header, file_lines = read_mrd(ff.path)
    with file_lines:
        foreign = _evaluate(chain, cache, header, file_lines, sc.truth)
    print(
        f"{case}: ours {ours.mean_mm:.3f} mm ({ours.identity_swaps} swaps), "
        f"foreign {foreign.mean_mm:.3f} mm ({foreign.identity_swaps} swaps)"
    )
    assert header.n_profiles == sc.header.n_profiles and header.profiles_per_frame == sc.header.profiles_per_frame
    assert header.tick_us == pytest.approx(CONVENTIONS[convention].tick_us, rel=0.02)
    assert foreign.n_frames == ours.n_frames == ACCURACY_FRAMES
    assert ours.identity_swaps == 0 and foreign.identity_swaps == 0
    assert abs(foreign.mean_mm - ours.mean_mm) <= 0.02
