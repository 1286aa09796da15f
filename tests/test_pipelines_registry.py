from dataclasses import dataclass

import pytest

from smarttrack.pipelines import chain  # noqa: F401 - registers the stages
from smarttrack.pipelines.registry import (
    ParamError,
    Stage,
    event,
    get_stage,
    param,
    parse_params,
    register_stage,
    stage_names,
)
from smarttrack.protocol.messages import Level


def test_every_stage_declares_typed_params_with_help():
    names = stage_names()
    assert {
        "readout_reversal",
        "readout_oversampling",
        "density_compensation",
        "anatomical_image",
        "phase_correlation",
        "echo_product",
        "candidate_detection",
        "peak_refinement",
        "tracker",
    } <= set(names)
    import dataclasses

    for name in names:
        for f in dataclasses.fields(get_stage(name).Params):
            assert f.metadata.get("help"), f"{name}.{f.name} has no help"


def test_parse_params_coerces_and_rejects():
    cls = get_stage("echo_product")
    assert parse_params(cls, {"echoes": [1, 2]}).echoes == (1, 2)
    with pytest.raises(ParamError, match="expected an integer"):
        parse_params(cls, {"echoes": [1.5]})
    with pytest.raises(ParamError, match="expected true or false"):
        parse_params(cls, {"publish": 1})
    tracker = get_stage("tracker")
    assert parse_params(tracker, {"accel_std_mm_s2": 300}).accel_std_mm_s2 == 300.0  # int accepted as float
    with pytest.raises(ParamError) as info:
        parse_params(tracker, {"gate_sigma": -1.0})
    assert info.value.key == "gate_sigma"


def test_register_stage_wants_snake_case_names_and_frozen_params():
    with pytest.raises(ValueError, match="snake_case"):
        register_stage("PhaseMagic")
    with pytest.raises(TypeError, match="frozen dataclass"):

        @register_stage("unfrozen_thing")
        class Unfrozen(Stage):
            @dataclass
            class Params:
                x: int = param(1, "x")

    with pytest.raises(KeyError, match="known stages"):
        get_stage("no_such_stage")


def test_event_context_may_use_any_key():
    # level, code, message and time_ns are positional: a context key of the same name is context, not a clash
    e = event(Level.WARNING, "track_lost", "lost", 7, time_ns=5, code="x", frame=3)
    assert (e.level, e.code, e.message, e.time_ns) == (Level.WARNING, "track_lost", "lost", 7)
    assert e.context == {"time_ns": 5, "code": "x", "frame": 3}
    with pytest.raises(ValueError, match="unknown event level"):
        event("loud", "c", "m")
