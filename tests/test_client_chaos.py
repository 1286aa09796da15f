"""``smart-client chaos-soak``: the fault schedule and the frame faults as functions, and a short dense run
against real smart-router and smart-server processes whose report must add up (not meet the goals)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from server_helpers import REPO, synthetic_lines

from smarttrack.client.chaos_cmd import ChaosPlan, fault_schedule, frame_faults, header_to_pose_s
from smarttrack.protocol.messages import AcqFlag
from smarttrack.simulation.sequence import small_header


def test_chaos_fault_schedule_is_seeded_and_spaced_as_asked():
    plan = ChaosPlan(duration_s=1800, seed=4)
    a, b = fault_schedule(plan), fault_schedule(plan)
    assert a == b and a != fault_schedule(ChaosPlan(duration_s=1800, seed=5))
    kinds = [f.kind for f in a]
    assert kinds.count("kill") == 9  # every 180 s +/-10 %, none in the last 5 %
    assert kinds.count("stall") == 6 and kinds.count("te_change") == 15 and kinds.count("burst") == 12
    assert [f.params["variant"] for f in a if f.kind == "stall"][:2] == ["callback", "fifo"]
    assert all(0 < f.t_s <= 0.95 * 1800 for f in a) and [f.t_s for f in a] == sorted(f.t_s for f in a)
    assert not [f for f in fault_schedule(ChaosPlan(duration_s=60, kill_every_s=0)) if f.kind == "kill"]


def test_chaos_frame_faults_account_for_every_line():
    header = small_header("chaos-unit")
    lines = synthetic_lines(header, 1)
    rng = np.random.default_rng(0)
    plan = ChaosPlan(p_drop=0.5, p_duplicate=0.5, p_reorder=0.5)
    seen = {"dropped": 0, "duplicated": 0, "reordered": 0}
    for _ in range(50):
        out, done = frame_faults(lines, rng, plan)
        assert len(out) == len(lines) - done["dropped"] + done["duplicated"]
        assert [t for t, _ in out] == sorted(t for t, _ in out)  # sent at the frame's instants, in order
        counters = [ln.scan_counter for _, ln in out]
        assert set(counters) <= {ln.scan_counter for _, ln in lines}
        assert len(counters) - len(set(counters)) == done["duplicated"]
        flagged = [ln for _, ln in out if ln.has(AcqFlag.LAST_IN_REPETITION)]
        assert all(ln.scan_counter == lines[-1][1].scan_counter for ln in flagged)  # the flag stays on its line
        for k in seen:
            seen[k] += done[k]
    assert all(v > 0 for v in seen.values())


def test_a_te_change_before_its_measurements_first_pose_is_told_apart():
    """A TE change that falls on a new measurement's first frames waits for that measurement's configure, not
    for a bridge: the report names it ``te_change_at_start``, so the TE-change figure is the bridge's."""
    from types import SimpleNamespace

    s = 1_000_000_000

    def pose(frame, t_s):
        return SimpleNamespace(message=SimpleNamespace(measurement_uid="m1", plane=0, frame=frame), received_ns=t_s * s)

    rec = SimpleNamespace(
        headers=[
            {"uid": "m1", "why": "new_measurement", "time_ns": 0},
            {"uid": "m1", "why": "te_change", "time_ns": int(0.05 * s)},  # configure still running
            {"uid": "m1", "why": "te_change", "time_ns": 3 * s},  # while it streams
        ],
        poses=[pose(0, 1.5), pose(1, 1.6), pose(30, 3.2)],
        last_sent_ns={("m1", 0, 0): int(0.2 * s), ("m1", 0, 1): int(0.3 * s), ("m1", 0, 30): int(3.1 * s)},
        ended_ns=60 * s,
    )
    out = header_to_pose_s(rec)
    assert out["new_measurement"] == [1.5]
    assert out["te_change_at_start"] == [pytest.approx(1.45)]
    assert out["te_change"] == [pytest.approx(0.2)]


