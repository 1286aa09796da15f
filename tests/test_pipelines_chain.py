import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest
from pipelines_helpers import BlobTemplate, synthetic_frames, track_frames

from smarttrack.forward.devices import make_device
from smarttrack.forward.provider import TableSettings, TemplateProvider, template_path
from smarttrack.forward.spins import SimulationGrid
from smarttrack.pipelines.chain import (
    ChainConfigError,
    ConfigureError,
    Pipeline,
    load_chain,
    parse_chain,
    read_chain_data,
)
from smarttrack.protocol.messages import DeviceState
from smarttrack.simulation.sequence import small_header

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _provider(header, blob):
    """The blob template served the way the pipeline gets every template: a provider's angular tables."""
    return TemplateProvider.from_function(header, lambda plane, echo, k, t: blob.echo_kspace(echo, k), name="blob")


def _chain_dict(n_devices=2):
    data = read_chain_data(CONFIGS / "spheres.toml")
    data["n_devices"] = n_devices
    del data["template"]  # the tests give their own template
    return data


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.toml")), ids=lambda p: p.name)
def test_load_chain_reads_every_shipped_config(path):
    chain = load_chain(path)
    assert chain.stages and chain.template is not None
    assert chain.template.settings == TableSettings()  # the paper's grid, T2* and eps
    assert [n for n, _ in chain.stages][:2] == ["readout_reversal", "readout_oversampling"]


def test_template_section_sets_the_grid_background_and_table():
    data = {
        "template": {
            "device": "sphere",
            "spacing_mm": 0.2,
            "box_mm": [20, 16.0],
            "coarse_factor": 2,
            "t2star_ms": 45,
            "eps": 1e-5,
            "n_theta": 512,
            "max_center_shift": 1.5,
            "b0_gradient_hz_per_mm": [2, -3.5, 0],
        },
        "stage": [{"name": "readout_reversal"}],
    }
    settings = parse_chain(data, "x.toml").template.settings
    assert settings == TableSettings(
        grid=SimulationGrid(spacing_mm=0.2, box_mm=(20.0, 16.0), coarse_factor=2),
        t2star_ms=45.0,
        eps=1e-5,
        n_theta=512,
        max_center_shift=1.5,
        b0_gradient_hz_per_mm=(2.0, -3.5, 0.0),
    )
    data["template"]["box_mm"] = 18
    assert parse_chain(data, "x.toml").template.settings.grid.box_mm == (18.0, 18.0)


