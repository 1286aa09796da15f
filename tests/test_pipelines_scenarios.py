"""The whole chain on short simulated streams against ground truth: the accuracy table, short versions.

The full table (300-frame streams) is in `make bench`; these use a few seconds of each scenario.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from smarttrack.client.bench import load_cases
from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.evaluation import evaluate_poses
from smarttrack.pipelines.replay import pose_record, replay_lines
from smarttrack.pipelines.result import pose_frame
from smarttrack.simulation.scenarios import SCENARIOS, make_scenario

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _run(name, config, n_frames, cache):
    data = read_chain_data(CONFIGS / config)
    sc = make_scenario(name, n_frames=n_frames, seed=1)
    pipe = Pipeline(parse_chain(data, config), cache_dir=cache)
    results = list(replay_lines(pipe, sc.header, (line for _, line in sc.lines())))
    poses = [pose_record(pose_frame(f, r)) for f, r in results]
    failures = [e for _, r in results for e in r.events if e.code == "stage_failed"]
    assert not failures, failures
    return evaluate_poses(sc.truth, poses), results


CASES = [c for c in load_cases() if c.test_frames is not None]


@pytest.mark.slow  # a full scenario replayed through its chain, per accuracy case
@pytest.mark.parametrize("case", CASES, ids=lambda c: c.scenario)
def test_scenario_meets_its_accuracy_case(template_cache, case):
    """The goals of configs/cases/accuracy.toml on each case's short stream."""
    ev, results = _run(case.scenario, f"{case.chain}.toml", case.test_frames, template_cache)
    assert ev.n_frames == case.test_frames
    assert not case.failures(ev, short=True), case.failures(ev, short=True)
    if case.scenario.startswith("spheres"):
        assert ev.n_devices == 5
    if case.scenario == "dualplane-needle":
        assert {f.plane for f, _ in results} == {0, 1}


def test_the_cases_name_shipped_chains_and_scenarios():
    from smarttrack.pipelines.chain import shipped_chains
    from smarttrack.simulation.scenarios import SCENARIOS

    cases = load_cases()
    assert {c.chain for c in cases} <= set(shipped_chains())
    assert {c.scenario for c in cases} <= set(SCENARIOS)
    assert len(CASES) == 6 and all(c.max or c.scenario in ("spheres-rotate", "dualplane-needle") for c in cases)


@pytest.mark.slow  # a recording simulated, replayed and evaluated end to end
def test_replay_and_evaluate_commands_on_an_mrd_recording(tmp_path, template_cache, capsys, monkeypatch):
    from smarttrack.client.main import main
    from smarttrack.simulation.scenarios import write_mrd

    mrd = tmp_path / "needle.h5"
    write_mrd(make_scenario("needle-straight", n_frames=17, seed=2), mrd)  # one full sliding window
    monkeypatch.setenv("SMARTTRACK_CACHE_DIR", str(template_cache))
    config = CONFIGS / "needle.toml"
    out = tmp_path / "replay"
    assert (
        main(["replay", "--mrd", str(mrd), "--config", str(config), "--out", str(out), "--images", "anatomical"]) == 0
    )
    assert (out / "truth.jsonl").exists() and (out / "anatomical.npz").exists()
    capsys.readouterr()
    assert (
        main(
            [
                "evaluate",
                "--truth",
                str(out / "truth.jsonl"),
                "--poses",
                str(out / "poses.jsonl"),
                "--json",
                "--figures",
                str(tmp_path / "fig"),
                "--images",
                str(out / "anatomical.npz"),
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert report["n_frames"] == 17 and report["mean_mm"] <= 0.5
    assert {p.name for p in (tmp_path / "fig").glob("*.png")} == {
        "position_fh.png",
        "error.png",
        "anatomical_overlay.png",
    }


def _shuffled_within_frames(lines, per_frame, seed):
    """Each frame's lines in a random order (the simulator sends frames whole, planes interleaved frame by
    frame); the ACQ_*_IN_REPETITION flags stay on their original lines."""
    rng = np.random.default_rng(seed)
    assert len(lines) % per_frame == 0
    return [ln for f in range(0, len(lines), per_frame) for ln in (lines[f + i] for i in rng.permutation(per_frame))]


@pytest.mark.slow  # each case replays its scenario twice, ordered and shuffled
@pytest.mark.parametrize(
    "name, config, n_frames",  # n_frames per plane
    [
        ("spheres-linear", "spheres.toml", 32),
        pytest.param("dualplane-needle", "needle-dualplane.toml", 16, marks=pytest.mark.slow),
    ],
)
def test_lines_shuffled_within_each_frame_track_as_well_as_ordered(
    small_stream, small_templates, name, config, n_frames
):
    """The spec lets a frame's lines arrive in any order: the same stream shuffled frame by frame poses every
    frame, with the accuracy of the ordered stream."""
    # The session's stream and templates (tests/conftest.py), shared with the live tests of the same scenario.
    sc = small_stream(name, n_frames, 3)
    template_cache = small_templates(config.removesuffix(".toml"), SCENARIOS[name].planes)  # the session's
    ordered = [line for _, line in sc.lines]
    shuffled = _shuffled_within_frames(ordered, sc.header.profiles_per_frame * sc.header.n_echoes, seed=11)
    assert sum(a is not b for a, b in zip(ordered, shuffled, strict=True)) > 0.9 * len(ordered)
    runs = []
    for lines in (ordered, shuffled):
        pipe = Pipeline(parse_chain(read_chain_data(CONFIGS / config), config), cache_dir=template_cache)
        results = list(replay_lines(pipe, sc.header, lines))
        assert [(f.plane, f.frame) for f, _ in results] == [(t.plane, t.frame) for t in sc.truth.frames]
        assert all(f.complete for f, _ in results)
        runs.append(evaluate_poses(sc.truth, [pose_record(pose_frame(f, r)) for f, r in results]))
    ref, got = runs
    print(f"{name}: ordered {ref.mean_mm:.3f} mm, shuffled {got.mean_mm:.3f} mm")
    assert got.n_frames == ref.n_frames == n_frames * len(SCENARIOS[name].planes)
    assert got.identity_swaps == ref.identity_swaps == 0 and got.frames_lost == ref.frames_lost
    assert abs(got.mean_mm - ref.mean_mm) <= 0.01 and abs(got.max_mm - ref.max_mm) <= 0.05
