"""Chains and the Pipeline: a TOML file of ordered stages, configured once per header, run per frame.

A chain file (configs/*.toml)::

    name = "spheres"
    n_devices = 5                     # devices to track

    [template]
    device = "sphere"                 # simulation.devices model name
    params = { radius_mm = 0.25 }     # its parameters
    cache_dir = "out/templates"       # relative to the working directory
    generate_if_missing = true        # build and cache a template for a new header

    [[stage]]
    name = "readout_reversal"         # a registered stage; every other key is one of its parameters
    ...

Every mistake (unknown stage, unknown key, wrong type, bad value) raises :class:`ChainConfigError` naming
the file, the stage (by position and name) and the key.
"""

from __future__ import annotations

import logging
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from smarttrack.forward.devices import make_device
from smarttrack.forward.templates import TemplateMismatch, load_or_build
from smarttrack.protocol.messages import DevicePose, Event, Image, Level, SequenceHeader

from . import recon_stages, tracking_stages  # noqa: F401 - registers the stages
from .frame import Frame
from .patterns import TableTemplateProvider
from .registry import ChainContext, ParamError, Stage, TemplateProvider, event, get_stage, parse_params

__all__ = [
    "Chain",
    "ChainConfigError",
    "ConfigureError",
    "FrameResult",
    "Pipeline",
    "TemplateConfig",
    "load_chain",
    "parse_chain",
]

log = logging.getLogger(__name__)

_TOP_KEYS = {"name", "description", "n_devices", "template", "stage"}
_TEMPLATE_KEYS = {"device", "params", "cache_dir", "generate_if_missing"}


class ChainConfigError(ValueError):
    """A chain file that cannot be used; the message names the file, the stage and the key."""

    def __init__(self, source: str, where: str, reason: str):
        self.source = source
        self.where = where
        self.reason = reason
        super().__init__(f"{source}: {where}: {reason}")


class ConfigureError(ValueError):
    """A SequenceHeader the chain cannot serve (or whose template does not match)."""


@dataclass(frozen=True)
class TemplateConfig:
    """Which device the templates simulate and where they are cached (keyed by the header hash)."""

    device: str
    params: dict[str, Any] = field(default_factory=dict)
    cache_dir: str = "out/templates"
    generate_if_missing: bool = True


@dataclass(frozen=True)
class Chain:
    """A parsed chain: ``stages`` are ``(name, Params)`` in order."""

    source: str
    name: str
    n_devices: int
    template: TemplateConfig | None
    stages: tuple[tuple[str, Any], ...]
    description: str = ""


def load_chain(path: str | Path) -> Chain:
    """Read and validate a chain TOML file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ChainConfigError(str(path), "<file>", f"cannot read: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ChainConfigError(str(path), "<toml>", str(exc)) from exc
    return parse_chain(data, str(path))


def _expect(source: str, where: str, value: Any, kind: type | tuple[type, ...], what: str) -> Any:
    if isinstance(value, bool) and kind is not bool:
        raise ChainConfigError(source, where, f"expected {what}, got a boolean")
    if not isinstance(value, kind):
        raise ChainConfigError(source, where, f"expected {what}, got {type(value).__name__} {value!r}")
    return value


def parse_chain(data: dict[str, Any], source: str = "<chain>") -> Chain:
    """Validate a chain given as a dict (what ``tomllib`` returns); ``source`` names it in errors."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        known = ", ".join(sorted(_TOP_KEYS))
        raise ChainConfigError(source, sorted(unknown)[0], f"unknown key (top-level keys: {known})")
    name = _expect(source, "name", data.get("name", Path(source).stem), str, "a string")
    description = _expect(source, "description", data.get("description", ""), str, "a string")
    n_devices = _expect(source, "n_devices", data.get("n_devices", 1), int, "an integer")
    if not 1 <= n_devices <= 64:
        raise ChainConfigError(source, "n_devices", f"must be in [1, 64], got {n_devices}")
    template = _parse_template(source, data["template"]) if "template" in data else None
    raw_stages = data.get("stage", [])
    _expect(source, "stage", raw_stages, list, "an array of [[stage]] tables")
    if not raw_stages:
        raise ChainConfigError(source, "stage", "the chain has no [[stage]] tables")
    stages = []
    for i, table in enumerate(raw_stages):
        where = f"stage[{i}]"
        _expect(source, where, table, dict, "a table")
        if "name" not in table:
            raise ChainConfigError(source, where, "missing key 'name'")
        stage_name = _expect(source, f"{where}.name", table["name"], str, "a string")
        where = f"stage[{i}] {stage_name!r}"
        try:
            cls = get_stage(stage_name)
        except KeyError as exc:
            raise ChainConfigError(source, f"{where}.name", exc.args[0]) from None
        values = {k: v for k, v in table.items() if k != "name"}
        try:
            params = parse_params(cls, values)
        except ParamError as exc:
            raise ChainConfigError(source, f"{where}.{exc.key}", exc.reason) from None
        if any(n == stage_name for n, _ in stages):
            raise ChainConfigError(source, f"{where}.name", "stage appears twice in the chain")
        stages.append((stage_name, params))
    return Chain(source, name, n_devices, template, tuple(stages), description)


