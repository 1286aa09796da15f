"""Template mismatch: what each way the devices or the background differ from the template costs, and which
chain settings recover it.

``python -m smarttrack.client.bench --only mismatch [--frames N] [--scenarios a,b] [--mismatch-variants a,b]``

Every case of ``configs/cases/mismatch.toml``: a ``spheres-mismatch-*`` scenario
(:data:`smarttrack.simulation.scenarios.MISMATCHES`: spheres-stationary at SNR 25 with the sphere radius,
susceptibility, B0 offset or gradient, T2* or slab position changed) is simulated once and its lines replayed
through the shipped ``spheres`` chain with each of :data:`VARIANTS` (stage parameters changed, as a chain file
would change them), and, where the template has a parameter for the property (radius, susceptibility, T2*),
with the template simulated for the true value (``matched``).
Per run: the tracked error against the truth (mean, p95), frames lost (a device > 2 mm off or lost) and
identity swaps (:class:`smarttrack.pipelines.evaluation.Evaluation`); the case's goal is checked on the shipped
chain's run.
"""

from __future__ import annotations

import time
from typing import Any

# label -> stage overrides of the spheres chain; "shipped" is the chain as it is.
VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "shipped": {},
    "echoes 2-4": {"echo_product": {"echoes": [1, 2, 3]}},
    "echoes 1-3": {"echo_product": {"echoes": [0, 1, 2]}},
    "echoes 2-3": {"echo_product": {"echoes": [1, 2]}},
    "threshold 0.5": {"candidate_detection": {"threshold_std": 0.5}},
    "threshold 2": {"candidate_detection": {"threshold_std": 2.0}},
    "cancellation": {"peak_refinement": {"method": "cancellation"}},
    # The ML fit's low-k cut doubled: what a B0 gradient moves of the background's and the template's low k.
    "k >= 0.08": {"ml_refinement": {"background_k_min": [0.08]}},
    # The background field at the devices as the shipped chain estimates it (pipelines/off_resonance.py): off,
    # and with each device's frequency modelled within the readout too.
    "field off": {"ml_refinement": {"off_resonance": "none"}},
    "field + readout": {"ml_refinement": {"off_resonance": "field+readout"}},
}
MATCHED = "matched"  # the template simulated for the true property (where the template has a parameter for it)
MATCHED_ECHOES = "matched, 2-4"  # that template and the product of echoes 2-4
MATCHED_WIDE = "matched, k >= 0.08"  # that template and the ML fit's wider low-k cut
CHAIN = "spheres"
PREFIX = "spheres-mismatch-"
NOMINAL_RADIUS_MM = 0.25
NOMINAL_CHI_PPM = 5000.0


def matched_template(key: str) -> dict[str, Any] | None:
    """``[template]`` keys that simulate the template for mismatch ``key``'s true property (None: the
    template has no parameter for it)."""
    from smarttrack.simulation.scenarios import MISMATCHES

    m = MISMATCHES[key]
    if m.radius_scale != 1.0:
        return {"params": {"radius_mm": NOMINAL_RADIUS_MM * m.radius_scale}}
    if m.chi_scale != 1.0:
        return {"params": {"delta_chi_ppm": NOMINAL_CHI_PPM * m.chi_scale}}
    if m.t2star_ms is not None:
        return {"t2star_ms": m.t2star_ms}
    if m.gradient_ppm_per_cm is not None:
        from smarttrack.simulation.scenarios import mismatch_field
        from smarttrack.simulation.sequence import paper_header

        # The gradient in Hz/mm depends on the field strength only: the scenarios' paper protocol's.
        return {"b0_gradient_hz_per_mm": list(mismatch_field(paper_header(), m).gradient_hz_per_mm)}
    return None


def chain_with(config: str, stages: dict[str, dict[str, Any]] | None = None, template: dict | None = None):
    """A shipped chain with stage parameters and ``[template]`` keys replaced (as a chain file would)."""
    from smarttrack.pipelines.chain import chain_path, parse_chain, read_chain_data

    path = chain_path(config)
    data = read_chain_data(path)
    for stage in data["stage"]:
        stage.update((stages or {}).get(stage["name"], {}))
    if template:
        data["template"] = {**data["template"], **template}
    return parse_chain(data, str(path))


def evaluate_lines(sc, lines, chain, cache_dir=None) -> tuple[Any, list[dict], float]:
    """Replay ``lines`` of scenario ``sc`` through ``chain``: (Evaluation, pose records, p50 ms a frame)."""
    import numpy as np

    from smarttrack.pipelines.chain import Pipeline
    from smarttrack.pipelines.evaluation import evaluate_poses
    from smarttrack.pipelines.replay import pose_record, replay_lines
    from smarttrack.pipelines.result import pose_frame

    pipe = Pipeline(chain, cache_dir=cache_dir)
    poses, ms = [], []
    for frame, res in replay_lines(pipe, sc.header, lines):
        poses.append(pose_record(pose_frame(frame, res)))
        ms.append(res.processing_ms)
    return evaluate_poses(sc.truth, poses), poses, float(np.median(ms))


def load_mismatch_cases(path=None) -> list:
    """The cases of ``configs/cases/mismatch.toml`` (or ``path``): :class:`smarttrack.client.bench.Case`."""
    from smarttrack.pipelines.chain import shipped_chains_dir

    from .bench import load_cases

    return load_cases(path if path is not None else shipped_chains_dir() / "cases" / "mismatch.toml")


