"""Chains and the Pipeline: a TOML file of ordered stages, configured once per header, run per frame.

A chain file (configs/*.toml)::

    name = "spheres"
    n_devices = 5                     # devices to track

    [template]
    device = "sphere"                 # smarttrack.forward.devices model name
    params = { radius_mm = 0.25 }     # its parameters
    generate_if_missing = true        # build and cache the templates of a new header
    spacing_mm = 0.15                 # optional: the FORECAST spin grid (smarttrack.forward.spins.SimulationGrid),
    box_mm = [25.0, 25.0]             #   the background T2*, the transforms' eps and the angular table
    t2star_ms = 30.0                  #   (smarttrack.forward.provider.TableSettings); defaults as shown
    eps = 1e-6
    b0_gradient_hz_per_mm = [0, 0, 0] # optional: the background's B0 gradient about the devices, scanner xyz

    [[stage]]
    name = "readout_reversal"         # a registered stage; every other key is one of its parameters
    ...

A chain may name a ``base`` file (a path relative to the file that names it), which may name its own::

    base = "base/radial-smart.toml"   # the [[stage]] tables (and any other key) come from here
    name = "needle"
    n_devices = 1

    [template]                        # merged key by key over the base's [template]
    device = "needle"

    [stage.tracker]                   # overrides of the base's stages, by stage name, key by key
    max_coast_frames = 3

Top-level keys replace the base's; ``[template]`` keys replace the base's one by one; a ``[stage.<name>]``
table changes those keys of the base's stage ``<name>`` (which must exist), and ``[[stage]]`` tables replace
the base's stages entirely. A cycle of bases is a :class:`ChainConfigError` naming the files.
:func:`read_chain_data` gives the resolved dict, :func:`load_chain` the validated :class:`Chain`.

The templates are a :class:`~smarttrack.forward.provider.TemplateProvider`, cached under
``cache_subdir(cache_dir, "templates")`` of the Pipeline's cache directory (default
:func:`~smarttrack.pipelines.cache.default_cache_dir`, never the working directory).

Every mistake (unknown stage, unknown key, wrong type, bad value) raises :class:`ChainConfigError` naming
the file, the stage (by position and name) and the key. So does a stage that consumes a ``frame.outputs`` key
no earlier stage produces (:func:`check_data_flow`, from the stages' declarations).
"""

from __future__ import annotations

import logging
import math
import time
import tomllib
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from smarttrack.forward.devices import make_device
from smarttrack.forward.provider import TableSettings, TemplateProvider, load_or_build
from smarttrack.forward.spins import SimulationGrid
from smarttrack.forward.templates import TemplateMismatch, header_differences
from smarttrack.protocol.messages import Event, Level, ReadoutLine, SequenceHeader

from . import follow, ml_refinement, recon_stages, tracking_stages  # noqa: F401 - registers the stages
from .cache import cache_subdir, default_cache_dir
from .frame import Frame
from .incremental import LineState
from .registry import ChainContext, ParamError, Stage, consumed_keys, event, get_stage, parse_params, stage_names
from .result import FrameResult

__all__ = [
    "Chain",
    "ChainConfigError",
    "ConfigureError",
    "Pipeline",
    "TemplateConfig",
    "chain_path",
    "check_data_flow",
    "load_chain",
    "load_templates",
    "parse_chain",
    "read_chain_data",
    "shipped_chains",
    "shipped_chains_dir",
]

log = logging.getLogger(__name__)

_TOP_KEYS = {"name", "description", "n_devices", "template", "stage"}
_GRID_KEYS = ("spacing_mm", "box_mm", "coarse_factor", "supersample")
_TEMPLATE_KEYS = {
    "device",
    "params",
    "generate_if_missing",
    *_GRID_KEYS,
    "t2star_ms",
    "eps",
    "n_theta",
    "max_center_shift",
    "b0_gradient_hz_per_mm",
}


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
    """Which device the templates simulate, how (grid, T2*, eps, angular table), and whether a header whose
    templates are not cached may have them built."""

    device: str
    params: dict[str, Any] = field(default_factory=dict)
    generate_if_missing: bool = True
    settings: TableSettings = TableSettings()


