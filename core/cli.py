"""The ``xrtk`` command line. Sub-commands come from plugins (``xrtk_cli_commands``) too.

User-facing errors print one line (``xrtk: error: ...``) and exit 2; ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import textwrap
from pathlib import Path
from typing import Any, NoReturn

from xrtk import __version__
from xrtk.errors import ConfigError, XrtkError
from xrtk.hookspecs import KINDS, Command, Kind
from xrtk.registry import BLOCK_ENV, Registry, default_registry
from xrtk.stats import format_table

#: tables fit this many columns (or a narrower terminal) unless --wide
TABLE_WIDTH = 100


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``xrtk run: error: ... (see xrtk run --help)``, exit 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def table_width(args: argparse.Namespace) -> int | None:
    """The width tables must fit: none with ``--wide``, else 100 columns or a narrower terminal."""
    if getattr(args, "wide", False):
        return None
    if sys.stdout.isatty():
        return min(TABLE_WIDTH, shutil.get_terminal_size((TABLE_WIDTH, 24)).columns)
    return TABLE_WIDTH


def _global_prefix(argv: list[str]) -> list[str]:
    """The arguments before the command: options after it are the command's (or its script's)."""
    for i, arg in enumerate(argv):
        if not arg.startswith("-"):
            if i == 0 or argv[i - 1] != "--block":
                return argv[:i]
    return argv


def _pre_parse(argv: list[str]) -> argparse.Namespace:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--block", action="append", default=[])
    pre.add_argument("--debug", action="store_true")
    ns, _ = pre.parse_known_args(_global_prefix(argv))
    return ns


def build_parser(registry: Registry) -> argparse.ArgumentParser:
    parser = Parser(
        prog="xrtk",
        description="Teleoperate robots from XR headsets and record demonstrations.",
        epilog=f"Block plugins by name with --block NAME or {BLOCK_ENV}=a,b.",
    )
    parser.add_argument("--version", action="version", version=f"xrtk {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    parser.add_argument(
        "--block",
        action="append",
        default=[],
        metavar="NAME",
        help="do not load this plugin (entry-point or plugin name); repeatable",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_plugin_listing(sub)
    _add_pipeline_commands(sub)
    _add_benchmarks(sub, registry)
    _add_plugin_commands(sub, registry)
    return parser


def _add_plugin_listing(sub: Any) -> None:
    """``xrtk list-plugins`` and ``xrtk describe``."""
    kinds = [str(k) for k in KINDS.values()]
    wide = {"action": "store_true", "help": f"do not wrap the table to {TABLE_WIDTH} columns"}
    lp = sub.add_parser(
        "list-plugins", help="list every plugin found, with its distribution, version and status"
    )
    lp.add_argument("--json", action="store_true", help="print JSON instead of a table")
    lp.add_argument("--kind", choices=kinds, help="only this kind")
    lp.add_argument("--wide", **wide)
    lp.set_defaults(func=cmd_list_plugins)

    de = sub.add_parser(
        "describe", help="show a plugin's settings: every field with its type, default and meaning"
    )
    de.add_argument("name", help="plugin name, e.g. synthetic, arm-ik, mujoco")
    de.add_argument("--kind", choices=kinds, help="disambiguate when several kinds share the name")
    de.add_argument("--wide", **wide)
    de.set_defaults(func=cmd_describe)


def _add_pipeline_commands(sub: Any) -> None:
    """``xrtk validate``, ``xrtk run`` and ``xrtk pipelines``."""
    from xrtk.runcmd import add_run_arguments, add_validate_arguments, cmd_pipelines, cmd_run, cmd_validate

    va = sub.add_parser("validate", help="check a pipeline file without connecting any device")
    add_validate_arguments(va)
    va.set_defaults(func=cmd_validate)

    ru = sub.add_parser("run", help="run a pipeline (default: the shipped simulated dual-arm demo)")
    add_run_arguments(ru)
    ru.set_defaults(func=cmd_run)

    pl = sub.add_parser("pipelines", help="list the shipped pipelines")
    pl.set_defaults(func=cmd_pipelines)


def _add_benchmarks(sub: Any, registry: Registry) -> None:
    """``xrtk bench NAME`` for every benchmark a plugin registered."""
    be = sub.add_parser("bench", help="run a benchmark side by side with its baseline")
    bsub = be.add_subparsers(dest="bench", metavar="NAME")
    for name, b in sorted(registry.benchmarks.items()):
        bp = bsub.add_parser(name, help=b.summary)
        bp.add_argument(
            "--json", metavar="FILE", help="also write the results as JSON to FILE ('-' for stdout)"
        )
        b.add_arguments(bp)
        bp.set_defaults(func=_bench_runner(b))

    def usage(args: argparse.Namespace) -> int:
        be.print_help()
        return 2

    be.set_defaults(func=usage)


def _add_plugin_commands(sub: Any, registry: Registry) -> None:
    """A sub-command per ``Command`` record; one named like a builtin is not offered (a warning says so)."""
    for name, c in sorted(registry.commands.items()):
        if name in sub.choices:
            source = registry.sources[(Command, name)]
            print(
                f"xrtk: warning: the command {name!r} of {source} is not offered: xrtk has a command of that name",
                file=sys.stderr,
            )
            continue
        cp = sub.add_parser(name, help=c.help, description=c.help)
        c.add_arguments(cp)
        if cp.get_default("func") is None:
            cp.set_defaults(func=c.run)


def _check_writable(path: str | None) -> None:
    """A one-line error now when ``--json FILE`` could not be written after the benchmark."""
    if not path or path == "-":
        return
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if target.is_dir():
        raise ConfigError(f"--json {path}: is a folder; give a file name")
    if not folder.is_dir():
        raise ConfigError(f"--json {path}: folder {folder} does not exist")
    if not os.access(target if target.exists() else folder, os.W_OK):
        raise ConfigError(f"--json {path}: not writable")


def _bench_runner(b: Any):
    def run(args: argparse.Namespace) -> int:
        _check_writable(getattr(args, "json", None))  # before a run of minutes, not after it
        result = b.run(args)
        rows = result.get("rows", [])
        print(f"xrtk bench {b.name}: {b.summary}")
        if result.get("machine"):
            print(f"machine: {result['machine']}")
        print(format_table(rows, result.get("columns")))
        for note in result.get("notes", []):
            print(note)
        if getattr(args, "json", None):
            text = json.dumps(result, indent=2, default=str)
            if args.json == "-":
                print(text)
            else:
                with open(args.json, "w", encoding="utf-8") as fh:
                    fh.write(text + "\n")
        return int(result.get("exit_code", 0))

    return run


def cmd_list_plugins(args: argparse.Namespace) -> int:
    reg: Registry = args.registry
    rows = [
        r
        for r in reg.rows
        if not args.kind or r.kind == args.kind or (r.kind is Kind.MODULE and r.status != "active")
    ]
    rows.sort(key=lambda r: (r.kind, r.name))
    if args.json:
        print(json.dumps([r.as_dict() for r in rows], indent=2))
        return 0
    table = []
    for r in rows:
        note = f"{r.summary} [{r.needs}]" if r.missing else (r.error or r.summary)
        table.append(
            {
                "name": r.name,
                "kind": r.kind,
                "distribution": r.distribution,
                "version": r.version,
                "status": r.status,
                "summary": note,
            }
        )
    columns = ["name", "kind", "distribution", "version", "status", "summary"]
    print(format_table(table, columns, max_width=table_width(args)))
    return 0


def cmd_describe(args: argparse.Namespace) -> int:
    from xrtk.errors import PluginError
    from xrtk.settings import field_docs, yaml_value

    reg: Registry = args.registry
    found = [
        r
        for r in reg.rows
        if r.name == args.name and r.record is not None and (not args.kind or r.kind == args.kind)
    ]
    if not found:
        raise PluginError(f"no plugin named {args.name!r}; see xrtk list-plugins")
    width = table_width(args)

    def say(text: str) -> None:
        print(textwrap.fill(text, width, subsequent_indent="    ") if width else text)

    for info in found:
        rec = info.record
        assert rec is not None
        say(f"{info.name} ({info.kind}, {info.distribution} {info.version}): {rec.summary}")
        doc = (rec.settings.__doc__ or "").strip().splitlines()
        if doc and not doc[0].startswith(rec.settings.__name__ + "("):  # not the dataclass's generated one
            say(f"  {doc[0]}")
        if info.missing:
            say(f"  {info.needs}")
        rows = [
            {"field": n, "type": t, "default": yaml_value(d), "meaning": m}
            for n, t, d, m in field_docs(rec.settings)
        ]
        columns = ["field", "type", "default", "meaning"]
        print(
            format_table(rows, columns, max_width=width, wrap=("type", "default", "meaning"))
            if rows
            else "  (no settings)"
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = _pre_parse(argv)
    logging.basicConfig(
        level=logging.DEBUG if pre.debug else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    logging.getLogger("xrtk").setLevel(logging.DEBUG if pre.debug else logging.INFO)
    try:
        registry = default_registry(pre.block)
        for conflict in registry.conflicts:
            print(f"xrtk: warning: {conflict}", file=sys.stderr)
        parser = build_parser(registry)
        args = parser.parse_args(argv)
        args.registry = registry
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
        return rc
    except BrokenPipeError:
        return _reader_gone()
    except XrtkError as exc:
        if pre.debug:
            raise
        for line in str(exc).splitlines() or [type(exc).__name__]:
            print(f"xrtk: error: {line}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if pre.debug:
            raise
        print(
            f"xrtk: error: unexpected {type(exc).__name__}: {exc} (run with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


def _reader_gone() -> int:
    """stdout's reader went away (``xrtk describe x | head``): stop quietly, as unix tools do (128 + SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail again
    except (OSError, ValueError):
        pass
    return 141


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
