"""Every hook xrtk calls. One registration hook per kind; each returns a list of records.

A plugin is a module (or object) named by an entry point in the ``xrtk`` group that implements
some of these with ``@xrtk.hookimpl``. Hooks return classes, never live devices, and are called
once when the registry loads; the control loop never calls a hook.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import pluggy

PROJECT = "xrtk"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@dataclass(frozen=True)
class Plugin:
    """A registration record: one concrete piece a pipeline can name by ``type:``.

    ``factory`` is called as ``factory(settings, ctx)``; ``settings`` is a dataclass type whose
    fields are the YAML keys (its defaults are the documented defaults); ``summary`` is one line.
    ``requires`` lists Python modules needed only at ``connect()`` (hardware SDKs); ``extra`` names
    the pip extra of the plugin's own distribution that installs them (``pip install "dist[extra]"``),
    or ``distributions`` the pip requirements that do (``("pyserial>=3.5",)``: a module's name is not
    always its distribution's). The registry reports missing modules without importing them.
    """

    name: str
    factory: Callable[..., Any]
    settings: type
    summary: str
    requires: tuple[str, ...] = ()
    extra: str | None = None
    distributions: tuple[str, ...] = ()


@dataclass(frozen=True)
class Command:
    """A CLI sub-command: ``xrtk NAME ...``. ``add_arguments(parser)`` then ``run(args) -> exit code``."""

    name: str
    help: str
    add_arguments: Callable[[Any], None]
    run: Callable[[Any], int]


@dataclass(frozen=True)
class Benchmark:
    """A benchmark: ``xrtk bench NAME``. ``run(args)`` returns a result dict with a ``rows`` table."""

    name: str
    summary: str
    run: Callable[[Any], dict]
    add_arguments: Callable[[Any], None] = field(default=lambda parser: None)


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


#: hook name -> the kind it registers (as shown by ``xrtk list-plugins --kind``)
KINDS: dict[str, str] = {
    "xrtk_xr_sources": "xr-source",
    "xrtk_control_modes": "control-mode",
    "xrtk_robot_backends": "robot",
    "xrtk_video_sources": "video-source",
    "xrtk_video_sinks": "video-sink",
    "xrtk_recorders": "recorder",
}
