"""Every hook xrtk calls. One registration hook per kind; each returns a list of records.

A plugin is a module (or object) named by an entry point in the ``xrtk`` group that implements
some of these with ``@xrtk.hookimpl``. Hooks return classes, never live devices, and are called
once when the registry loads; the control loop never calls a hook.

Records check their own fields when they are made (a ``TypeError`` naming the field), against the
annotations below: the type, and for ``Annotated`` fields the :class:`Check` it carries.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Annotated, Any, Union

import pluggy

PROJECT = "xrtk"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


class Kind(str, Enum):
    """What a registered piece is, spelled as pipelines' errors and ``xrtk list-plugins --kind`` write it."""

    XR_SOURCE = "xr-source"
    CONTROL_MODE = "control-mode"
    ROBOT = "robot"
    VIDEO_SOURCE = "video-source"
    VIDEO_SINK = "video-sink"
    RECORDER = "recorder"
    #: a plugin module (an entry point) that failed or was blocked: it registered nothing
    MODULE = "module"

    def __str__(self) -> str:
        return str(self.value)


@dataclass(frozen=True)
class Check:
    """A field's condition beyond its type, named as an error writes it: ``Annotated[str, NAME]``."""

    test: Callable[[Any], bool]
    expected: str


NAME = Check(lambda v: isinstance(v, str) and v != "", "a non-empty string")
SETTINGS_MODEL = Check(
    lambda v: isinstance(v, type) and dataclasses.is_dataclass(v), "a dataclass (the settings model)"
)


def no_arguments(parser: Any) -> None:
    """The default ``add_arguments``: the command takes no options of its own."""


def _conforms(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Annotated:
        return all(c.test(value) for c in args[1:] if isinstance(c, Check))
    if origin in (Union, types.UnionType):
        return any(_conforms(value, a) for a in args)
    if hint is type(None):
        return value is None
    if origin is Callable:
        return callable(value)
    if origin is tuple:
        return isinstance(value, tuple) and all(_conforms(v, args[0]) for v in value)
    return isinstance(value, hint) if isinstance(hint, type) else True


def _expected(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Annotated:
        return " and ".join(c.expected for c in args[1:] if isinstance(c, Check))
    if origin in (Union, types.UnionType):
        return " or ".join(_expected(a) for a in args)
    if origin is tuple:
        return f"a tuple of {_expected(args[0]).removeprefix('a ')}s"
    names = {type(None): "None", str: "a string", type: "a class", Callable: "a callable"}
    return names.get(origin or hint, f"a {getattr(hint, '__name__', hint)}")


class _Record:
    """Checks a frozen record's fields against their annotations when it is made."""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self), include_extras=True)
        problems = [
            f"{f.name}: expected {_expected(hints[f.name])}, got {getattr(self, f.name)!r}"
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
            if not _conforms(getattr(self, f.name), hints[f.name])
        ]
        if problems:
            raise TypeError(f"{type(self).__name__} {getattr(self, 'name', '?')!r}: {'; '.join(problems)}")


@dataclass(frozen=True)
class Plugin(_Record):
    """A registration record: one concrete piece a pipeline can name by ``type:``.

    ``factory`` is called as ``factory(settings, ctx)``; ``settings`` is a dataclass type whose
    fields are the YAML keys (its defaults are the documented defaults); ``summary`` is one line.
    ``requires`` lists Python modules needed only at ``connect()`` (hardware SDKs); ``extra`` names
    the pip extra of the plugin's own distribution that installs them (``pip install "dist[extra]"``),
    or ``distributions`` the pip requirements that do (``("pyserial>=3.5",)``: a module's name is not
    always its distribution's). The registry reports missing modules without importing them.
    """

    name: Annotated[str, NAME]
    factory: Callable[..., Any]
    settings: Annotated[type, SETTINGS_MODEL]
    summary: str
    requires: tuple[str, ...] = ()
    extra: str | None = None
    distributions: tuple[str, ...] = ()


@dataclass(frozen=True)
class Command(_Record):
    """A CLI sub-command: ``xrtk NAME ...``. ``add_arguments(parser)`` then ``run(args) -> exit code``."""

    name: Annotated[str, NAME]
    help: str
    add_arguments: Callable[[Any], None]
    run: Callable[[Any], int]


@dataclass(frozen=True)
class Benchmark(_Record):
    """A benchmark: ``xrtk bench NAME``. ``run(args)`` returns a result dict with a ``rows`` table."""

    name: Annotated[str, NAME]
    summary: str
    run: Callable[[Any], dict]
    add_arguments: Callable[[Any], None] = no_arguments


@hookspec
def xrtk_xr_sources() -> list[Plugin]:
    """XR sources: classes implementing :class:`xrtk.interfaces.XRSource`."""


@hookspec
def xrtk_control_modes() -> list[Plugin]:
    """Control modes: classes implementing :class:`xrtk.interfaces.ControlMode`."""


@hookspec
def xrtk_robot_backends() -> list[Plugin]:
    """Robot backends: classes implementing :class:`xrtk.interfaces.RobotBackend`."""


@hookspec
def xrtk_video_sources() -> list[Plugin]:
    """Video sources: classes implementing :class:`xrtk.interfaces.VideoSource`."""


@hookspec
def xrtk_video_sinks() -> list[Plugin]:
    """Video sinks: classes implementing :class:`xrtk.interfaces.VideoSink`."""


@hookspec
def xrtk_recorders() -> list[Plugin]:
    """Recorders: classes implementing :class:`xrtk.interfaces.Recorder`."""


@hookspec
def xrtk_cli_commands() -> list[Command]:
    """Extra ``xrtk`` sub-commands."""


@hookspec
def xrtk_benchmarks() -> list[Benchmark]:
    """Benchmarks run by ``xrtk bench NAME``."""


#: hook name -> the kind of the Plugin records it returns
KINDS: dict[str, Kind] = {
    "xrtk_xr_sources": Kind.XR_SOURCE,
    "xrtk_control_modes": Kind.CONTROL_MODE,
    "xrtk_robot_backends": Kind.ROBOT,
    "xrtk_video_sources": Kind.VIDEO_SOURCE,
    "xrtk_video_sinks": Kind.VIDEO_SINK,
    "xrtk_recorders": Kind.RECORDER,
}

#: every hook's name -> the record type its list holds (read from the spec's return annotation)
HOOKS: dict[str, type] = {
    name: typing.get_args(typing.get_type_hints(spec)["return"])[0]
    for name, spec in sorted(globals().items())
    if callable(spec) and hasattr(spec, f"{PROJECT}_spec")
}