def bench_mismatch(
    keys: list[str] | None = None,
    variants: list[str] | None = None,
    n_frames: int | None = None,
    seeds: tuple[int, ...] | list[int] = (0,),
    matched: bool = True,
) -> list[dict]:
    """One row per mismatch case (``keys``: a subset of the MISMATCHES keys), seed and chain variant (module
    docstring); a seed draws other sphere positions, sizes, susceptibilities and noise."""
    from smarttrack.simulation.scenarios import MISMATCHES, SCENARIOS, make_scenario

    cases = [c for c in load_mismatch_cases() if keys is None or c.scenario.removeprefix(PREFIX) in keys]
    labels = list(VARIANTS) if variants is None else variants
    unknown = set(labels) - set(VARIANTS)
    if unknown:
        raise ValueError(f"unknown mismatch variants {sorted(unknown)}; known: {list(VARIANTS)}")
    rows = []
    for case in cases:
        name, key = case.scenario, case.scenario.removeprefix(PREFIX)
        runs = [(label, chain_with(case.chain, VARIANTS[label])) for label in labels]
        template = matched_template(key) if matched else None
        if template is not None:
            runs.append((MATCHED, chain_with(case.chain, template=template)))
            runs.append((MATCHED_ECHOES, chain_with(case.chain, VARIANTS["echoes 2-4"], template=template)))
            runs.append((MATCHED_WIDE, chain_with(case.chain, VARIANTS["k >= 0.08"], template=template)))
        for seed in seeds:
            t0 = time.perf_counter()
            sc = make_scenario(name, n_frames=n_frames, seed=seed)
            lines = [line for _, line in sc.lines()]
            sim_s = time.perf_counter() - t0
            for label, chain in runs:
                ev, _, p50 = evaluate_lines(sc, lines, chain)
                rows.append(
                    {
                        "mismatch": key,
                        "what": MISMATCHES[key].what,
                        "scenario": name,
                        "variant": label,
                        "seed": seed,
                        "goal": case.goal,
                        "pass": not case.failures(ev),
                        "snr": float(SCENARIOS[name].snr),
                        "frames": sc.n_frames,
                        "ms_p50": p50,
                        "simulate_s": sim_s,
                        **ev.as_dict(),
                    }
                )
    return rows


def summarize(rows: list[dict]) -> list[dict]:
    """Rows of the same mismatch and variant over seeds: mean of ``mean_mm`` / ``p95_mm``, the largest
    ``max_mm``, the sums of ``frames_lost`` / ``identity_swaps``, ``pass`` when every seed passes, and
    ``cost_mm``: ``mean_mm`` minus the shipped chain's on the reference (``none``) scenario."""
    import numpy as np

    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["mismatch"], r["variant"]), []).append(r)
    out = []
    for (key, label), rs in groups.items():
        out.append(
            {
                "mismatch": key,
                "what": rs[0]["what"],
                "variant": label,
                "goal": rs[0]["goal"],
                "seeds": len(rs),
                "frames": rs[0]["frames"],
                "snr": rs[0]["snr"],
                "mean_mm": float(np.mean([r["mean_mm"] for r in rs])),
                "p95_mm": float(np.mean([r["p95_mm"] for r in rs])),
                "max_mm": float(max(r["max_mm"] for r in rs)),
                "frames_lost": int(sum(r["frames_lost"] for r in rs)),
                "identity_swaps": int(sum(r["identity_swaps"] for r in rs)),
                "pass": all(r["pass"] for r in rs),
            }
        )
    ref = next((r["mean_mm"] for r in out if r["mismatch"] == "none" and r["variant"] == "shipped"), None)
    for r in out:
        r["cost_mm"] = r["mean_mm"] - ref if ref is not None else float("nan")
    return out


def print_mismatch(rows: list[dict]) -> None:
    if not rows:
        return
    table = summarize(rows)
    print(
        f"\n== template mismatch: spheres-mismatch-* (spheres-stationary, SNR {table[0]['snr']:g}, "
        f"{table[0]['frames']} frames, {table[0]['seeds']} seed(s)), configs/{CHAIN}.toml and variants =="
    )
    print(
        f"{'mismatch':34s} {'variant':18s} {'mean':>6s} {'cost':>6s} {'p95':>6s} {'max':>6s} {'lost':>4s} {'swaps':>5s}"
    )
    for r in table:
        goal = f"  {r['goal']} [{'PASS' if r['pass'] else 'FAIL'}]" if r["variant"] == "shipped" else ""
        print(
            f"{r['what']:34s} {r['variant']:18s} {r['mean_mm']:6.3f} {r['cost_mm']:+6.3f} {r['p95_mm']:6.3f} "
            f"{r['max_mm']:6.3f} {r['frames_lost']:4d} {r['identity_swaps']:5d}{goal}"
        )
    shipped = {r["mismatch"]: r for r in table if r["variant"] == "shipped"}
    best: dict[str, dict] = {}
    for r in table:
        if r["mismatch"] not in best or r["mean_mm"] < best[r["mismatch"]]["mean_mm"]:
            best[r["mismatch"]] = r
    print("\nper mismatch: the shipped chain's mean and the best variant's, mm")
    for key, r in best.items():
        b = shipped.get(key)
        text = f"{b['mean_mm']:6.3f}" if b else "     -"
        print(f"{r['what']:34s} shipped {text}   best {r['variant']:18s} {r['mean_mm']:6.3f}")
    print(
        "(mm, means over seeds; cost = mean minus the shipped chain's on spheres-stationary at SNR 25; lost = frames "
        "with a device > 2 mm off or lost, swaps: summed over seeds; matched = the template simulated for the true "
        "value; matched, 2-4: with the product of echoes 2-4; k >= 0.08: the ML fit's low-k cut doubled)"
    )
