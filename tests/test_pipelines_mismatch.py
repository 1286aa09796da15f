"""The template-mismatch cases (configs/cases/mismatch.toml): the bench's chain variants are valid chains, and a
case with a short stream meets its limits through the shipped chain (small protocol)."""

import pytest

from smarttrack.client.mismatch_bench import (
    CHAIN,
    PREFIX,
    VARIANTS,
    chain_with,
    evaluate_lines,
    load_mismatch_cases,
    matched_template,
)
from smarttrack.forward.spins import SimulationGrid
from smarttrack.simulation.scenarios import MISMATCHES, make_scenario
from smarttrack.simulation.sequence import small_header

CASES = load_mismatch_cases()
TESTED = [c for c in CASES if c.test_frames is not None]
STREAM_GRID = SimulationGrid(spacing_mm=0.3, box_mm=(15.0, 15.0))  # the stream's lattice, coarser for speed
# The template simulated over 15 x 15 mm instead of 25 x 25 mm: a third of the build time (10 s against 36 s on
# the loaded 2-core machine), the same case error to 0.003 mm (0.278 against 0.275 mm).
TEMPLATE_BOX = {"box_mm": [15.0, 15.0]}


def test_the_cases_are_every_mismatch_scenario_and_their_variants_parse():
    assert [c.scenario for c in CASES] == [PREFIX + k for k in MISMATCHES]
    assert len(TESTED) == 1 and all(c.max for c in CASES)
    stages = dict(chain_with(CHAIN).stages)
    for label, overrides in VARIANTS.items():
        chain = dict(chain_with(CHAIN, overrides).stages)
        for stage, params in overrides.items():
            for key, value in params.items():
                got = getattr(chain[stage], key)
                assert (list(got) if isinstance(got, tuple) else got) == value, label
                assert got != getattr(stages[stage], key), f"{label} changes nothing"
    matched = {k: matched_template(k) for k in MISMATCHES}
    assert {k for k, v in matched.items() if v} == {
        "radius-80",
        "radius-120",
        "chi-70",
        "chi-130",
        "t2s-10",
        "t2s-30",
        "t2s-50",
        "gradient-1ppm",
    }
    gradient = chain_with(CHAIN, template=matched["gradient-1ppm"]).template.settings.b0_gradient_hz_per_mm
    assert any(gradient)
    template = chain_with(CHAIN, template=matched["radius-80"]).template
    assert template.params == {"radius_mm": pytest.approx(0.2)}
    assert chain_with(CHAIN, template=matched["t2s-10"]).template.settings.t2star_ms == 10.0


@pytest.mark.slow  # a template of the small protocol is simulated, then the case's stream replayed
@pytest.mark.parametrize("case", TESTED, ids=lambda c: c.scenario)
def test_mismatch_case_meets_its_limits(tmp_path, case):
    sc = make_scenario(
        case.scenario, n_frames=case.test_frames, seed=1, header=small_header(f"test-{case.scenario}"), grid=STREAM_GRID
    )
    lines = [line for _, line in sc.lines()]
    ev, _, _ = evaluate_lines(sc, lines, chain_with(case.chain, template=TEMPLATE_BOX), cache_dir=tmp_path)
    print(f"{case.scenario}: {ev.text()}")
    assert ev.n_frames == case.test_frames and ev.n_devices == 5
    assert not case.failures(ev, short=True), case.failures(ev, short=True)
