"""Stage interface and registry: stages register under a short snake_case name with typed parameters.

A stage is a small class (like a Gadgetron gadget): ``Params`` is a frozen dataclass whose fields carry a
default and a one-line help (``param(default, "help")``); ``configure(ctx)`` runs once per SequenceHeader
and precomputes everything (plans, weights, template subsets); ``process(frame, ctx)`` runs per frame and
puts its results in ``frame.outputs``.

Each stage declares its data flow as class attributes, the ``frame.outputs`` keys it reads and writes:
``consumes`` (an earlier stage must produce them), ``consumes_when`` (consumed only with a parameter value),
``consumes_optional`` (read when present), ``consumes_previous`` (read from the previous frame's outputs,
which the Pipeline carries over: state that crosses frames) and ``produces``. The chain checks them once,
when it is loaded (:func:`~smarttrack.pipelines.chain.check_data_flow`).

A stage may also do part of its work as each readout line arrives (Gadgetron's per-acquisition gadgets):
``on_line(state, ctx)`` sees every accepted line of a frame before the frame completes, and leaves what the
next stage's ``on_line`` needs in the :class:`~smarttrack.pipelines.incremental.LineState` (which also
carries ``previous``, as ``frame.previous``). Stages without it are unchanged.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from smarttrack.protocol.messages import Event, Level, SequenceHeader

from .frame import Frame

if TYPE_CHECKING:
    from .incremental import LineState
    from .patterns import PatternCache

__all__ = [
    "ChainContext",
    "ParamError",
    "Stage",
    "TemplateProvider",
    "consumed_keys",
    "data_flow_table",
    "get_stage",
    "param",
    "parse_params",
    "register_stage",
    "stage_names",
]

_STAGES: dict[str, type[Stage]] = {}


class ParamError(ValueError):
    """A stage parameter with a bad value; ``key`` names it."""

    def __init__(self, key: str, reason: str):
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}")


def param(default: Any, help: str) -> Any:  # noqa: A002 - the field's help text, as Gadgetron names it
    """A ``Params`` field with its default and one-line help."""
    return field(default=default, metadata={"help": help})


@runtime_checkable
class TemplateProvider(Protocol):
    """Template samples at any radial spoke (``smarttrack.forward.provider`` builds the real one).

    ``spokes(plane, angles_rad (P,), centers (n_echoes, P))`` returns ``(n_echoes, P, n_samples)`` complex64
    raw (oversampled) forward-order samples at ``k[s] = (s - centers[e, p]) / n_samples * (cos, sin)``, at
    that echo's sample times, for the device at the FOV centre.
    """

    header: SequenceHeader
    n_planes: int

    def spokes(self, plane: int, angles_rad: np.ndarray, centers: np.ndarray) -> np.ndarray: ...


@dataclass
class ChainContext:
    """What stages share while configuring and running for one SequenceHeader.

    ``n_samples`` / ``oversampling`` / ``forward_order`` describe the working k-space at the current point
    of the chain (a stage that changes it updates them in ``configure``); ``decimation`` is how many raw
    samples make one working sample (a raw centre ``c`` is ``c / decimation`` on the working readout);
    ``sample_transforms`` are the same per-readout operations, applied to templates so they stay in the
    data's sample space. ``patterns`` (set by ``density_compensation``) holds what is computed once per
    sampling pattern (points, density weights, template samples); ``templates`` serves template samples
    at any spoke; ``cache_dir`` is the pipeline's on-disk cache root (None: no disk cache).
    """

    header: SequenceHeader
    n_devices: int
    templates: TemplateProvider | None = None
    cache_dir: Path | None = None
    # Where stateful stages keep a checkpoint of their state per measurement (the server's
    # cache_subdir(cache_dir, "tracker_state")); None (offline replay, tests): no checkpoints.
    state_dir: Path | None = None
    n_samples: int = 0
    oversampling: int = 1
    decimation: int = 1
    forward_order: bool = False
    sample_transforms: list[Callable[[np.ndarray], np.ndarray]] = field(default_factory=list)
    patterns: PatternCache | None = None
    # A stage (anatomical_image) whose adjoint NUFFT may ride in phase_correlation's batched execute.
    adjoint_rider: Any = None
    # Every stage so far that changes the working k-space does the same to each line in on_line, so a line's
    # LineState.data is its frame's working readout (the Pipeline clears it after a stage that does not).
    line_readouts: bool = True
    configured: list[str] = field(default_factory=list)  # names of the stages configured so far, in order

    def __post_init__(self) -> None:
        if not self.n_samples:
            self.n_samples = self.header.n_samples
            self.oversampling = self.header.oversampling

    @property
    def shape(self) -> tuple[int, int]:
        """Recon image shape (ny, nx) = (phase, read)."""
        return (self.header.matrix[1], self.header.matrix[0])

    def segment_profiles(self, segment: int) -> np.ndarray:
        """(P,) int64 profiles of undersampled frame ``segment`` in the header table's own numbering
        (``segment * P ...``): what the project's simulator sends, and what the benchmarks and the
        configure-time warm-up use. Frames themselves may number their profiles any way."""
        p = self.header.profiles_per_frame
        return np.arange(segment * p, (segment + 1) * p, dtype=np.int64)

    def trajectory(self, profiles: np.ndarray, echo: int = 0) -> np.ndarray:
        """(len(profiles), n_samples, 2) float64 working-readout k of the header table's spokes of one echo."""
        from .patterns import spoke_points

        angles = np.asarray(self.header.angles_rad, dtype=np.float64)[np.asarray(profiles)]
        centers = np.full(angles.size, self.header.echo_center(echo) / self.decimation)
        return spoke_points(angles, centers, self.n_samples)

    def transform_samples(self, readouts: np.ndarray) -> np.ndarray:
        """Apply the chain's per-readout transforms so far to forward-order ``(..., n_samples_raw)`` data."""
        for fn in self.sample_transforms:
            readouts = fn(readouts)
        return readouts


