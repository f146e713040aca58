"""``xrtk sdk-run SCRIPT [ARGS]``: the script runs as __main__ with its argv, ``import xrobotoolkit_sdk``
gives the compat module (even beside an installed official wheel), exit codes and exceptions pass
through, a missing script is a one-line error, and the process is left as it was."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from xrtk.compat.commands import run_script

CLI = "import sys; from xrtk.cli import main; sys.exit(main())"


@pytest.fixture
def loopback(tmp_path, monkeypatch):
    monkeypatch.setenv("XRTK_SDK_BIND", "127.0.0.1")
    monkeypatch.setenv("XRTK_SDK_PORT", "0")
    monkeypatch.setenv("XRTK_SDK_DISCOVERY", "0")
    return tmp_path


def script(tmp_path: Path, body: str, name: str = "user_script.py") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(body))
    return p


def test_the_script_sees_its_argv_main_and_the_compat_module(loopback):
    out = loopback / "seen.json"
    s = script(
        loopback,
        f"""
        import json, sys
        import xrobotoolkit_sdk as xrt
        xrt.init()
        seen = {{"argv": sys.argv, "name": __name__, "module": xrt.__name__,
                "path0": sys.path[0], "pose": xrt.get_headset_pose()}}
        with open({str(out)!r}, "w") as f:
            json.dump(seen, f)
        xrt.close()
        """,
    )
    before = (list(sys.argv), list(sys.path), sys.modules.get("xrobotoolkit_sdk"))
    assert run_script(s, ["--flag", "value", "-h"]) == 0
    seen = json.loads(out.read_text())
    assert seen["argv"] == [str(s), "--flag", "value", "-h"]
    assert seen["name"] == "__main__"
    assert seen["module"] == "xrtk.compat.xrobotoolkit_sdk"
    assert seen["path0"] == str(s.resolve().parent)
    assert seen["pose"] == [0.0] * 7
    assert (list(sys.argv), list(sys.path), sys.modules.get("xrobotoolkit_sdk")) == before


@pytest.mark.parametrize(
    ("body", "code"),
    [("import sys\nsys.exit(3)\n", 3), ("import sys\nsys.exit()\n", 0), ("raise SystemExit(None)\n", 0)],
)
def test_exit_codes_pass_through(tmp_path, body, code):
    assert run_script(script(tmp_path, body), []) == code


def test_an_exception_is_shown_as_python_shows_it(tmp_path, capsys):
    s = script(tmp_path, "def go():\n    raise ValueError('bad grip value')\n\ngo()\n")
    assert run_script(s, []) == 1
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):")
    assert "ValueError: bad grip value" in err and str(s) in err
    assert "runpy" not in err and "commands.py" not in err  # the script's frames only


def test_a_syntax_error_in_the_script(tmp_path, capsys):
    assert run_script(script(tmp_path, "def broken(:\n"), []) == 1
    err = capsys.readouterr().err
    assert "SyntaxError" in err and "user_script.py" in err and "runpy" not in err


def test_a_string_exit_prints_it_and_exits_1(tmp_path, capsys):
    assert run_script(script(tmp_path, "import sys\nsys.exit('no headset here')\n"), []) == 1
    assert capsys.readouterr().err.strip() == "no headset here"


def test_a_server_the_script_left_running_is_stopped(loopback):
    from xrtk.compat import xrobotoolkit_sdk as compat

    s = script(loopback, "import xrobotoolkit_sdk as xrt\nxrt.init()\n")  # no close()
    assert run_script(s, []) == 0
    assert compat._session is None  # stopped: a later init() may bind the port again


def test_cli_runs_the_script_with_its_exit_code(loopback):
    s = script(loopback, "import sys, xrobotoolkit_sdk\nprint(xrobotoolkit_sdk.__name__)\nsys.exit(5)\n")
    env = {**os.environ, "XRTK_SDK_PORT": "0"}
    r = subprocess.run(
        [sys.executable, "-c", CLI, "sdk-run", str(s), "--debug"],  # --debug: the script's own argument
        cwd=loopback,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 5, r.stderr
    assert r.stdout.strip() == "xrtk.compat.xrobotoolkit_sdk"


def test_cli_a_missing_script_is_a_one_line_error(tmp_path):
    r = subprocess.run(
        [sys.executable, "-c", CLI, "sdk-run", str(tmp_path / "nope.py"), "x"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stderr.strip() == f"xrtk: error: sdk-run: {tmp_path / 'nope.py'}: no such script"


def test_missing_script_in_process_raises_config_error(tmp_path):
    from xrtk.errors import ConfigError

    with pytest.raises(ConfigError, match="no such script"):
        run_script(tmp_path / "absent.py", [])
