"""The whole chain on short simulated streams against ground truth: the accuracy table, short versions.

The full table (300-frame streams) is in `make bench`; these use a few seconds of each scenario.
"""

import json
from pathlib import Path

import pytest

from smarttrack.pipelines.chain import Pipeline, parse_chain, read_chain_data
from smarttrack.pipelines.evaluation import evaluate_poses
from smarttrack.pipelines.replay import pose_frame, pose_record, replay_lines
from smarttrack.simulation.scenarios import make_scenario

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def template_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("templates")


def _run(name, config, n_frames, cache):
    data = read_chain_data(CONFIGS / config)
    sc = make_scenario(name, n_frames=n_frames, seed=1)
    pipe = Pipeline(parse_chain(data, config), cache_dir=cache)
    results = list(replay_lines(pipe, sc.header, (line for _, line in sc.lines())))
    poses = [pose_record(pose_frame(f, r)) for f, r in results]
    failures = [e for _, r in results for e in r.events if e.code == "stage_failed"]
    assert not failures, failures
    return evaluate_poses(sc.truth, poses), results


def test_spheres_stationary_sub_pixel_without_swaps(template_cache):
    ev, _ = _run("spheres-stationary", "spheres.toml", 10, template_cache)
    assert ev.n_frames == 10 and ev.n_devices == 5
    assert ev.mean_mm <= 0.15 and ev.identity_swaps == 0 and ev.frames_lost == 0


def test_spheres_linear_follows_motion(template_cache):
    ev, _ = _run("spheres-linear", "spheres.toml", 16, template_cache)
    assert ev.mean_mm <= 0.30 and ev.identity_swaps == 0


def test_spheres_chaos_reacquires_within_three_frames(template_cache):
    ev, _ = _run("spheres-chaos", "spheres.toml", 24, template_cache)
    assert ev.identity_swaps == 0
    assert ev.max_reacquire_frames <= 3


@pytest.mark.parametrize("name, config", [("needle-straight", "needle.toml"), ("needle-45", "needle-45.toml")])
def test_needle_tip_within_half_a_millimetre(template_cache, name, config):
    ev, _ = _run(name, config, 10, template_cache)
    assert ev.mean_mm <= 0.5 and ev.frames_lost == 0


def test_dualplane_needle_tracked_in_3d(template_cache):
    ev, results = _run("dualplane-needle", "needle-dualplane.toml", 10, template_cache)
    assert {f.plane for f, _ in results} == {0, 1}
    # 3D error in scanner coordinates; the first (coronal) frame cannot know the anterior-posterior
    # position yet, the first sagittal frame supplies it.
    assert ev.max_reacquire_frames <= 1 and ev.mean_tracked_mm <= 0.5


def test_replay_and_evaluate_commands_on_an_mrd_recording(tmp_path, template_cache, capsys, monkeypatch):
    from smarttrack.client.main import main
    from smarttrack.simulation.scenarios import write_mrd

    mrd = tmp_path / "needle.h5"
    write_mrd(make_scenario("needle-straight", n_frames=17, seed=2), mrd)  # one full sliding window
    monkeypatch.setenv("SMARTTRACK_CACHE_DIR", str(template_cache))
    config = CONFIGS / "needle.toml"
    out = tmp_path / "replay"
    assert main(["replay", "--mrd", str(mrd), "--config", str(config), "--out", str(out),
                 "--images", "anatomical"]) == 0
    assert (out / "truth.jsonl").exists() and (out / "anatomical.npz").exists()
    capsys.readouterr()
    assert main(["evaluate", "--truth", str(out / "truth.jsonl"), "--poses", str(out / "poses.jsonl"), "--json",
                 "--figures", str(tmp_path / "fig"), "--images", str(out / "anatomical.npz")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["n_frames"] == 17 and report["mean_mm"] <= 0.5
    assert {p.name for p in (tmp_path / "fig").glob("*.png")} == {"position_fh.png", "error.png",
                                                                  "anatomical_overlay.png"}