def event(level: str, code: str, message: str, time_ns: int = 0, /, **context: str | int | float | bool) -> Event:
    """A protocol Event; ``time_ns`` is filled in by the pipeline when left 0.

    The first four are positional, so that any context key (``time_ns`` or ``code`` too) goes to the context.
    """
    if level not in Level.ALL:
        raise ValueError(f"unknown event level {level!r}")
    return Event(level=level, code=code, message=message, time_ns=time_ns, context=dict(context))


class Stage:
    """Base of all stages. Subclasses set ``Params``, declare their data flow and are registered with
    :func:`register_stage`.

    The declarations name ``frame.outputs`` keys: ``consumes`` must be produced by an earlier stage of the
    chain; ``consumes_when`` are ``(parameter, value, keys)``: ``keys`` are consumed too when the parameter
    has that value; ``consumes_optional`` are read when an earlier stage put them there (nothing is refused
    for them); ``consumes_previous`` are read from ``frame.previous``, the latest values of those keys that
    earlier frames produced (the Pipeline carries them; empty on the first frame after configure);
    ``produces`` are the keys ``process`` may set; ``produces_after_pose`` the keys :meth:`after_pose` may set
    (no stage's ``process`` can consume them: they come once the frame's poses are out).
    """

    name: ClassVar[str] = ""
    consumes: ClassVar[tuple[str, ...]] = ()
    consumes_when: ClassVar[tuple[tuple[str, Any, tuple[str, ...]], ...]] = ()
    consumes_optional: ClassVar[tuple[str, ...]] = ()
    consumes_previous: ClassVar[tuple[str, ...]] = ()
    produces: ClassVar[tuple[str, ...]] = ()
    produces_after_pose: ClassVar[tuple[str, ...]] = ()

    @dataclass(frozen=True)
    class Params:
        pass

    def __init__(self, params: Any):
        self.params = params

    def configure(self, ctx: ChainContext) -> None:
        """Precompute for one header (plans, weights, buffers). Raise ValueError for a header it can't serve."""

    def process(self, frame: Frame, ctx: ChainContext) -> None:
        """Work on one frame, reading and writing ``frame.outputs``."""
        raise NotImplementedError

    def on_line(self, state: LineState, ctx: ChainContext) -> None:
        """Work on one readout line as it arrives, before its frame is complete (optional).

        Reads and updates ``state`` (the working readout, the predicted pattern, ...); set ``state.skip`` to
        send the line's frame to the whole-frame path. The frame's ``process`` still runs at its end, and
        gives the same result whichever lines ``on_line`` saw."""

    def after_pose(self, frame: Frame, ctx: ChainContext) -> None:
        """Work on the frame that no pose needs (an image), once every stage's ``process`` ran and the frame's
        poses are handed on (optional; :meth:`~smarttrack.pipelines.chain.Pipeline.after_pose`). Runs in chain
        order, before the next frame's ``process``; sets only ``produces_after_pose`` keys."""

    @classmethod
    def handles_lines(cls) -> bool:
        """Whether the stage implements :meth:`on_line`."""
        return cls.on_line is not Stage.on_line

    @classmethod
    def works_after_pose(cls) -> bool:
        """Whether the stage implements :meth:`after_pose`."""
        return cls.after_pose is not Stage.after_pose


