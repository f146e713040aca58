"""Pipelines: one YAML file naming an XR source, a robot, control modes, video and a recorder.

:func:`load_pipeline` parses and validates the whole file against the registry and each plugin's
settings model before anything is constructed; :func:`build_pipeline` constructs every piece
(no device connects) and checks that no two control modes claim the same joint and no two consumers
(the e-stop, control modes, the recorder) the same controller button.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from xrtk.buttons import ButtonClaim, clash_message, clashes
from xrtk.errors import ConfigError, PluginError
from xrtk.frames import XROBOTOOLKIT_ROTATION, FrameMapping
from xrtk.hookspecs import Kind, Plugin
from xrtk.interfaces import (
    BuildContext,
    ControlMode,
    Recorder,
    RobotBackend,
    VideoSink,
    VideoSource,
    XRSource,
)
from xrtk.registry import Registry, default_registry
from xrtk.safety import SafetySettings
from xrtk.settings import _Issues, build_settings, setting
from xrtk.video import VideoHub
from xrtk.yamlpos import LocatedData, Location, PathKey, apply_override, dotted, load_yaml

DEFAULT_PIPELINE = "default"
TOP_LEVEL_KEYS = (
    "name",
    "description",
    "task",
    "rate_hz",
    "frame_mapping",
    "loop",
    "xr",
    "robot",
    "control",
    "video",
    "recorder",
    "safety",
    "zenoh",  # validated by the remote plugins (xrtk.plugins.remote.session), which use it
    "publish",  # publish: {xr: NAME}; validated and done by the remote plugins (xrtk.plugins.remote.xr)
    "serve",  # xrtk serve's settings; validated by xrtk.plugins.remote.serve
    "console",
)


@dataclass
class LoopSettings:
    """How the control loop starts and paces its ticks (pipeline section ``loop:``; docs/latency.md)."""

    start_timeout_s: float = setting(
        5.0,
        "wait this long for every video source's first image and a fresh XR frame before the first "
        "tick; then a headset source starts anyway (the robot holds), a synthetic or replay source "
        "is an error; 0 = do not wait",
        min=0.0,
    )
    sync: Literal["auto", "fixed", "xr"] = setting(
        "auto",
        "fixed: tick k at t0 + k / rate_hz; xr: a tick starts when a fresh XR frame arrives (no sooner "
        "than min_period_s, no later than max_period_s after the previous tick); auto: xr for a "
        "headset whose source signals its frames (pico, quest), fixed otherwise",
    )
    max_period_s: float | None = setting(
        None,
        "sync xr: tick anyway when no fresh frame came this long after the previous tick, so the "
        "robot is still commanded when frames are late or stop (null: 1.5 / rate_hz, at least min_period_s)",
        min=0.0005,
        max=0.5,
    )
    min_period_s: float | None = setting(
        None,
        "sync xr: the shortest time between ticks on average, so a flood of frames cannot spin the "
        "loop (one tick of burst: a frame right behind another, as after a network stall, still ticks "
        "at once) (null: 0.5 / rate_hz, at most max_period_s)",
        min=0.0,
        max=0.5,
    )

    def __post_init__(self) -> None:
        lo, hi = self.min_period_s, self.max_period_s
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"min_period_s {lo:g} is longer than max_period_s {hi:g}")

    def periods_ns(self, rate_hz: float) -> tuple[int, int]:
        """(min, max) tick period of ``sync: xr`` in ns, the unset ones derived from ``rate_hz``."""
        period = 1.0 / rate_hz
        lo_set, hi_set = self.min_period_s, self.max_period_s
        hi = hi_set if hi_set is not None else max(1.5 * period, lo_set or 0.0)
        lo = lo_set if lo_set is not None else min(0.5 * period, hi)
        return round(lo * 1e9), round(hi * 1e9)


@dataclass
class FrameMappingSettings:
    """Headset-to-robot mapping: p_robot = rotation @ p_xr + translation (metres)."""

    rotation: list[Any] = setting(
        doc="3x3 rotation matrix, rows (XRoboToolkit's default)",
        factory=lambda: XROBOTOOLKIT_ROTATION.tolist(),
    )
    translation: tuple[float, float, float] = setting((0.0, 0.0, 0.0), "metres")

    def __post_init__(self) -> None:
        self.mapping = FrameMapping(self.rotation, self.translation)  # type: ignore[arg-type]


@dataclass
class ConsoleSettings:
    """The operator console in the browser (pipeline section ``console:``; docs/console.md)."""

    enabled: bool = setting(False, "serve the console while the pipeline runs (xrtk run --console does too)")
    port: int = setting(8090, "HTTP port (0: any free port; the URL printed says which)", min=0, max=65535)
    bind: str = setting(
        "127.0.0.1", "address to listen on; any other than loopback requires the token (generated if empty)"
    )
    token: str = setting(
        "", "access token (in the printed URL); empty: none on loopback, generated elsewhere"
    )
    rate_hz: float = setting(30.0, "3-D scene updates per second", min=1.0, max=120.0)


@dataclass
class Section:
    """One validated plugin section: where it is, which plugin, its settings.

    ``nested`` holds the sections inside it: a settings field declared with
    ``metadata={"sections": KIND}`` is a list of plugin sections of that kind (the ``composite``
    robot's ``parts``), each validated like a top-level section at its own path; building the outer
    section builds them first and hands its factory the built objects in that field.
    """

    kind: str
    type: str
    name: str
    record: Plugin
    settings: Any
    path: PathKey
    location: Location
    nested: dict[str, list[Section]] = field(default_factory=dict)

    def walk(self) -> list[Section]:
        """This section and every section nested in it, outer first."""
        return [self, *(s for parts in self.nested.values() for part in parts for s in part.walk())]


@dataclass
class PipelineSpec:
    """A validated pipeline file (nothing constructed yet)."""

    file: str
    name: str
    description: str
    task: str
    rate_hz: float
    mapping: FrameMapping
    safety: SafetySettings
    xr: Section
    robot: Section
    control: list[Section]
    video_sources: list[Section]
    video_sinks: list[Section]
    recorder: Section | None
    located: LocatedData = field(repr=False)
    loop: LoopSettings = field(default_factory=LoopSettings)
    console: ConsoleSettings = field(default_factory=ConsoleSettings)


def shipped_pipelines() -> dict[str, Path]:
    """Name -> path of every pipeline shipped in ``xrtk.config/pipelines``."""
    base = resources.files("xrtk.config") / "pipelines"
    out = {}
    for entry in base.iterdir():
        if entry.name.endswith((".yaml", ".yml")):
            out[entry.name.rsplit(".", 1)[0]] = Path(str(entry))
    return dict(sorted(out.items()))


def resolve_pipeline_path(name_or_path: str | None) -> Path:
    """A file path, or the name of a shipped pipeline (``default``, ``dual_ur5e``, ...)."""
    if not name_or_path:
        name_or_path = DEFAULT_PIPELINE
    p = Path(name_or_path).expanduser()
    if p.is_file():
        return p
    shipped = shipped_pipelines()
    key = name_or_path.removesuffix(".yaml")
    if key in shipped:
        return shipped[key]
    raise ConfigError(
        f"{name_or_path}: no such file, and not a shipped pipeline; choose one of: {', '.join(shipped)}"
    )


def _section(
    kind: str,
    hook_kind: Kind,
    data: Any,
    path: PathKey,
    located: LocatedData,
    issues: _Issues,
    registry: Registry,
    default_name: str,
) -> Section | None:
    if not isinstance(data, dict):
        issues.add(path, f"expected a mapping with a 'type:' naming a {hook_kind}, got {data!r}")
        return None
    if "type" not in data:
        issues.add(
            path + ("type",),
            f"field required: the {hook_kind} plugin; choose one of: {', '.join(registry.names(hook_kind))}",
        )
        return None
    type_name = data["type"]
    try:
        record = registry.get(hook_kind, str(type_name))
    except PluginError as exc:
        issues.add(path + ("type",), str(exc))
        return None
    name = data.get("name", default_name)
    if not isinstance(name, str):
        issues.add(path + ("name",), f"expected a string, got {name!r}")
        return None
    settings = build_settings(record.settings, data, path, issues, ignore=("type", "name"))
    if settings is None:
        return None
    section = Section(kind, str(type_name), name, record, settings, path, located.locate(path))
    for f in dataclasses.fields(record.settings):
        if "sections" in f.metadata:
            hook = Kind(f.metadata["sections"])
            section.nested[f.name] = _nested_sections(section, f.name, hook, located, issues, registry)
    return section


def _nested_sections(
    outer: Section, name: str, hook_kind: Kind, located: LocatedData, issues: _Issues, registry: Registry
) -> list[Section]:
    """The plugin sections listed in ``outer``'s settings field ``name``, each validated at its own path."""
    out = []
    for i, item in enumerate(getattr(outer.settings, name)):
        default = str(item.get("type", i)) if isinstance(item, dict) else str(i)
        path = outer.path + (name, i)
        part = _section(f"{outer.kind}.{name}", hook_kind, item, path, located, issues, registry, default)
        if part is not None:
            out.append(part)
    return out


def load_pipeline(
    source: str | Path | None = None,
    overrides: list[str] | None = None,
    registry: Registry | None = None,
    text: str | None = None,
) -> PipelineSpec:
    """Parse and validate a pipeline (a path, a shipped name, or ``text``); raise ConfigError with every issue."""
    registry = registry or default_registry()
    text, file = _read(source, text)
    located = load_yaml(text, file)
    for ov in overrides or []:
        apply_override(located, ov)
    data = located.data
    issues = _Issues(located)
    if not isinstance(data, dict):
        raise ConfigError(
            f"{located.locate(())} (top level): a pipeline is a mapping with xr:, robot:, control:"
        )
    rate = _top_level(data, issues)
    fm, safety, loop, console = (
        _settings_section(data, key, cls, issues)
        for key, cls in (
            ("frame_mapping", FrameMappingSettings),
            ("safety", SafetySettings),
            ("loop", LoopSettings),
            ("console", ConsoleSettings),
        )
    )
    xr, robot = (
        _section(key, hook, data[key], (key,), located, issues, registry, key) if key in data else None
        for key, hook in (("xr", Kind.XR_SOURCE), ("robot", Kind.ROBOT))
    )
    control = _control_sections(data, located, issues, registry)
    vsources, vsinks = _video_sections(data, located, issues, registry)
    recorder = None
    if data.get("recorder") is not None:
        recorder = _section(
            "recorder", Kind.RECORDER, data["recorder"], ("recorder",), located, issues, registry, "recorder"
        )
    if issues.items:
        raise ConfigError(issues.items)
    assert xr is not None and robot is not None and fm is not None and safety is not None and loop is not None
    assert console is not None
    return PipelineSpec(
        file=file,
        name=str(data.get("name", Path(file).stem)),
        description=str(data.get("description", "")),
        task=str(data.get("task", "")),
        rate_hz=rate,
        mapping=fm.mapping,
        safety=safety,
        xr=xr,
        robot=robot,
        control=control,
        video_sources=vsources,
        video_sinks=vsinks,
        recorder=recorder,
        located=located,
        loop=loop,
        console=console,
    )


def _read(source: str | Path | None, text: str | None) -> tuple[str, str]:
    """(text, file name) of a pipeline given as a path or shipped name, or as ``text``."""
    if text is not None:
        return text, str(source or "<pipeline>")
    path = resolve_pipeline_path(str(source) if source else None)
    try:
        return path.read_text(encoding="utf-8"), str(path)
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None


def _top_level(data: dict, issues: _Issues) -> float:
    """Check the top-level keys and scalars (``rate_hz``, ``name``, ...); missing sections; the rate."""
    for key in data:
        if key not in TOP_LEVEL_KEYS:
            issues.add((key,), f"unknown field {key!r}; choose one of: {', '.join(TOP_LEVEL_KEYS)}", key=True)
    rate = data.get("rate_hz", 90.0)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (1 <= rate <= 2000):
        issues.add(("rate_hz",), f"expected a number between 1 and 2000 (Hz), got {rate!r}")
        rate = 90.0
    for key in ("name", "description", "task"):
        if key in data and not isinstance(data[key], str):
            issues.add((key,), f"expected a string, got {data[key]!r}")
    if data.get("zenoh") is not None and not isinstance(data["zenoh"], dict):
        issues.add(
            ("zenoh",),
            f"expected a mapping of Zenoh settings (mode:, connect:, listen:, ...), got {data['zenoh']!r}",
        )
    for key in ("xr", "robot"):
        if key not in data:
            issues.add(
                (key,), f"field required: the {'XR source' if key == 'xr' else 'robot backend'} section"
            )
    return float(rate)


def _settings_section(data: dict, key: str, cls: type, issues: _Issues) -> Any:
    """A core settings section (``safety:``, ``loop:``, ``frame_mapping:``): its defaults when absent."""
    return build_settings(cls, data.get(key), (key,), issues) if key in data else cls()


def _control_sections(data: dict, located: LocatedData, issues: _Issues, registry: Registry) -> list[Section]:
    control: list[Section] = []
    modes = data.get("control", [])
    if not isinstance(modes, list):
        issues.add(("control",), f"expected a list of control modes, got {modes!r}")
        modes = []
    for i, m in enumerate(modes):
        default = m.get("type", f"mode{i}") if isinstance(m, dict) else f"mode{i}"
        s = _section("control", Kind.CONTROL_MODE, m, ("control", i), located, issues, registry, str(default))
        if s:
            control.append(s)
    names = [s.name for s in control]
    for s in control:
        if names.count(s.name) > 1:
            issues.add(
                s.path + ("name",), f"two control modes are named {s.name!r}; give each a distinct name:"
            )
            break
    return control


def _video_sections(
    data: dict, located: LocatedData, issues: _Issues, registry: Registry
) -> tuple[list[Section], list[Section]]:
    vsources: list[Section] = []
    vsinks: list[Section] = []
    video = data.get("video", {}) or {}
    if not isinstance(video, dict):
        issues.add(("video",), "expected a mapping with sources: and sinks:")
        video = {}
    for key in video:
        if key not in ("sources", "sinks"):
            issues.add(("video", key), f"unknown field {key!r}; choose one of: sources, sinks", key=True)
    for key, kind, out in (("sources", Kind.VIDEO_SOURCE, vsources), ("sinks", Kind.VIDEO_SINK, vsinks)):
        items = video.get(key, []) or []
        if not isinstance(items, list):
            issues.add(("video", key), f"expected a list, got {items!r}")
            continue
        for i, item in enumerate(items):
            default = item.get("type", f"{key}{i}") if isinstance(item, dict) else f"{key}{i}"
            s = _section(
                f"video.{key}", kind, item, ("video", key, i), located, issues, registry, str(default)
            )
            if s:
                out.append(s)
    return vsources, vsinks


@dataclass
class Pipeline:
    """Every piece of a pipeline, constructed but not connected."""

    spec: PipelineSpec
    ctx: BuildContext
    robot: RobotBackend
    xr: XRSource
    modes: list[ControlMode]
    video: VideoHub
    video_sources: list[VideoSource]
    video_sinks: list[VideoSink]
    recorder: Recorder | None
    #: every consumer's controller buttons, owners as dotted paths (``safety.estop_button``)
    buttons: list[ButtonClaim] = field(default_factory=list)


def _construct(section: Section, ctx: BuildContext) -> Any:
    settings = section.settings
    if section.nested:  # built first, so their errors point at their own sections
        built = {name: [_construct(p, ctx) for p in parts] for name, parts in section.nested.items()}
        settings = dataclasses.replace(settings, **built)
    try:
        obj = section.record.factory(settings, ctx)
    except ConfigError as exc:
        raise ConfigError([f"{section.location} {dotted(section.path)}: {i}" for i in exc.issues]) from exc
    except (ValueError, KeyError, FileNotFoundError) as exc:
        msg = exc.args[0] if exc.args else str(exc)
        raise ConfigError(f"{section.location} {dotted(section.path)}: {msg}") from exc
    if hasattr(obj, "name") and not getattr(obj, "name", ""):
        try:
            obj.name = section.name
        except AttributeError:
            pass
    return obj


def _claim_joints(mode: ControlMode, desc: Any, owner: dict[str, str]) -> list[str]:
    """Record ``mode``'s joints in ``owner`` (joint -> mode name); one problem line per kind of clash."""
    unknown = [j for j in mode.owned_joints if j not in desc.joint_names]
    taken: dict[str, list[str]] = {}
    for j in mode.owned_joints:
        if j in owner:
            taken.setdefault(owner[j], []).append(j)
        elif j not in unknown:
            owner[j] = mode.name
    out = []
    if unknown:
        out.append(f"{_joints(unknown)} not of robot {desc.name!r}; it has: {', '.join(desc.joint_names)}")
    for other, joints in taken.items():
        out.append(
            f"control mode {mode.name!r} claims {_joints(joints)} already owned by control mode {other!r}"
        )
    return out


def _joints(names: list[str]) -> str:
    return f"joint {names[0]!r}" if len(names) == 1 else f"{len(names)} joints ({', '.join(names)})"


def build_pipeline(spec: PipelineSpec) -> Pipeline:
    """Construct every piece (robot first, so the others can see its description). Nothing connects.

    Refuses (one located line each) two control modes on one joint or on the base, joints the robot
    lacks, and a controller button claimed by two consumers."""
    ctx = BuildContext(
        pipeline_dir=Path(spec.file).parent if Path(spec.file).exists() else Path.cwd(),
        rate_hz=spec.rate_hz,
        mapping=spec.mapping,
        task=spec.task,
        spec=spec,
    )
    robot: RobotBackend = _construct(spec.robot, ctx)
    ctx.robot = robot
    ctx.description = robot.description
    hub = VideoHub()
    ctx.video = hub
    xr: XRSource = _construct(spec.xr, ctx)
    if spec.located.data.get("publish") is not None:
        xr = _published(xr, ctx)
    sources = []
    for s in spec.video_sources:
        src = _construct(s, ctx)
        src.name = s.name
        hub.add_source(s.name, src)
        sources.append(src)
    sinks = []
    for s in spec.video_sinks:
        sink = _construct(s, ctx)
        hub.add_sink(sink)
        sinks.append(sink)
    recorder = _construct(spec.recorder, ctx) if spec.recorder else None
    modes, problems = _build_modes(spec, ctx, robot)
    buttons = button_claims(spec, modes, recorder)
    problems += _button_clashes(spec, buttons)
    if problems:
        raise ConfigError(problems)
    return Pipeline(spec, ctx, robot, xr, modes, hub, sources, sinks, recorder, [c for c, _ in buttons])


def _published(xr: XRSource, ctx: BuildContext) -> XRSource:
    """``xr`` with its frames also published (``publish: {xr: NAME}``): the remote plugins validate the
    section and publish (the one place where the core names a plugin module)."""
    try:
        remote = importlib.import_module("xrtk.plugins.remote.xr")
    except ImportError as exc:
        raise ConfigError(f"publish: needs the remote plugins (xrtk.plugins.remote): {exc}") from None
    return remote.published(xr, ctx)


def _build_modes(
    spec: PipelineSpec, ctx: BuildContext, robot: RobotBackend
) -> tuple[list[ControlMode], list[str]]:
    """The control modes, and one located line per joint (or base) clash."""
    modes: list[ControlMode] = []
    owner: dict[str, str] = {}
    base_owner = None
    problems: list[str] = []
    for s in spec.control:
        mode = _construct(s, ctx)
        mode.name = s.name
        problems.extend(
            f"{s.location} {dotted(s.path)}: {p}" for p in _claim_joints(mode, robot.description, owner)
        )
        if mode.owns_base:
            if base_owner:
                problems.append(
                    f"{s.location} {dotted(s.path)}: control mode {s.name!r} drives the base, "
                    f"already driven by {base_owner!r}"
                )
            base_owner = s.name
        modes.append(mode)
    return modes, problems


def button_claims(
    spec: PipelineSpec, modes: list[ControlMode], recorder: Recorder | None
) -> list[tuple[ButtonClaim, PathKey]]:
    """Every consumer's button claims (the safety layer's e-stop, the control modes, the recorder), each
    with its owner made the dotted path of its setting, and that path."""
    consumers: list[tuple[PathKey, list[ButtonClaim]]] = [(("safety",), spec.safety.claimed_buttons())]
    consumers += [(s.path, m.claimed_buttons()) for s, m in zip(spec.control, modes)]
    if recorder is not None and spec.recorder is not None:
        consumers.append((spec.recorder.path, recorder.claimed_buttons()))
    out = []
    for section, owned in consumers:
        for c in owned:
            path = section + (c.owner,)
            out.append((dataclasses.replace(c, owner=dotted(path)), path))
    return out


def _button_clashes(spec: PipelineSpec, claims: list[tuple[ButtonClaim, PathKey]]) -> list[str]:
    """One located line per controller button claimed twice, at the last claim written in the file
    (else at the last claim's section)."""
    where = {c.owner: path for c, path in claims}
    out = []
    for group in clashes([c for c, _ in claims]):
        paths = [where[c.owner] for c in group]
        written = [p for p in paths if p in spec.located.locations]
        path = (written or paths)[-1]
        out.append(f"{spec.located.locate(path)} {dotted(path)}: {clash_message(group)}")
    return out
