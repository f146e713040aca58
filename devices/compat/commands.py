"""``xrtk sdk-run SCRIPT [ARGS]``: an unchanged script written for the official ``xrobotoolkit_sdk``,
run against xrtk's compat module (:mod:`xrtk.compat.xrobotoolkit_sdk`) instead.

The script runs in this process as ``__main__`` (``runpy.run_path``) with ``sys.argv`` = [SCRIPT,
*ARGS] and its own folder first on ``sys.path``, as ``python SCRIPT ARGS`` would run it, except
that ``import xrobotoolkit_sdk`` yields the compat module (it is put into ``sys.modules``, so an
installed official wheel is not loaded). The exit code is the script's: ``sys.exit(n)`` passes
through, an exception prints its traceback and exits 1 (as Python does), Ctrl-C 130. A server the
script left running (no ``close()``) is stopped at the end. Settings: the ``XRTK_SDK_*``
environment variables of the compat module. Child processes the script starts with ``spawn`` do
not inherit the replacement.
"""

from __future__ import annotations

import argparse
import os
import runpy
import sys
import traceback
from pathlib import Path

from xrtk.errors import ConfigError
from xrtk.hookspecs import Command, hookimpl

MODULE = "xrobotoolkit_sdk"


def run_script(script: str | os.PathLike[str], args: list[str]) -> int:
    """Run ``script`` with ``args`` and the compat module as ``xrobotoolkit_sdk``; its exit code."""
    from xrtk.compat import xrobotoolkit_sdk as compat

    path = Path(script)
    if not path.is_file():
        raise ConfigError([f"sdk-run: {script}: no such script"])
    saved_argv, saved_path = sys.argv, list(sys.path)
    saved_module = sys.modules.get(MODULE)
    sys.argv = [str(path), *args]
    sys.path.insert(0, str(path.resolve().parent))
    sys.modules[MODULE] = compat
    try:
        runpy.run_path(str(path), run_name="__main__")
        return 0
    except SystemExit as exc:
        return _exit_code(exc.code)
    except KeyboardInterrupt:
        return 130
    except BaseException:  # noqa: BLE001 - the script's own error: shown as Python shows it
        _print_script_traceback(path)
        return 1
    finally:
        compat.close()
        sys.argv, sys.path[:] = saved_argv, saved_path
        if saved_module is None:
            sys.modules.pop(MODULE, None)
        else:
            sys.modules[MODULE] = saved_module


def _exit_code(code: object) -> int:
    """``sys.exit(code)`` as the interpreter turns it into a process exit code."""
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def _print_script_traceback(path: Path) -> None:
    """The traceback from the script's first frame on (this module's and runpy's frames left out;
    none at all for an error before the script ran, e.g. its SyntaxError)."""
    etype, value, tb = sys.exc_info()
    while tb is not None and tb.tb_frame.f_code.co_filename != str(path):
        tb = tb.tb_next
    traceback.print_exception(etype, value, tb)


def add_sdk_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("script", help="a Python script that does `import xrobotoolkit_sdk`")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the script's own arguments")


def cmd_sdk_run(args: argparse.Namespace) -> int:
    return run_script(args.script, args.args)


@hookimpl
def xrtk_cli_commands() -> list[Command]:
    return [
        Command(
            "sdk-run",
            "run a script written for the official xrobotoolkit_sdk module against xrtk's headset server "
            "(no PC service, no wheel)",
            add_sdk_run_arguments,
            cmd_sdk_run,
        )
    ]