@pytest.mark.zenoh
@pytest.mark.slow
def test_chaos_soak_short_dense_run_reports_consistent_accounting(tmp_path, small_stream, streams_dir, warm_cache):
    # The session's stream and templates (spheres-linear on the small protocol, seed 0, kept in the streams
    # folder): the run's seconds go to the faults, not to simulating what other tests simulate too.
    small_stream("spheres-linear", 24, 0)
    out = tmp_path / "chaos"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "smarttrack.client.main",
            "chaos-soak",
            "--small",
            "--frames",
            "24",
            "--seed",
            "0",
            "--duration-s",
            "20",
            "--out",
            str(out),
            "--streams-dir",
            str(streams_dir),
            "--cache-dir",
            str(warm_cache),
            "--kill-every-s",
            "12",
            "--stall-every-s",
            "20",
            "--stall-s",
            "3",
            "--te-change-every-s",
            "10",
            "--flood-every-s",
            "20",
            "--flood-queries",
            "50",
            "--burst-every-s",
            "20",
            "--burst-s",
            "2",
            "--p-drop",
            "0.2",
            "--p-duplicate",
            "0.2",
            "--p-reorder",
            "0.2",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = json.loads((out / "report.json").read_text())
    ln = r["lines"]
    assert ln["sent"] == ln["generated"] - ln["dropped_on_purpose"] + ln["duplicated"]
    assert ln["dropped_on_purpose"] > 0 and ln["duplicated"] > 0 and ln["reordered_frames"] > 0
    assert ln["sent"] == ln["sent_while_server_up"] + ln["sent_during_restarts"]
    per = ln["per_server_process"]
    assert len(per) == r["faults"]["kill"] + 1 == 2 and all(p["complete"] for p in per)
    assert ln["exact"] and all(p["exact"] for p in per)  # the stream was held at every reading
    assert sum(p["lines_sent"] for p in per) == ln["sent_while_server_up"] > 0
    assert sum(p["lines_counted"] for p in per) == ln["counted_by_server"] > 0
    assert ln["lost_in_epochs"] == ln["sent_while_server_up"] - ln["counted_by_server"]
    assert ln["lost_silently"] == ln["lost_in_epochs"] - ln["unmatched_while_up"]
    # Every line sent during the restart is named: dropped by Zenoh for want of a subscriber, counted by the
    # next server before its first reading, or put down the killed server's link.
    rs = ln["during_restarts"]
    assert rs["sent"] == ln["sent_during_restarts"] > 0 and rs["explained"]
    assert rs["unmatched"] > 0  # the server was down for longer than its death took to reach the scanner
    sa = r["server_line_accounts"]
    assert sa["measurements"] >= 1 and sa["lines_missing"] <= sa["lines_expected"]
    assert {"stall_callback", "flood", "burst", "te_change"} <= set(r["faults"])
    assert len({p["pid"] for p in r["server_rss"]["per_server_process"]}) == 2
    assert r["server_rss"]["max_mib"] > 10
    assert len(r["pose_gaps"]["restarts"]) == 1  # poses came back after the kill
    longest = r["pose_gaps"]["longest"][0]  # where its time went, from the pose that ended it
    assert longest["processing_ms"] > 0 and longest["gap_ms"] > 0 and "server_wait_ms" in longest
    assert 0 < r["frames"]["posed"] <= r["frames"]["sent"]
    lat = r["latency_end_to_end_ms"]
    assert lat["n"] == r["frames"]["poses_received"] and 0 < lat["p50"] <= lat["p99"]
    it = r["integrity"]
    assert it["tracking_reports"] > 0 and 0 <= it["tracking_off_2mm"] <= it["tracking_reports"]
    assert it["identity_changes_silent"] <= it["identity_changes"]
    assert it["frames_with_silent_identity_changes"] <= it["identity_changes_silent"]
    assert len(r["header_to_pose_s"]["new_measurement"]) >= 1
    assert set(r["goals"]) == {"lines_lost_silently==0", "tracking_off_2mm==0", "silent_identity_changes==0"}
    text = (out / "report.txt").read_text()
    assert "lost silently: " in text and "during restarts: " in text and text in proc.stdout
    for name in ("faults.jsonl", "server_rss.csv", "server_rss.png", "server.log", "router.log"):
        assert (out / name).stat().st_size > 0, name
