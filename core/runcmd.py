"""``xrtk run``, ``xrtk validate`` and ``xrtk pipelines``."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from pathlib import Path
from typing import Any

from xrtk.argtypes import seconds
from xrtk.loop import ControlLoop, format_summary, no_operator_note
from xrtk.pipeline import ConsoleSettings, PipelineSpec, build_pipeline, load_pipeline, shipped_pipelines
from xrtk.yamlpos import dotted

#: the module whose ``Console(loop, settings)`` serves ``--console`` (docs/console.md)
CONSOLE_MODULE = "xrtk.plugins.console.server"


def add_set_argument(
    p: argparse.ArgumentParser, example: str = "robot.viewer=true --set control[0].scale=0.5"
) -> None:
    """The ``--set PATH=VALUE`` option (repeatable) of every command that loads a pipeline."""
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        dest="overrides",
        help=f"override a pipeline field, e.g. --set {example}",
    )


def add_validate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("pipeline", nargs="?", help="a pipeline file or the name of a shipped pipeline")
    add_set_argument(p)


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    add_validate_arguments(p)
    p.add_argument(
        "--duration",
        type=seconds,
        default=0.0,
        metavar="S",
        help="stop after S seconds (default 0: run until Ctrl-C or SIGTERM)",
    )
    p.add_argument("--json-summary", metavar="FILE", help="write the run summary as JSON to FILE")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors")
    p.add_argument(
        "--console", action="store_true", help="serve the operator console in the browser (docs/console.md)"
    )
    p.add_argument(
        "--console-port",
        type=port_number,
        default=None,
        metavar="N",
        help="the console's port (default: the pipeline's console.port, 8090; 0 = any free port)",
    )


def missing_sdk_warnings(spec: PipelineSpec, registry) -> list[str]:
    """One line per plugin of the pipeline whose SDK modules are not installed (it validates, but cannot connect)."""
    top = [spec.xr, spec.robot, *spec.control, *spec.video_sources, *spec.video_sinks]
    sections = [s for sec in top + ([spec.recorder] if spec.recorder else []) for s in sec.walk()]
    out = []
    for sec in sections:  # nested sections too: the parts of a composite robot
        info = next((r for r in registry.rows if r.record is sec.record), None)
        if info is not None and info.missing:
            where = sec.path + ("type",)
            out.append(
                f"{spec.located.locate(where)} {dotted(where)}: {sec.type} cannot connect on this machine: "
                f"{info.needs}"
            )
    return out


def cmd_validate(args: argparse.Namespace) -> int:
    spec = load_pipeline(args.pipeline, args.overrides, args.registry)
    pipe = build_pipeline(spec)
    for line in missing_sdk_warnings(spec, args.registry):
        print(f"xrtk: warning: {line}", file=sys.stderr)
    print(f"{spec.file}: ok")
    print(f"  xr source  {spec.xr.type}")
    print(
        f"  robot      {spec.robot.type} ({pipe.robot.description.name}, {len(pipe.robot.description.joint_names)} joints)"
    )
    for m, s in zip(pipe.modes, spec.control):
        print(
            f"  control    {s.name} ({s.type}): {', '.join(m.owned_joints) or '-'}{' + base' if m.owns_base else ''}"
        )
    for s in spec.video_sources:
        print(f"  video in   {s.name} ({s.type})")
    for s in spec.video_sinks:
        print(f"  video out  {s.name} ({s.type})")
    if spec.recorder:
        print(f"  recorder   {spec.recorder.type}")
    for c in pipe.buttons:
        print(f"  button     {c.button}: {c.owner}" + (f" ({c.purpose})" if c.purpose else ""))
    print(f"  rate       {spec.rate_hz:g} Hz")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    spec = load_pipeline(args.pipeline, args.overrides, args.registry)
    pipe = build_pipeline(spec)
    if not args.quiet:
        print(
            f"xrtk: running {spec.name} ({spec.file}) at {spec.rate_hz:g} Hz"
            + (f" for {args.duration:g} s" if args.duration else "; Ctrl-C stops"),
            flush=True,
        )
    loop = ControlLoop(pipe)
    console = start_console(loop, spec.console, args)
    try:
        summary = loop.run(args.duration)
    finally:
        if console is not None:
            console.stop()
    if console is not None:
        summary["console"] = console.report()
    if not args.quiet:
        print(format_summary(summary), flush=True)
        if console is not None:
            print(format_console(summary["console"]), flush=True)
    note = no_operator_note(summary)
    if note:
        print(f"xrtk: warning: {note}", file=sys.stderr)
    if args.json_summary:
        Path(args.json_summary).write_text(
            json.dumps(summary, indent=2, default=str) + "\n", encoding="utf-8"
        )
    return 0


def format_console(report: dict[str, Any]) -> str:
    """The summary's console line: the actions taken from the page, connections."""
    actions = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in report["actions"].items())
    extra = f", refused {report['refused_connections']}" if "refused_connections" in report else ""
    return f"  console: {report['url']}: {actions}; pages at once {report['clients_max']}{extra}"


def port_number(text: str) -> int:
    """A TCP port, 0..65535 (0: any free port)."""
    try:
        n = int(text)
    except ValueError:
        n = -1
    if not 0 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {text!r}")
    return n


def start_console(loop: ControlLoop, settings: ConsoleSettings, args: argparse.Namespace) -> Any:
    """The operator console of ``loop`` when ``--console`` or ``console.enabled`` asks for it (its URL
    printed as ``console: URL``), else None."""
    if not (args.console or settings.enabled or args.console_port is not None):
        return None
    if args.console_port is not None:
        settings = dataclasses.replace(settings, port=args.console_port)
    # the console is a plugin package (viser, trimesh); the core names it but never imports it eagerly
    console = importlib.import_module(CONSOLE_MODULE).Console(loop, settings)
    url = console.start()
    print(f"console: {url}", flush=True)
    return console


def cmd_pipelines(args: argparse.Namespace) -> int:
    for name, path in shipped_pipelines().items():
        first = ""
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.startswith("description:"):
                first = line.split(":", 1)[1].strip().strip('"')
                break
        print(f"{name:<20} {first}")
    return 0
