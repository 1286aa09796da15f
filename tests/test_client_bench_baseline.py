"""``make bench``'s speed section against a git revision (``--speed-baseline``): the revision's pipelines/ runs
in the same loop, line by line, and is reported stage by stage beside this checkout's."""

import pytest

from smarttrack.client import bench, tracker_bench


@pytest.mark.slow  # three paper-protocol pipelines, the frame-end and spreading timings: ~16 s
def test_speed_section_runs_a_revisions_pipelines_beside_this_checkouts(capsys):
    try:
        tracker_bench.load_baseline("HEAD", "chain")
    except RuntimeError as exc:  # a checkout without git history (an exported tree)
        pytest.skip(str(exc))
    r = bench.bench_incremental(2, passes=1, baseline="HEAD")
    now, then = r["incremental"], r["baseline"]
    assert then["revision"] == "HEAD"
    # the same frames, each posed line by line on both
    assert then["frames"] == now["frames"] == 2
    assert then["paths"] == now["paths"] == {"incremental": 2}
    assert set(now["stage_cpu_ms"]) == set(then["stage_cpu_ms"]) >= {"phase_correlation", "ml_refinement"}
    bench._print_incremental(r, None)
    out = capsys.readouterr().out
    assert "this checkout against HEAD" in out and "ml_refinement" in out