def _write(tmp_path, text):
    p = tmp_path / "chain.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "body, where, reason",
    [
        ('[[stage]]\nname = "fourier_magic"\n', "stage[0] 'fourier_magic'.name", "unknown stage"),
        ('[[stage]]\nname = "candidate_detection"\nn_maxx = 3\n', "candidate_detection'.n_maxx", "unknown parameter"),
        ('[[stage]]\nname = "candidate_detection"\nn_max = "ten"\n', "'.n_max", "expected an integer"),
        ('[[stage]]\nname = "candidate_detection"\nneighbourhood_px = 6\n', ".neighbourhood_px", "odd"),
        ('[[stage]]\nname = "phase_correlation"\neps = 2.0\n', "phase_correlation'.eps", "must be in"),
        ('[[stage]]\nname = "echo_product"\nechoes = [1, 1]\n', "echo_product'.echoes", "repeats"),
        ('[[stage]]\nname = "tracker"\nmodel = "psychic"\n', "tracker'.model", "white_noise_acceleration"),
        ('n_devices = 0\n[[stage]]\nname = "tracker"\n', "n_devices", "must be in"),
        ('speed = 3\n[[stage]]\nname = "tracker"\n', "speed", "unknown key"),
        ('[template]\nparams = {}\n[[stage]]\nname = "tracker"\n', "template.device", "missing"),
        (
            '[template]\ndevice = "sphere"\ncache_dir = "out/templates"\n[[stage]]\nname = "tracker"\n',
            "template.cache_dir",
            "pipeline's cache directory",
        ),
        (
            '[template]\ndevice = "sphere"\nspacing_mm = 0\n[[stage]]\nname = "tracker"\n',
            "template.spacing_mm",
            "must be in [0.01, 2] mm",
        ),
        (
            '[template]\ndevice = "sphere"\nbox_mm = [10, 10, 10]\n[[stage]]\nname = "tracker"\n',
            "template.box_mm",
            "[read, phase]",
        ),
        (
            '[template]\ndevice = "sphere"\nbox_mm = [10, "x"]\n[[stage]]\nname = "tracker"\n',
            "template.box_mm[1]",
            "expected a number",
        ),
        (
            '[template]\ndevice = "sphere"\nbox_mm = 0.3\n[[stage]]\nname = "tracker"\n',
            "template.box_mm",
            "fewer than 4 spins",
        ),
        (
            '[template]\ndevice = "sphere"\nt2star_ms = -3\n[[stage]]\nname = "tracker"\n',
            "template.t2star_ms",
            "must be in",
        ),
        ('[template]\ndevice = "sphere"\neps = 0.5\n[[stage]]\nname = "tracker"\n', "template.eps", "must be in"),
        (
            '[template]\ndevice = "sphere"\nb0_gradient_hz_per_mm = [1, 2]\n[[stage]]\nname = "tracker"\n',
            "template.b0_gradient_hz_per_mm",
            "expected [x, y, z] Hz/mm",
        ),
        (
            '[template]\ndevice = "sphere"\nb0_gradient_hz_per_mm = [1, 2, 5000]\n[[stage]]\nname = "tracker"\n',
            "template.b0_gradient_hz_per_mm[2]",
            "must be in",
        ),
        (
            '[template]\ndevice = "sphere"\nn_theta = 4.5\n[[stage]]\nname = "tracker"\n',
            "template.n_theta",
            "expected an integer",
        ),
        (
            '[template]\ndevice = "sphere"\nsupersample = 0\n[[stage]]\nname = "tracker"\n',
            "template.supersample",
            "must be in [1, 16]",
        ),
        ('[template]\ndevice = "sphere"\ngrid = 1\n[[stage]]\nname = "tracker"\n', "template.grid", "unknown key"),
        (
            '[template]\ndevice = "sphere"\nparams = { radius_mm = -1 }\n[[stage]]\nname = "tracker"\n',
            "template",
            "device 'sphere'",
        ),
        ("[[stage]\n", "<toml>", ""),
        ("", "stage", "no [[stage]]"),
    ],
)
def test_load_chain_errors_name_file_stage_and_key(tmp_path, body, where, reason):
    path = _write(tmp_path, body)
    with pytest.raises(ChainConfigError) as info:
        load_chain(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and where in msg and reason in msg


def _reordered(data, name, before=None, drop=False):
    """The chain's stages with ``name`` dropped, or moved before stage ``before``."""
    stages = [t for t in data["stage"] if t["name"] != name]
    if not drop:
        moved = next(t for t in data["stage"] if t["name"] == name)
        stages.insert(next(i for i, t in enumerate(stages) if t["name"] == before), moved)
    return {**data, "stage": stages}


@pytest.mark.parametrize(
    "change, where, reason",
    [
        (
            {"name": "echo_product", "before": "phase_correlation"},
            "stage[5] 'echo_product'",
            "consumes 'pc_images', which no earlier stage produces; 'phase_correlation' produces it later in the "
            "chain: put it before",
        ),
        (
            {"name": "candidate_detection", "drop": True},
            "stage[7] 'peak_refinement'",
            "consumes 'candidates', which no earlier stage produces; add a stage that produces it "
            "(candidate_detection)",
        ),
        (
            {"name": "density_compensation", "drop": True},
            "stage[3] 'anatomical_image'",
            "consumes 'pattern', which no earlier stage produces; add a stage that produces it (density_compensation)",
        ),
        (
            {"name": "readout_reversal", "drop": True},
            "stage[0] 'readout_oversampling'",
            "consumes 'kspace'",
        ),
    ],
)
def test_a_chain_whose_stage_consumes_what_no_earlier_stage_produces_is_refused(change, where, reason):
    data = _reordered(_chain_dict(), **change)
    with pytest.raises(ChainConfigError) as info:
        parse_chain(data, "configs/x.toml")
    assert (info.value.source, info.value.where) == ("configs/x.toml", where), str(info.value)
    assert info.value.reason.startswith(reason), str(info.value)


def test_a_tracker_without_candidate_detection_is_refused_and_conditional_inputs_count():
    stages = [{"name": n} for n in ("readout_reversal", "density_compensation", "phase_correlation", "echo_product")]
    with pytest.raises(ChainConfigError, match=r"x.toml: stage\[4\] 'tracker': consumes 'candidates'"):
        parse_chain({"stage": [*stages, {"name": "tracker"}]}, "x.toml")
    # peak_refinement's cancellation also needs the k-space, the template samples and the product's echoes.
    from smarttrack.pipelines.registry import consumed_keys, get_stage

    refine = get_stage("peak_refinement")
    assert consumed_keys(refine, refine.Params()) == ("pc_product", "candidates")
    assert set(consumed_keys(refine, refine.Params(method="cancellation"))) == {
        "pc_product",
        "candidates",
        "kspace",
        "pattern",
        "pc_template",
        "pc_product_echoes",
    }
    # A chain built without parse_chain is checked by the Pipeline.
    chain = parse_chain(_chain_dict(), "x.toml")
    broken = dataclasses.replace(chain, stages=chain.stages[1:])
    with pytest.raises(ChainConfigError, match="stage\\[0\\] 'readout_oversampling': consumes 'kspace'"):
        Pipeline(broken)


def test_every_shipped_chain_validates_its_data_flow():
    from smarttrack.pipelines.chain import check_data_flow, shipped_chains

    for name in shipped_chains():
        check_data_flow(load_chain(name))
        data = read_chain_data(CONFIGS / f"{name}.toml")
        for stage in data["stage"]:
            if stage["name"] == "peak_refinement":
                stage["method"] = "cancellation"
        if all(stage["name"] != "plane_follow" for stage in data["stage"]):  # needle-insertion has one
            data["stage"].append({"name": "plane_follow", "device": 0})
        check_data_flow(parse_chain(data, name))


def test_configure_rejects_chains_in_the_wrong_order():
    """What the declarations cannot say (the working readout) is checked when configuring."""
    data = _reordered(_chain_dict(), "density_compensation", before="readout_oversampling")
    header = small_header()
    pipe = Pipeline(parse_chain(data, "x.toml"), templates=_provider(header, BlobTemplate(header)))
    with pytest.raises(ConfigureError, match="different readout length"):
        pipe.configure(small_header())


def test_configure_rejects_a_template_of_another_header():
    header = small_header()
    other = small_header(n_profiles=128)
    pipe = Pipeline(parse_chain(_chain_dict(), "x.toml"), templates=_provider(other, BlobTemplate(other)))
    with pytest.raises(ConfigureError, match="template of plane 0 does not match the header: .*n_profiles"):
        pipe.configure(header)
    with pytest.raises(RuntimeError, match="before configure"):
        pipe.process(next(synthetic_frames(header, BlobTemplate(header), lambda t: [(0.0, 0.0)], 1))[0])


def _run(header, template, positions_px, n_frames, n_devices, drop=None):
    pipe = Pipeline(parse_chain(_chain_dict(n_devices), "x.toml"), templates=_provider(header, template))
    pipe.configure(header)

    def frames():
        for frame, truth_px in synthetic_frames(header, template, positions_px, n_frames):
            if drop is not None and frame.frame == drop:
                frame.kspace[:, :, :3] = 0
                frame.received[:, :3] = False
            yield frame, truth_px

    return track_frames(pipe, frames(), header)


def test_poses_come_before_the_work_after_them_and_the_images_are_the_same():
    """process_pose leaves the images (the stages' after_pose) for after_pose; together they are process."""
    header = small_header()
    template = BlobTemplate(header)
    positions = np.array([[-10.3, 5.6], [12.2, -8.7]])
    pipes = [Pipeline(parse_chain(_chain_dict(), "x.toml"), templates=_provider(header, template)) for _ in "ab"]
    for pipe in pipes:
        pipe.configure(header)
    whole, split = pipes
    for frame, _ in synthetic_frames(header, template, lambda t: positions, 10):
        ref = whole.process(dataclasses.replace(frame, outputs={}))
        pose = split.process_pose(frame)
        assert pose.images == () and pose.after_pose_ms == 0.0
        assert "anatomical" not in frame.outputs  # not made yet
        assert [p.position_mm for p in pose.poses] == [p.position_mm for p in ref.poses]
        full = split.after_pose()
        assert split.after_pose() is None  # once
        assert full.poses == pose.poses and full.processing_ms == pose.processing_ms
        assert len(full.images) == len(ref.images) >= (1 if frame.frame >= header.acceleration - 1 else 0)
        for a, b in zip(full.images, ref.images, strict=True):
            np.testing.assert_array_equal(a.data, b.data)
        assert {k for k in full.stage_ms if k.endswith(".after_pose")} == {
            "anatomical_image.after_pose",
            "phase_correlation.after_pose",
        }
    assert split.counters["after_pose_unclaimed"] == 0
    # A frame left pending is completed by the next one's process_pose (its images made, in frame order).
    frames = list(synthetic_frames(header, template, lambda t: positions, 2))
    split.configure(header)
    split.process_pose(frames[0][0])
    split.process_pose(frames[1][0])
    assert split.counters["after_pose_unclaimed"] == 1
    assert split.after_pose().frame == 1


def test_pipeline_tracks_stationary_synthetic_devices_sub_pixel():
    header = small_header()
    template = BlobTemplate(header)
    positions = np.array([[-10.3, 5.6], [12.2, -8.7]])
    ev, results = _run(header, template, lambda t: positions, 16, 2)
    assert ev.n_frames == 16  # init_frames = 1: poses from the first frame on
    assert ev.mean_mm < 0.15 and ev.identity_swaps == 0  # mm: well inside the 1.2 mm pixel
    last = results[-1]
    assert [p.state for p in last.poses] == [DeviceState.TRACKING] * 2
    assert {img.kind for img in last.images} == {"anatomical"}
    assert last.images[0].data.shape == (64, 64) and last.images[0].data.dtype == np.float32
    from smarttrack.pipelines.registry import get_stage

    names = [n for n, _ in parse_chain(_chain_dict(), "x").stages]
    after = {f"{n}.after_pose" for n in names if get_stage(n).works_after_pose()}
    assert after == {"anatomical_image.after_pose", "phase_correlation.after_pose"}
    assert set(last.stage_ms) == set(names) | after
    assert last.after_pose_ms > 0


def test_pipeline_follows_linear_motion_and_reports_missing_lines():
    header = small_header()
    template = BlobTemplate(header)
    speed_px_s = 30.0 / header.pixel_mm[0]  # 30 mm/s

    def positions(t):
        # Parallel paths that stay in the 64-pixel FOV for the 2 s.
        return np.array([[-25.0 + speed_px_s * t, 6.0], [-5.0 + 0.5 * speed_px_s * t, -12.0]])

    ev, results = _run(header, template, positions, 20, 2, drop=12)
    assert ev.mean_mm < 0.3 and ev.identity_swaps == 0 and ev.frames_lost == 0
    missing = [e for r in results for e in r.events if e.code == "missing_lines"]
    assert len(missing) == 1 and missing[0].context["frame"] == 12
    assert not [e for r in results for e in r.events if e.code == "stage_failed"]


def _template_chain(generate=True, stages=None):
    data = read_chain_data(CONFIGS / "spheres.toml")
    data["template"].update(generate_if_missing=generate, spacing_mm=0.3, box_mm=12.0)  # a quick simulation
    if stages is not None:
        data["stage"] = [{"name": n} for n in stages]
    return parse_chain(data, "spheres.toml")


def test_configure_builds_caches_and_checks_templates_under_the_cache_dir(tmp_path, monkeypatch):
    header = small_header()
    monkeypatch.chdir(tmp_path)
    cache = tmp_path / "cache"
    # The template section alone: the chain's stages need not be able to run for the templates to be made.
    chain = _template_chain(stages=["readout_reversal"])
    with pytest.raises(ConfigureError, match="smart-client templates"):
        Pipeline(_template_chain(generate=False, stages=["readout_reversal"]), cache_dir=cache).configure(header)
    pipe = Pipeline(chain, cache_dir=cache)
    pipe.configure(header)  # simulated once and cached
    provider = pipe.ctx.templates
    assert isinstance(provider, TemplateProvider) and provider.n_planes == 1 and pipe.ctx.cache_dir == cache
    assert provider.spokes(0, np.array([0.5]), np.full((4, 1), 64.0)).shape == (4, 1, 128)
    (cached,) = (cache / "templates").glob("*.npz")
    assert [p for p in tmp_path.rglob("*.npz")] == [cached]  # nothing in the working directory
    again = Pipeline(_template_chain(generate=False, stages=["readout_reversal"]), cache_dir=cache)
    again.configure(header)  # served from the cache
    np.testing.assert_array_equal(again.ctx.templates.tables[0].samples, provider.tables[0].samples)
    # A cached file under another header's name that was built for this one: named, not used.
    other = small_header(te_ms=(1.8, 3.2, 4.6, 6.1))
    cached.rename(
        template_path(cache / "templates", "sphere", make_device("sphere").params, other, 0, chain.template.settings)
    )
    with pytest.raises(ConfigureError, match="te_ms"):
        Pipeline(_template_chain(generate=False, stages=["readout_reversal"]), cache_dir=cache).configure(other)


def test_templates_command_fills_the_cache_the_chain_reads(tmp_path):
    from smarttrack.client.main import main

    chain = tmp_path / "spheres.toml"
    text = (CONFIGS / "spheres.toml").read_text().replace("base/", f"{CONFIGS.as_posix()}/base/")
    chain.write_text(
        text.replace("generate_if_missing = true", "generate_if_missing = false\nspacing_mm = 0.3\nbox_mm = 12.0")
    )
    assert main(["templates", "--small", "--config", str(chain), "--cache-dir", str(tmp_path / "c"), "--quiet"]) == 0
    pipe = Pipeline(
        parse_chain({**read_chain_data(chain), "stage": [{"name": "readout_reversal"}]}, str(chain)),
        cache_dir=tmp_path / "c",
    )
    pipe.configure(small_header())  # no build allowed: the command made exactly these tables
    assert pipe.ctx.templates.tables[0].settings["spacing_mm"] == 0.3


def test_the_default_cache_dir_is_the_xdg_one(tmp_path, monkeypatch):
    monkeypatch.setenv("SMARTTRACK_CACHE_DIR", str(tmp_path / "xdg"))
    pipe = Pipeline(_template_chain(stages=["readout_reversal"]))
    assert pipe.cache_dir == tmp_path / "xdg"
    pipe.configure(small_header())
    assert len(list((tmp_path / "xdg" / "templates").glob("*.npz"))) == 1


def test_motion_compensation_keeps_fast_devices_on_their_mid_frame_position():
    header = small_header()
    template = BlobTemplate(header)
    speed_px_s = 60.0 / header.pixel_mm[0]  # 60 mm/s: 4 mm of motion within one 68 ms frame

    def positions(t):
        return np.array([[-20.0 + speed_px_s * t, 8.0], [-10.0 + speed_px_s * t, -10.0]])

    errors = {}
    for on in (False, True):
        data = _chain_dict(2)
        for stage in data["stage"]:
            if stage["name"] == "phase_correlation":
                stage["motion_compensation"] = on
        pipe = Pipeline(parse_chain(data, "x.toml"), templates=_provider(header, template))
        pipe.configure(header)
        err = []
        # 13 frames: in the 14th the second device is past the FOV edge (42.6 mm > 38.4 mm), lost by the
        # tracker's FOV check.
        for frame, truth_px in synthetic_frames(header, template, positions, 13):
            res = pipe.process(frame)
            if frame.frame >= 4 and res.poses:  # once the velocity is known
                est = np.array([p.plane_mm for p in res.poses])
                d = np.linalg.norm(est[:, None] - truth_px[None] * np.array(header.pixel_mm), axis=-1)
                err.append(d.min(axis=1))
        errors[on] = float(np.mean(err))
    # Measured: 1.07 mm without, 0.30 mm with the compensation.
    assert errors[True] < 0.4
    assert errors[True] < 0.5 * errors[False]


def test_configure_without_a_template_section_names_it():
    pipe = Pipeline(parse_chain(_chain_dict(), "x.toml"))  # no [template], none given
    with pytest.raises(ConfigureError, match=r"no template configured \(the chain's \[template\] section\)"):
        pipe.configure(small_header())


def _anatomical_images(header, template, share, anatomical_eps=None):
    data = _chain_dict()
    for stage in data["stage"]:
        if stage["name"] == "anatomical_image":
            stage["share_pc_transform"] = share
            stage["emit_partial"] = True
            if anatomical_eps is not None:
                stage["eps"] = anatomical_eps
    pipe = Pipeline(parse_chain(data, "x.toml"), templates=_provider(header, template))
    pipe.configure(header)
    frames = synthetic_frames(header, template, lambda t: np.array([[-10.3, 5.6], [12.2, -8.7]]), 12)
    stage = next(s for s in pipe.stages if s.name == "anatomical_image")
    return [pipe.process(f).outputs["anatomical"] for f, _ in frames], stage.riding


def test_anatomical_image_in_the_pc_batch_equals_its_own_transforms():
    header = small_header()
    template = BlobTemplate(header)
    own, shared_own = _anatomical_images(header, template, share=False)
    ridden, shared = _anatomical_images(header, template, share=True)
    assert shared and not shared_own
    for a, b in zip(own, ridden, strict=True):
        assert a.max() > 0
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * float(a.max()))
    # Other finufft options than the PC's: the stage keeps its own plans.
    _, shared_eps = _anatomical_images(header, template, share=True, anatomical_eps=1e-4)
    assert not shared_eps