def register_stage(name: str) -> Callable[[type[Stage]], type[Stage]]:
    """Class decorator: register a stage under ``name`` (snake_case noun)."""
    if not name or not name.replace("_", "").isalnum() or name.lower() != name:
        raise ValueError(f"stage names are snake_case, got {name!r}")

    def deco(cls: type[Stage]) -> type[Stage]:
        if name in _STAGES and _STAGES[name] is not cls:
            raise ValueError(f"stage {name!r} is already registered by {_STAGES[name].__qualname__}")
        params = cls.Params
        # dataclasses has no public reader of the frozen flag; typeshed leaves __dataclass_params__ out
        if not dataclasses.is_dataclass(params) or not params.__dataclass_params__.frozen:  # type: ignore[attr-defined]
            raise TypeError(f"{cls.__qualname__}.Params must be a frozen dataclass")
        fields = {f.name for f in dataclasses.fields(params)}
        for key, _, keys in cls.consumes_when:
            if key not in fields or not all(isinstance(k, str) for k in keys):
                raise TypeError(f"{cls.__qualname__}.consumes_when names {key!r}, not a parameter, or a key not a str")
        cls.name = name
        _STAGES[name] = cls
        return cls

    return deco


def consumed_keys(stage_cls: type[Stage], params: Any) -> tuple[str, ...]:
    """The ``frame.outputs`` keys a stage of ``stage_cls`` with ``params`` needs from earlier stages:
    ``consumes`` and the ``consumes_when`` keys whose parameter has its value."""
    keys = list(stage_cls.consumes)
    for key, value, extra in stage_cls.consumes_when:
        if getattr(params, key) == value:
            keys += [k for k in extra if k not in keys]
    return tuple(keys)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return f'"{value}"' if isinstance(value, str) else repr(value)


def _keys(keys: Iterable[str]) -> str:
    return ", ".join(f"`{k}`" for k in keys)


def data_flow_table(names: Iterable[str] | None = None) -> str:
    """The stages' declared data flow as a Markdown table (stage, consumes, produces), one row per stage in
    ``names`` (default: every registered stage, sorted); pipelines/README.md holds it for the shipped ones."""
    rows = ["| stage | consumes | produces |", "|---|---|---|"]
    for name in stage_names() if names is None else names:
        cls = get_stage(name)
        parts = [_keys(cls.consumes)] if cls.consumes else []
        parts += [f"with {key} = {_toml_value(value)}: {_keys(keys)}" for key, value, keys in cls.consumes_when]
        if cls.consumes_optional:
            parts.append(f"if present: {_keys(cls.consumes_optional)}")
        if cls.consumes_previous:
            parts.append(f"of the previous frame: {_keys(cls.consumes_previous)}")
        produced = [_keys(cls.produces)] if cls.produces else []
        if cls.produces_after_pose:
            produced.append(f"after the poses: {_keys(cls.produces_after_pose)}")
        rows.append(f"| `{name}` | {'; '.join(parts) or '-'} | {'; '.join(produced) or '-'} |")
    return "\n".join(rows) + "\n"


def get_stage(name: str) -> type[Stage]:
    """The stage class registered as ``name``; KeyError naming the known ones otherwise."""
    try:
        return _STAGES[name]
    except KeyError:
        raise KeyError(f"unknown stage {name!r}; known stages: {', '.join(sorted(_STAGES))}") from None


def stage_names() -> tuple[str, ...]:
    return tuple(sorted(_STAGES))


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """A TOML value checked against a field type: int, float, bool, str, tuple[int|float|str, ...]."""
    origin = typing.get_origin(hint)
    if origin is tuple:
        item = typing.get_args(hint)[0]
        if not isinstance(value, list | tuple):
            raise ParamError(key, f"expected an array, got {type(value).__name__} {value!r}")
        return tuple(_coerce(f"{key}[{i}]", v, item) for i, v in enumerate(value))
    if hint is bool:
        if not isinstance(value, bool):
            raise ParamError(key, f"expected true or false, got {type(value).__name__} {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamError(key, f"expected an integer, got {type(value).__name__} {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParamError(key, f"expected a number, got {type(value).__name__} {value!r}")
        if not np.isfinite(value):
            raise ParamError(key, f"expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ParamError(key, f"expected a string, got {type(value).__name__} {value!r}")
        return value
    raise TypeError(f"unsupported parameter type {hint!r} for {key}")


def parse_params(stage_cls: type[Stage], values: dict[str, Any]) -> Any:
    """Build ``stage_cls.Params`` from a dict; ParamError names the unknown, mistyped or bad key."""
    params_cls = stage_cls.Params
    hints = typing.get_type_hints(params_cls)
    fields = {f.name: f for f in dataclasses.fields(params_cls)}
    kwargs = {}
    for key, value in values.items():
        if key not in fields:
            known = ", ".join(sorted(fields)) or "none"
            raise ParamError(key, f"unknown parameter of stage {stage_cls.name!r} (parameters: {known})")
        kwargs[key] = _coerce(key, value, hints[key])
    try:
        return params_cls(**kwargs)
    except ParamError:
        raise
    except (ValueError, TypeError) as exc:
        raise ParamError("<params>", str(exc)) from exc


def check(condition: bool, key: str, reason: str) -> None:
    """For ``Params.__post_init__``: raise ParamError(key, reason) unless ``condition``."""
    if not condition:
        raise ParamError(key, reason)