def _parse_template(source: str, table: Any) -> TemplateConfig:
    _expect(source, "template", table, dict, "a table")
    unknown = set(table) - _TEMPLATE_KEYS
    if unknown:
        raise ChainConfigError(source, f"template.{sorted(unknown)[0]}",
                               f"unknown key (template keys: {', '.join(sorted(_TEMPLATE_KEYS))})")
    if "device" not in table:
        raise ChainConfigError(source, "template.device", "missing (the simulation device model name)")
    device = _expect(source, "template.device", table["device"], str, "a string")
    params = _expect(source, "template.params", table.get("params", {}), dict, "a table")
    for k, v in params.items():
        if isinstance(v, list):
            for i, x in enumerate(v):
                _expect(source, f"template.params.{k}[{i}]", x, (int, float), "a number")
            params[k] = tuple(v)
        else:
            _expect(source, f"template.params.{k}", v, (int, float, str, bool), "a number, string, boolean or array")
    cache_dir = _expect(source, "template.cache_dir", table.get("cache_dir", "out/templates"), str, "a string")
    generate = _expect(source, "template.generate_if_missing", table.get("generate_if_missing", True), bool,
                       "true or false")
    try:
        make_device(device, **params)
    except (KeyError, TypeError, ValueError) as exc:
        raise ChainConfigError(source, "template", f"device {device!r} with {params}: {exc}") from None
    return TemplateConfig(device, dict(params), cache_dir, generate)


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What one frame produced: poses, images to publish, per-stage wall time (ms) and events."""

    measurement_uid: str
    frame: int
    plane: int
    time_s: float
    poses: tuple[DevicePose, ...]
    images: tuple[Image, ...]
    stage_ms: dict[str, float]
    events: tuple[Event, ...]
    processing_ms: float
    outputs: dict[str, Any] = field(default_factory=dict, repr=False)


def load_templates(config: TemplateConfig, header: SequenceHeader) -> dict[int, Any]:
    """The template of every plane of ``header``: from the cache keyed by the header hash, else simulated
    (and cached) when ``generate_if_missing``. Raises ConfigureError naming what is wrong."""
    try:
        device = make_device(config.device, **config.params)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigureError(f"template device {config.device!r} with {config.params}: {exc}") from exc
    cache = Path(config.cache_dir).expanduser()
    out = {}
    for plane in range(len(header.planes)):
        try:
            template = load_or_build(cache, device, header, plane, build_if_missing=config.generate_if_missing)
            template.check_matches(header, plane)
        except TemplateMismatch as exc:
            raise ConfigureError(f"template for plane {plane} does not match the header: {exc}") from exc
        except FileNotFoundError as exc:
            raise ConfigureError(
                f"no cached template for plane {plane} of header {header.reconstruction_hash()} in {cache} "
                f"and generate_if_missing is false (run `smart-client templates`): {exc}"
            ) from exc
        except (OSError, ValueError) as exc:
            raise ConfigureError(f"template for plane {plane} cannot be loaded or built: {exc}") from exc
        out[plane] = template
    return out


class Pipeline:
    """A chain instantiated for streaming: ``configure(header)`` once, then ``process(frame)`` per frame.

    One Pipeline serves every plane of a measurement (dual-plane frames update one 3D tracker).

    Parameters
    ----------
    chain : Chain
        From :func:`load_chain`.
    templates : TemplateProvider, optional
        Template samples at any spoke, used as given instead of the chain's ``[template]``.
    cache_dir : str or Path, optional
        The on-disk cache root (density weights under ``cache_dir/dcf``); None: no disk cache.
    """

    def __init__(self, chain: Chain, templates: TemplateProvider | None = None,
                 cache_dir: str | Path | None = None):
        self.chain = chain
        self._given_templates = templates
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir is not None else None
        self.stages: list[Stage] = [get_stage(name)(params) for name, params in chain.stages]
        self.header: SequenceHeader | None = None
        self.ctx: ChainContext | None = None

    @property
    def configured(self) -> bool:
        return self.ctx is not None

    def configure(self, header: SequenceHeader) -> None:
        """Prepare every stage for ``header``; ConfigureError says why a header cannot be served."""
        self.ctx = None
        self._check_header(header)
        templates: TemplateProvider | None = None
        if self._given_templates is not None:
            templates = self._given_templates
        elif self.chain.template is not None:
            try:
                templates = TableTemplateProvider(header, load_templates(self.chain.template, header))
            except ValueError as exc:
                raise ConfigureError(str(exc)) from exc
        ctx = ChainContext(header=header, n_devices=self.chain.n_devices, templates=templates,
                           cache_dir=self.cache_dir)
        for stage in self.stages:
            try:
                stage.configure(ctx)
            except ConfigureError:
                raise
            except ValueError as exc:
                raise ConfigureError(f"{self.chain.source}: stage {stage.name!r}: {exc}") from exc
            ctx.configured.append(stage.name)
            ctx.stage_params[stage.name] = stage.params
        self.header = header
        self._hash = header.reconstruction_hash()
        self.ctx = ctx

    @staticmethod
    def _check_header(header: SequenceHeader) -> None:
        if header.trajectory != "radial":
            raise ConfigureError(f"trajectory {header.trajectory!r} is not supported (radial only)")
        if header.n_profiles % header.acceleration:
            raise ConfigureError(
                f"n_profiles {header.n_profiles} is not a multiple of acceleration {header.acceleration}"
            )
        if len(header.angles_rad) != header.n_profiles:
            raise ConfigureError(f"{len(header.angles_rad)} angles for {header.n_profiles} profiles")
        if min(header.matrix) < 8 or header.n_samples < 8:
            raise ConfigureError(f"matrix {header.matrix} / {header.n_samples} samples too small")
        if header.n_coils < 1 or header.n_echoes < 1 or not header.planes:
            raise ConfigureError("header needs at least one coil, echo and plane")

    def process(self, frame: Frame) -> FrameResult:
        """Run every stage on one frame. A stage that fails ends this frame with an error event."""
        if self.ctx is None:
            raise RuntimeError("Pipeline.process before configure")
        header = self.header
        if frame.header is not header and (
            frame.header.reconstruction_hash() != self._hash or frame.header.n_coils != header.n_coils
        ):
            raise ValueError("frame belongs to a different SequenceHeader than the pipeline was configured for")
        if not 0 <= frame.plane < len(header.planes):
            raise ValueError(f"frame plane {frame.plane} out of range for {len(header.planes)} planes")
        start = time.perf_counter_ns()
        events: list[Event] = []
        if frame.lines_missing:
            events.append(event(Level.WARNING, "missing_lines",
                                f"{frame.lines_missing} of {frame.lines_expected} lines missing",
                                frame=frame.frame, plane=frame.plane, missing=frame.lines_missing))
        stage_ms: dict[str, float] = {}
        for stage in self.stages:
            t0 = time.perf_counter_ns()
            try:
                stage.process(frame, self.ctx)
            except Exception as exc:  # a broken frame must not end the stream: report it and go on
                log.warning("stage %s failed on frame %d plane %d: %s", stage.name, frame.frame, frame.plane, exc)
                events.append(event(Level.ERROR, "stage_failed", f"{stage.name}: {exc}", stage=stage.name,
                                    frame=frame.frame, plane=frame.plane))
                stage_ms[stage.name] = (time.perf_counter_ns() - t0) / 1e6
                break
            stage_ms[stage.name] = (time.perf_counter_ns() - t0) / 1e6
        now = time.time_ns()
        events += frame.outputs.get("events", [])
        stamped = tuple(
            e if e.time_ns else Event(e.level, e.code, e.message, now, e.context) for e in events
        )
        return FrameResult(
            measurement_uid=header.measurement_uid,
            frame=frame.frame,
            plane=frame.plane,
            time_s=frame.time_s,
            poses=tuple(frame.outputs.get("poses", ())),
            images=tuple(frame.outputs.get("images", ())),
            stage_ms=stage_ms,
            events=stamped,
            processing_ms=(time.perf_counter_ns() - start) / 1e6,
            outputs=frame.outputs,
        )