FULL_CHAINS = Path(__file__).resolve().parent / "data" / "chains-full"


@pytest.mark.parametrize("path", sorted(FULL_CHAINS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_chain_with_a_base_equals_its_full_form(path):
    """Each shipped chain, its stages from configs/base, parses to the Chain of the full file it replaced."""
    shipped = load_chain(CONFIGS / path.name)
    assert dataclasses.replace(shipped, source=str(path)) == load_chain(path)
    assert "base" not in read_chain_data(CONFIGS / path.name)


def test_base_overrides_stages_and_template_key_by_key(tmp_path):
    (tmp_path / "b").mkdir()
    before = "".join(
        f'[[stage]]\nname = "{n}"\n' for n in ("readout_reversal", "density_compensation", "phase_correlation")
    )
    (tmp_path / "b" / "root.toml").write_text(
        f'n_devices = 3\n[template]\ndevice = "sphere"\nspacing_mm = 0.3\n{before}[[stage]]\nname = "echo_product"\n'
        '[[stage]]\nname = "candidate_detection"\nn_max = 9\n[[stage]]\nname = "tracker"\nmax_coast_frames = 4\n'
    )
    (tmp_path / "b" / "mid.toml").write_text('base = "root.toml"\nname = "mid"\n[stage.tracker]\nmeas_std_mm = 0.5\n')
    (tmp_path / "top.toml").write_text(
        'base = "b/mid.toml"\n[template]\nbox_mm = 12.0\n[stage.candidate_detection]\nthreshold_std = 2.0\n'
    )
    chain = load_chain(tmp_path / "top.toml")
    assert (chain.name, chain.n_devices) == ("mid", 3)
    assert chain.template.settings.grid.spacing_mm == 0.3 and chain.template.settings.grid.box_mm == (12.0, 12.0)
    params = dict(chain.stages)
    assert (params["candidate_detection"].n_max, params["candidate_detection"].threshold_std) == (9, 2.0)
    assert (params["tracker"].max_coast_frames, params["tracker"].meas_std_mm) == (4, 0.5)
    (tmp_path / "own.toml").write_text('base = "b/mid.toml"\n[[stage]]\nname = "readout_reversal"\n')
    assert [n for n, _ in load_chain(tmp_path / "own.toml").stages] == ["readout_reversal"]  # [[stage]] replaces


@pytest.mark.parametrize(
    "files, where, reason",
    [
        ({"a.toml": 'base = "b.toml"\n', "b.toml": 'base = "a.toml"\n'}, "base", "a.toml -> "),
        ({"a.toml": 'base = "a.toml"\n'}, "base", "cycle"),
        ({"a.toml": 'base = "none.toml"\n'}, "<file>", "cannot read"),
        ({"a.toml": "base = 3\n"}, "base", "expected a path"),
        (
            {
                "a.toml": 'base = "b.toml"\n[stage.tracker]\nn_max = 1\n',
                "b.toml": '[[stage]]\nname = "peak_refinement"\n',
            },
            "stage.tracker",
            "has no stage 'tracker'",
        ),
        (
            {"a.toml": 'base = "b.toml"\n[stage.tracker]\nname = "x"\n', "b.toml": '[[stage]]\nname = "tracker"\n'},
            "stage.tracker.name",
            "cannot rename",
        ),
        ({"a.toml": "[stage.tracker]\nn_max = 1\n"}, "stage", "need a base file"),
        (
            {
                "a.toml": 'base = "b.toml"\n[stage.tracker]\nmodel = "psychic"\n',
                "b.toml": '[[stage]]\nname = "tracker"\n',
            },
            "stage[0] 'tracker'.model",
            "white_noise_acceleration",
        ),
    ],
)
def test_bad_base_names_the_files_and_key(tmp_path, files, where, reason):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(ChainConfigError) as info:
        load_chain(tmp_path / "a.toml")
    assert info.value.where == where and reason in info.value.reason, str(info.value)
    if "cycle" in reason or "->" in reason:
        assert str(tmp_path / "a.toml") in info.value.reason


def test_stage_defaults_are_the_values_the_shipped_chains_measured():
    """A key the base chain leaves out gets the stage's default, so each default is the shipped, measured value
    (but for the keys configs/spheres.toml sets itself, `[stage.<name>]`: the spheres' own measured values)."""
    full = read_chain_data(FULL_CHAINS / "spheres.toml")
    own = tomllib.loads((CONFIGS / "spheres.toml").read_text()).get("stage", {})
    assert set(own.get("tracker", {})) == {"meas_std_mm", "accel_low_std_mm_s2", "accel_mid_std_mm_s2", "nis_model"}
    stages = {t["name"]: t for t in full["stage"]}
    parsed = dict(parse_chain({"stage": [{"name": n} for n in stages]}, "defaults.toml").stages)
    for name, table in stages.items():
        for key, value in table.items():
            if key in own.get(name, {}):
                continue
            if key != "name" and not (name == "echo_product" and key == "echoes"):  # () means every echo
                got = getattr(parsed[name], key)
                assert (list(got) if isinstance(got, tuple) else got) == value, (name, key)


def test_a_shipped_chain_is_found_by_name_from_any_directory(tmp_path, monkeypatch):
    from smarttrack.pipelines.chain import chain_path, shipped_chains

    monkeypatch.chdir(tmp_path)
    assert set(shipped_chains()) == {p.stem for p in CONFIGS.glob("*.toml")}
    assert load_chain("spheres") == load_chain(CONFIGS / "spheres.toml")
    assert chain_path("spheres.toml") == Path("spheres.toml")  # a file name is a path, as before
    with pytest.raises(ChainConfigError, match="no shipped chain of that name.*needle-45"):
        load_chain("spheres-fast")
    (tmp_path / "mine").write_text('[[stage]]\nname = "tracker"\n')
    assert chain_path("mine") == Path("mine")  # a file in the working directory wins over a shipped name


def _table_order():
    """The shipped chain's stages in its order, then every other registered stage."""
    from smarttrack.pipelines.registry import stage_names

    names = [n for n, _ in load_chain("spheres").stages]
    return names + [n for n in stage_names() if n not in names]


def test_readme_data_flow_table_matches_the_declarations():
    from smarttrack.pipelines.registry import data_flow_table

    readme = (Path(__file__).resolve().parents[1] / "pipelines" / "README.md").read_text()
    start = readme.index("<!-- data-flow table: generated from the stages' declarations -->\n")
    end = readme.index("<!-- end of the data-flow table -->")
    table = readme[start:end].split("\n", 1)[1]
    expected = data_flow_table(_table_order())
    assert table == expected, f"pipelines/README.md, 'Data flow between stages', should read:\n{expected}"


class _Recorder(dict):
    """A dict that notes which keys the current stage reads and writes (the stages use these methods)."""

    def __init__(self, log, data=()):
        super().__init__(data)
        self.log = log

    def _note(self, op, key):
        if self.log["stage"] is not None:
            self.log[op].setdefault(self.log["stage"], set()).add(key)

    def __getitem__(self, key):
        self._note("read", key)
        return super().__getitem__(key)

    def get(self, key, default=None):
        self._note("read", key)
        return super().get(key, default)

    def __contains__(self, key):
        self._note("read", key)
        return super().__contains__(key)

    def __setitem__(self, key, value):
        self._note("write", key)
        super().__setitem__(key, value)

    def setdefault(self, key, default=None):
        self._note("write", key)
        return super().setdefault(key, default)


def test_stages_read_and_write_only_what_they_declare_and_the_motion_hint_crosses_frames():
    """Every stage of a chain that uses them all (cancellation, plane_follow) touches only its declared keys;
    the tracker's motion hint reaches the next frame's phase_correlation through frame.previous only."""
    from smarttrack.pipelines.registry import consumed_keys, get_stage

    header = small_header()
    template = BlobTemplate(header)
    data = _chain_dict(2)
    for stage in data["stage"]:
        if stage["name"] == "peak_refinement":
            stage["method"] = "cancellation"
    data["stage"].append({"name": "plane_follow", "device": 0})
    chain = parse_chain(data, "x.toml")
    pipe = Pipeline(chain, templates=_provider(header, template))
    pipe.configure(header)
    log = {"stage": None, "read": {}, "write": {}, "previous": {}}
    for stage in pipe.stages:

        def watched(frame, ctx, run=stage.process, name=stage.name):
            log["stage"] = name
            frame.previous = _Recorder({"stage": name, "read": log["previous"], "write": {}}, frame.previous)
            try:
                run(frame, ctx)
            finally:
                log["stage"] = None

        stage.process = watched
        if stage.works_after_pose():

            def watched_after(frame, ctx, run=stage.after_pose, name=stage.name):
                log["stage"] = f"{name}.after_pose"
                try:
                    run(frame, ctx)
                finally:
                    log["stage"] = None

            stage.after_pose = watched_after
    speed_px_s = 30.0 / header.pixel_mm[0]
    hints, compensated = [], []
    frames = synthetic_frames(header, template, lambda t: np.array([[-15 + speed_px_s * t, 6.0], [5.0, -12.0]]), 8)
    for frame, _ in frames:
        assert pipe.carried == ({} if not hints else {"motion_hint_mm_s": hints[-1]})
        frame.outputs = _Recorder(log)
        res = pipe.process(frame)
        assert not [e for e in res.events if e.code == "stage_failed"], res.events
        hints.append(res.outputs["motion_hint_mm_s"])
        compensated.append(res.outputs.get("motion_compensation_mm_s"))
    # The hint the tracker left on frame i is what phase_correlation undid on frame i + 1.
    assert compensated[0] is None and all(h is not None for h in hints[1:])
    assert all(c is h for c, h in zip(compensated[1:], hints[:-1], strict=True) if h is not None)
    params = dict(chain.stages)
    # The anatomical image rides in phase_correlation's batched transform: its outputs appear in that stage's
    # work after the poses.
    anatomical = next(s for s in pipe.stages if s.name == "anatomical_image")
    assert anatomical.riding
    rider = {"phase_correlation.after_pose": set(anatomical.produces_after_pose)}
    for name in params:
        cls = get_stage(name)
        allowed = set(consumed_keys(cls, params[name])) | set(cls.consumes_optional) | set(cls.produces)
        assert log["read"].get(name, set()) <= allowed, (name, log["read"][name] - allowed)
        assert set(consumed_keys(cls, params[name])) <= log["read"].get(name, set()), name  # none declared idly
        written = log["write"].get(name, set())
        assert written <= set(cls.produces), (name, written)
        after = log["write"].get(f"{name}.after_pose", set())
        assert after <= set(cls.produces_after_pose) | rider.get(f"{name}.after_pose", set()), (name, after)
        assert log["previous"].get(name, set()) <= set(cls.consumes_previous), name
    assert log["write"].get("phase_correlation.after_pose") == {"anatomical", "images"}
    assert log["previous"] == {"phase_correlation": {"motion_hint_mm_s"}}
    # A frame that fails before the tracker keeps the hint; a new header drops it.
    frame, _ = next(synthetic_frames(header, template, lambda t: np.array([[0.0, 0.0], [5.0, 5.0]]), 1))
    broken = dataclasses.replace(frame, kspace=frame.kspace[..., :-2], outputs={})
    assert any(e.code == "stage_failed" for e in pipe.process(broken).events)
    assert pipe.carried["motion_hint_mm_s"] is hints[-1]
    pipe.configure(header)
    assert pipe.carried == {}