@dataclass(frozen=True)
class Chain:
    """A parsed chain: ``stages`` are ``(name, Params)`` in order."""

    source: str
    name: str
    n_devices: int
    template: TemplateConfig | None
    stages: tuple[tuple[str, Any], ...]
    description: str = ""


SHIPPED_CHAINS_PACKAGE = "smarttrack.configs"


def shipped_chains_dir() -> Path:
    """The folder of the shipped chains (package data of ``smarttrack.configs``; ``configs/`` in a checkout)."""
    # A plain install and an editable one both keep the package on disk, so files() is a real folder and the
    # chains' relative ``base`` paths resolve against it.
    return Path(str(resources.files(SHIPPED_CHAINS_PACKAGE)))


def shipped_chains() -> tuple[str, ...]:
    """The names of the shipped chains (``smart-server --config NAME``), sorted."""
    return tuple(sorted(p.stem for p in shipped_chains_dir().glob("*.toml")))


def chain_path(config: str | Path) -> Path:
    """The file of ``config``: a path to a chain file, or the name of a shipped chain (``"spheres"``).

    A bare name (no folder, no ``.toml``) that is not a file in the working directory is a shipped chain;
    ChainConfigError naming the shipped ones when there is none of that name.
    """
    path = Path(config)
    if path.suffix or len(path.parts) != 1 or path.exists():
        return path
    shipped = shipped_chains_dir() / f"{path.name}.toml"
    if not shipped.is_file():
        names = ", ".join(shipped_chains())
        raise ChainConfigError(str(config), "<file>", f"no such file and no shipped chain of that name ({names})")
    return shipped


def load_chain(path: str | Path) -> Chain:
    """Read and validate a chain TOML file (or a shipped chain by name, :func:`chain_path`), its ``base`` files
    resolved (:func:`read_chain_data`)."""
    path = chain_path(path)
    return parse_chain(read_chain_data(path), str(path))


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ChainConfigError(str(path), "<file>", f"cannot read: {exc.strerror or exc}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ChainConfigError(str(path), "<toml>", str(exc)) from exc


def read_chain_data(path: str | Path) -> dict[str, Any]:
    """The chain file at ``path`` as one dict, its ``base`` chain merged in (recursively).

    The result is what :func:`parse_chain` validates: ``stage`` is a list of tables, and there is no ``base``
    key. Raises ChainConfigError for an unreadable file, a missing base, a base cycle (naming every file in it)
    or an override of a stage the base does not have.
    """
    return _resolve(Path(path), ())


def _resolve(path: Path, chain_of: tuple[Path, ...]) -> dict[str, Any]:
    # Resolved paths tell two spellings of one file apart from two files; the messages use the given ones.
    key = path.resolve()
    if key in (p.resolve() for p in chain_of):
        files = " -> ".join(str(p) for p in (*chain_of, path))
        raise ChainConfigError(str(path), "base", f"the bases form a cycle: {files}")
    data = _read_toml(path)
    if "base" not in data:
        if isinstance(data.get("stage"), dict):
            raise ChainConfigError(str(path), "stage", "[stage.<name>] overrides need a base file (key 'base')")
        return data
    base_name = _expect(str(path), "base", data.pop("base"), str, "a path to the base chain file")
    base = _resolve(path.parent / base_name, (*chain_of, path))
    merged = {**base, **{k: v for k, v in data.items() if k not in ("template", "stage")}}
    if "template" in data:
        template = _expect(str(path), "template", data["template"], dict, "a table")
        base_template = base.get("template", {})
        merged["template"] = {**base_template, **template} if isinstance(base_template, dict) else template
    if "stage" in data:
        merged["stage"] = _override_stages(str(path), base.get("stage", []), data["stage"])
    return merged


def _override_stages(source: str, base_stages: Any, stages: Any) -> list[Any]:
    """``[[stage]]`` tables replace the base's; a ``[stage.<name>]`` table updates that stage's keys."""
    if isinstance(stages, list):
        return stages
    _expect(source, "stage", stages, dict, "[[stage]] tables or [stage.<name>] override tables")
    merged = [dict(t) if isinstance(t, dict) else t for t in base_stages]
    names = [t.get("name") if isinstance(t, dict) else None for t in merged]
    for name, overrides in stages.items():
        where = f"stage.{name}"
        _expect(source, where, overrides, dict, "a table of the stage's parameters")
        if name not in names:
            raise ChainConfigError(source, where, f"the base chain has no stage {name!r} (it has {names})")
        if "name" in overrides:
            raise ChainConfigError(source, f"{where}.name", "an override cannot rename a stage")
        merged[names.index(name)].update(overrides)
    return merged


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
    stages: list[tuple[str, Any]] = []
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
    chain = Chain(source, name, n_devices, template, tuple(stages), description)
    check_data_flow(chain)
    return chain


def check_data_flow(chain: Chain) -> None:
    """Refuse a chain in which a stage consumes a ``frame.outputs`` key that no earlier stage produces.

    From the stages' declarations (``consumes``, ``consumes_when``; :class:`~smarttrack.pipelines.registry.Stage`);
    ChainConfigError naming the file, the stage (position and name), the key and the stages that produce it.
    A ``consumes_previous`` key is never refused: it is absent on the first frame in any chain.
    """
    produced: set[str] = set()
    for i, (name, params) in enumerate(chain.stages):
        cls = get_stage(name)
        for key in consumed_keys(cls, params):
            if key in produced:
                continue
            later = [n for n, _ in chain.stages[i + 1 :] if _originates(get_stage(n), key)]
            after = [n for n, _ in chain.stages if key in get_stage(n).produces_after_pose]
            if after:
                hint = f"{after[0]!r} produces it only after the frame's poses (after_pose)"
            elif later:
                hint = f"{later[0]!r} produces it later in the chain: put it before"
            else:
                makers = [n for n in stage_names() if _originates(get_stage(n), key)]
                hint = f"add a stage that produces it ({', '.join(makers) or 'none is registered'})"
            raise ChainConfigError(
                chain.source, f"stage[{i}] {name!r}", f"consumes {key!r}, which no earlier stage produces; {hint}"
            )
        produced.update(cls.produces)


def _originates(cls: type[Stage], key: str) -> bool:
    """Whether stage ``cls`` can be the first to produce ``key``: a stage that refines a key it also consumes
    (peak_refinement, ml_refinement of ``candidates``) needs another before it."""
    return key in cls.produces and key not in cls.consumes


def _number(source: str, key: str, value: Any, lo: float, hi: float, unit: str = "") -> float:
    """A finite number in [lo, hi] (ChainConfigError naming ``template.<key>`` otherwise)."""
    where = f"template.{key}"
    _expect(source, where, value, (int, float), "a number")
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ChainConfigError(source, where, f"must be in [{lo:g}, {hi:g}]{unit}, got {value!r}")
    return float(value)


def _integer(source: str, key: str, value: Any, lo: int, hi: int) -> int:
    where = f"template.{key}"
    _expect(source, where, value, int, "an integer")
    if not lo <= value <= hi:
        raise ChainConfigError(source, where, f"must be in [{lo}, {hi}], got {value}")
    return value


def _parse_template(source: str, table: Any) -> TemplateConfig:
    _expect(source, "template", table, dict, "a table")
    if "cache_dir" in table:
        raise ChainConfigError(
            source,
            "template.cache_dir",
            "no longer a chain setting: templates are cached under the pipeline's cache directory "
            "(<cache>/templates; smart-server --cache-dir, $SMARTTRACK_CACHE_DIR, default "
            f"{default_cache_dir()}); remove the key",
        )
    unknown = set(table) - _TEMPLATE_KEYS
    if unknown:
        raise ChainConfigError(
            source,
            f"template.{sorted(unknown)[0]}",
            f"unknown key (template keys: {', '.join(sorted(_TEMPLATE_KEYS))})",
        )
    if "device" not in table:
        raise ChainConfigError(source, "template.device", "missing (the forward device model name)")
    device = _expect(source, "template.device", table["device"], str, "a string")
    params = dict(_expect(source, "template.params", table.get("params", {}), dict, "a table"))
    for k, v in params.items():
        if isinstance(v, list):
            for i, x in enumerate(v):
                _expect(source, f"template.params.{k}[{i}]", x, (int, float), "a number")
            params[k] = tuple(v)
        else:
            _expect(source, f"template.params.{k}", v, (int, float, str, bool), "a number, string, boolean or array")
    generate = _expect(
        source, "template.generate_if_missing", table.get("generate_if_missing", True), bool, "true or false"
    )
    try:
        make_device(device, **params)
    except (KeyError, TypeError, ValueError) as exc:
        raise ChainConfigError(source, "template", f"device {device!r} with {params}: {exc}") from None
    return TemplateConfig(device, params, generate, _parse_settings(source, table))


def _parse_settings(source: str, table: dict[str, Any]) -> TableSettings:
    """The FORECAST grid, background and table of ``[template]``; defaults where a key is absent."""
    default, grid0 = TableSettings(), SimulationGrid()
    spacing = _number(source, "spacing_mm", table.get("spacing_mm", grid0.spacing_mm), 0.01, 2.0, " mm")
    box = table.get("box_mm", list(grid0.box_mm))
    if isinstance(box, int | float) and not isinstance(box, bool):
        box = [box, box]
    _expect(source, "template.box_mm", box, list, "a number or an array [read, phase] of mm")
    if len(box) != 2:
        raise ChainConfigError(source, "template.box_mm", f"expected [read, phase] mm, got {len(box)} values")
    box_mm = (
        _number(source, "box_mm[0]", box[0], 0.0, 1000.0, " mm"),
        _number(source, "box_mm[1]", box[1], 0.0, 1000.0, " mm"),
    )
    if min(box_mm) < 4 * spacing:
        raise ChainConfigError(
            source, "template.box_mm", f"{list(box_mm)} mm holds fewer than 4 spins of spacing_mm {spacing} across"
        )
    grid = SimulationGrid(
        spacing_mm=spacing,
        box_mm=box_mm,
        coarse_factor=_integer(source, "coarse_factor", table.get("coarse_factor", grid0.coarse_factor), 1, 16),
        supersample=_integer(source, "supersample", table.get("supersample", grid0.supersample), 1, 16),
    )
    n_theta = table.get("n_theta")
    gradient = table.get("b0_gradient_hz_per_mm", list(default.b0_gradient_hz_per_mm))
    _expect(source, "template.b0_gradient_hz_per_mm", gradient, list, "an array [x, y, z] of Hz/mm")
    if len(gradient) != 3:
        raise ChainConfigError(
            source, "template.b0_gradient_hz_per_mm", f"expected [x, y, z] Hz/mm, got {len(gradient)} values"
        )
    b0_gradient = tuple(
        _number(source, f"b0_gradient_hz_per_mm[{i}]", g, -1000.0, 1000.0, " Hz/mm") for i, g in enumerate(gradient)
    )
    return TableSettings(
        grid=grid,
        t2star_ms=_number(source, "t2star_ms", table.get("t2star_ms", default.t2star_ms), 0.1, 1e5, " ms"),
        eps=_number(source, "eps", table.get("eps", default.eps), 1e-9, 1e-2),
        n_theta=None if n_theta is None else _integer(source, "n_theta", n_theta, 8, 65536),
        max_center_shift=_number(
            source, "max_center_shift", table.get("max_center_shift", default.max_center_shift), 0.0, 64.0, " samples"
        ),
        b0_gradient_hz_per_mm=(b0_gradient[0], b0_gradient[1], b0_gradient[2]),
    )


def load_templates(config: TemplateConfig, header: SequenceHeader, cache_dir: str | Path) -> TemplateProvider:
    """The templates of every plane of ``header`` from ``cache_dir`` (the templates folder), keyed by the device,
    the header hash and the settings; simulated and cached when missing and ``generate_if_missing``.

    Raises ConfigureError naming what is wrong (the plane, the fields that differ, the file expected).
    """
    try:
        device = make_device(config.device, **config.params)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigureError(f"template device {config.device!r} with {config.params}: {exc}") from exc
    cache = Path(cache_dir).expanduser()
    tables = []
    for plane in range(len(header.planes)):
        t0 = time.perf_counter()
        try:
            table = load_or_build(
                cache, device, header, plane, config.settings, build_if_missing=config.generate_if_missing
            )
        except TemplateMismatch as exc:
            raise ConfigureError(f"template of plane {plane} does not match the header: {exc}") from exc
        except FileNotFoundError as exc:
            raise ConfigureError(
                f"no cached template for plane {plane} of header {header.reconstruction_hash()} in {cache} "
                f"and generate_if_missing is false (run `smart-client templates`): {exc}"
            ) from exc
        except (OSError, ValueError) as exc:
            raise ConfigureError(f"template of plane {plane} cannot be loaded or built: {exc}") from exc
        log.info(
            "template of plane %d: %s table of %d angles in %.2f s",
            plane,
            config.device,
            table.n_theta,
            time.perf_counter() - t0,
        )
        tables.append(table)
    return TemplateProvider(header, tables)


LINE_TIMES_KEPT = 100_000  # per-line work times the Pipeline keeps (for the benchmarks' p50 / p99)


def _stage_failed(stage: Stage, frame: Frame, exc: Exception, step: str = "") -> Event:
    """The ``stage_failed`` event of a stage that raised on a frame (``step``: which of its work, when not its
    ``process``), logged."""
    where = f" {step}" if step else ""
    log.warning("stage %s failed%s on frame %d plane %d: %s", stage.name, where, frame.frame, frame.plane, exc)
    return event(
        Level.ERROR,
        "stage_failed",
        f"{stage.name}{where}: {exc}",
        stage=stage.name,
        frame=frame.frame,
        plane=frame.plane,
    )


def _stamped(events: list[Event]) -> tuple[Event, ...]:
    """The events, those without a time given now."""
    now = time.time_ns()
    return tuple(e if e.time_ns else Event(e.level, e.code, e.message, now, e.context) for e in events)


class Pipeline:
    """A chain instantiated for streaming: ``configure(header)`` once, then ``process(frame)`` per frame.

    One Pipeline serves every plane of a measurement (dual-plane frames update one 3D tracker).

    Parameters
    ----------
    chain : Chain
        From :func:`load_chain`.
    templates : TemplateProvider, optional
        Templates to use as they are (checked against each header), instead of the chain's ``[template]``.
    cache_dir : path, optional
        The cache root (templates under ``cache_subdir(cache_dir, "templates")``); None:
        :func:`~smarttrack.pipelines.cache.default_cache_dir`.
    state_dir : path, optional
        Where stateful stages checkpoint their state per measurement, so that a new pipeline for the same
        measurement (a changed header, a restarted server) resumes it; None: no checkpoints.
    """

    def __init__(
        self,
        chain: Chain,
        templates: TemplateProvider | None = None,
        cache_dir: str | Path | None = None,
        state_dir: str | Path | None = None,
    ):
        self.chain = chain
        self.state_dir = Path(state_dir).expanduser() if state_dir is not None else None
        self._given_templates = templates
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
        check_data_flow(chain)  # parse_chain did, unless the Chain was built otherwise
        self.stages: list[Stage] = [get_stage(name)(params) for name, params in chain.stages]
        self.header: SequenceHeader | None = None
        self.ctx: ChainContext | None = None
        self._line_stages = [s for s in self.stages if s.handles_lines()]
        self.line_ms: deque[float] = deque(maxlen=LINE_TIMES_KEPT)  # per-line work, most recent lines
        self.line_counters: Counter[str] = Counter()  # lines, line_stage_failed
        self._line_failures: dict[tuple[int, int], str] = {}
        # The outputs that cross frames (the stages' consumes_previous): the latest value of each, handed to
        # the next frame as frame.previous.
        self._carried_keys = tuple(dict.fromkeys(k for s in self.stages for k in s.consumes_previous))
        self._carried: dict[str, Any] = {}
        self._after_pose_stages = [s for s in self.stages if s.works_after_pose()]
        # The frame whose after-pose work waits (process_pose -> after_pose): frame, result, failed, and how
        # many of its events the result already holds.
        self._pending: tuple[Frame, FrameResult, bool, int] | None = None
        self.counters: Counter[str] = Counter()  # after_pose_unclaimed: completed by the next frame's process

    @property
    def configured(self) -> bool:
        return self.ctx is not None

    @property
    def carried(self) -> dict[str, Any]:
        """What the next frame gets as ``frame.previous``: the latest value of every ``consumes_previous`` key
        that a frame since ``configure`` produced (a copy)."""
        return dict(self._carried)

    @property
    def handles_lines(self) -> bool:
        """Whether any stage works on lines as they arrive (:meth:`on_line` does something)."""
        return bool(self._line_stages)

    def on_line(self, line: ReadoutLine) -> None:
        """Run the stages' per-line work on one accepted line (the assembler took it, not as a duplicate).

        Call it before :meth:`process` of the line's own frame, and after that of any older frame the same
        line completed (the motion hint a frame's lines use is the one known when it starts). A stage that
        fails on a line sends its frame to the whole-frame path and is reported with that frame.
        """
        ctx = self.ctx
        if ctx is None or not self._line_stages:
            return
        t0 = time.perf_counter_ns()
        state = LineState.of(line, dict(self._carried))
        for stage in self._line_stages:
            try:
                stage.on_line(state, ctx)
            except Exception as exc:  # a bad line must not end the stream: its frame takes the whole-frame path
                log.warning("stage %s failed on a line of frame %s: %s", stage.name, state.key, exc)
                self.line_counters["line_stage_failed"] += 1
                self._line_failures.setdefault(state.key, f"{stage.name}: {exc}")
                while len(self._line_failures) > 64:
                    self._line_failures.pop(next(iter(self._line_failures)))
                break
        self.line_counters["lines"] += 1
        self.line_ms.append((time.perf_counter_ns() - t0) / 1e6)

    def configure(self, header: SequenceHeader) -> None:
        """Prepare every stage for ``header``; ConfigureError says why a header cannot be served."""
        self.ctx = None
        self._pending = None  # a frame of the old header: its stages are configured afresh
        self._carried = {}  # a new header starts the stages afresh, and what crossed frames with them
        self._line_failures.clear()  # per-line state belongs to the header it was gathered for
        self._check_header(header)
        templates = self._given_templates
        if templates is not None:
            self._check_templates(templates, header)
        elif self.chain.template is not None:
            templates = load_templates(self.chain.template, header, cache_subdir(self.cache_dir, "templates"))
        ctx = ChainContext(
            header=header,
            n_devices=self.chain.n_devices,
            templates=templates,
            cache_dir=self.cache_dir,
            state_dir=self.state_dir,
        )
        for stage in self.stages:
            try:
                stage.configure(ctx)
            except ConfigureError:
                raise
            except ValueError as exc:
                raise ConfigureError(f"{self.chain.source}: stage {stage.name!r}: {exc}") from exc
            ctx.configured.append(stage.name)
            if "kspace" in stage.produces and not stage.handles_lines():
                ctx.line_readouts = False
        self.header = header
        self._hash = header.reconstruction_hash()
        self.ctx = ctx

    @staticmethod
    def _check_templates(templates: TemplateProvider, header: SequenceHeader) -> None:
        """Given templates serve ``header`` when they were made for its reconstruction hash and planes."""
        if templates.n_planes != len(header.planes):
            raise ConfigureError(f"templates for {templates.n_planes} planes, the header has {len(header.planes)}")
        if templates.header.reconstruction_hash() == header.reconstruction_hash():
            return
        for plane in range(len(header.planes)):
            diffs = header_differences(templates.header, header, plane)
            if diffs:
                text = "; ".join(f"{name}: template {a!r}, scan {b!r}" for name, a, b in diffs)
                raise ConfigureError(f"template of plane {plane} does not match the header: {text}")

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
        """Run every stage on one frame, the work after its poses included (:meth:`process_pose` then
        :meth:`after_pose`). A stage that fails ends this frame with an error event."""
        self.process_pose(frame)
        result = self.after_pose()
        assert result is not None  # process_pose left the frame pending
        return result

    def process_pose(self, frame: Frame) -> FrameResult:
        """Run every stage's ``process`` on one frame: its poses, without the work no pose needs.

        That work (the stages' :meth:`~smarttrack.pipelines.registry.Stage.after_pose`: the anatomical image,
        the zeroing of the frame's grids) waits for :meth:`after_pose`, so that a server hands the poses on
        first; the result has no images until then. A frame left pending is completed before the next one.
        """
        if self._pending is not None:
            self.after_pose()
            self.counters["after_pose_unclaimed"] += 1
        header = self.header
        if self.ctx is None or header is None:  # configure sets both
            raise RuntimeError("Pipeline.process before configure")
        if frame.header is not header and (
            frame.header.reconstruction_hash() != self._hash or frame.header.n_coils != header.n_coils
        ):
            raise ValueError("frame belongs to a different SequenceHeader than the pipeline was configured for")
        if not 0 <= frame.plane < len(header.planes):
            raise ValueError(f"frame plane {frame.plane} out of range for {len(header.planes)} planes")
        start = time.perf_counter_ns()
        events: list[Event] = []
        if frame.lines_missing:
            events.append(
                event(
                    Level.WARNING,
                    "missing_lines",
                    f"{frame.lines_missing} of {frame.lines_expected} lines missing",
                    frame=frame.frame,
                    plane=frame.plane,
                    missing=frame.lines_missing,
                )
            )
        line_failure = self._line_failures.pop((frame.plane, frame.frame), None)
        if line_failure is not None:
            frame.outputs["line_failure"] = line_failure
            events.append(
                event(
                    Level.WARNING,
                    "line_stage_failed",
                    f"per-line work failed, frame reconstructed whole: {line_failure}",
                    frame=frame.frame,
                    plane=frame.plane,
                )
            )
        stage_ms: dict[str, float] = {}
        failed = False
        frame.previous = dict(self._carried)
        for stage in self.stages:
            t0 = time.perf_counter_ns()
            try:
                stage.process(frame, self.ctx)
            except Exception as exc:  # a broken frame must not end the stream: report it and go on
                events.append(_stage_failed(stage, frame, exc))
                stage_ms[stage.name] = (time.perf_counter_ns() - t0) / 1e6
                failed = True
                break
            stage_ms[stage.name] = (time.perf_counter_ns() - t0) / 1e6
        # Kept from a frame that failed later too: what the stage produced held when it produced it.
        for key in self._carried_keys:
            if key in frame.outputs:
                self._carried[key] = frame.outputs[key]
        events += frame.outputs.get("events", [])
        stamped = _stamped(events)
        result = FrameResult(
            measurement_uid=header.measurement_uid,
            frame=frame.frame,
            plane=frame.plane,
            time_s=frame.time_s,
            poses=tuple(frame.outputs.get("poses", ())),
            images=tuple(frame.outputs.get("images", ())),
            stage_ms=stage_ms,
            events=stamped,
            processing_ms=(time.perf_counter_ns() - start) / 1e6,
            # A frame that failed moves no plane, whatever a stage put there before the failure.
            plane_requests=() if failed else tuple(frame.outputs.get("plane_requests", ())),
            outputs=frame.outputs,
            recon_path=frame.outputs.get("recon_path", ""),
        )
        self._pending = (frame, result, failed, len(frame.outputs.get("events", [])))
        return result

    def after_pose(self) -> FrameResult | None:
        """The pending frame's work after its poses (``Stage.after_pose`` in chain order): its full result,
        images included, with each such stage's time as ``stage_ms["<stage>.after_pose"]`` and
        ``after_pose_ms`` the whole; None when no frame is pending. A frame that failed skips it."""
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        frame, result, failed, n_events = pending
        assert self.ctx is not None  # a pending frame was processed after configure
        start = time.perf_counter_ns()
        stage_ms = dict(result.stage_ms)
        new_events: list[Event] = []
        for stage in [] if failed else self._after_pose_stages:
            t0 = time.perf_counter_ns()
            try:
                stage.after_pose(frame, self.ctx)
            except Exception as exc:  # the poses are out: an image that fails is reported, the stream goes on
                new_events.append(_stage_failed(stage, frame, exc, "after the poses"))
            stage_ms[f"{stage.name}.after_pose"] = (time.perf_counter_ns() - t0) / 1e6
        new_events += frame.outputs.get("events", [])[n_events:]
        stamped = _stamped(new_events)
        return replace(
            result,
            images=tuple(frame.outputs.get("images", ())),
            stage_ms=stage_ms,
            events=result.events + stamped,
            after_pose_ms=(time.perf_counter_ns() - start) / 1e6,
        )
