"""The command line's manners: one-line errors, tables that fit 100 columns, YAML defaults, quiet pipes."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import traceback
from dataclasses import dataclass

import pytest

import xrtk.cli
from xrtk.cli import main
from xrtk.errors import ConfigError
from xrtk.hookspecs import KINDS, Command, Kind, Plugin, hookimpl
from xrtk.interfaces import RobotBackend
from xrtk.registry import Registry, default_registry
from xrtk.settings import setting


def lines_of(text: str) -> list[str]:
    return text.rstrip("\n").splitlines()


def test_list_plugins_fits_100_columns_unless_wide(capsys):
    assert main(["list-plugins"]) == 0
    narrow = lines_of(capsys.readouterr().out)
    assert max(map(len, narrow)) <= 100
    assert main(["list-plugins", "--wide"]) == 0
    wide = lines_of(capsys.readouterr().out)
    assert max(map(len, wide)) > 100 and len(wide) < len(narrow)  # the same rows, summaries unwrapped
    names = [ln.split()[0] for ln in wide[2:]]
    assert all(any(ln.startswith(n + " ") for ln in narrow) for n in names)


def test_an_unknown_kind_is_an_error_listing_the_kinds(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["list-plugins", "--kind", "robots"])
    err = lines_of(capsys.readouterr().err)
    assert exc.value.code == 2 and len(err) == 1
    assert "invalid choice: 'robots'" in err[0] and "'robot'" in err[0] and "'xr-source'" in err[0]


def describe_defaults(name: str, capsys) -> dict[str, str]:
    """field -> default column of ``xrtk describe NAME`` (first line of each row)."""
    assert main(["describe", name]) == 0
    out = lines_of(capsys.readouterr().out)
    assert max(map(len, out)) <= 100
    header = next(i for i, ln in enumerate(out) if ln.startswith("field "))
    start, end = out[header].index("default"), out[header].index("meaning")
    return {ln.split()[0]: ln[start:end].strip() for ln in out[header + 2 :] if ln and not ln.startswith(" ")}


def test_describe_shows_yaml_defaults_and_nested_settings(capsys):
    ik = describe_defaults("arm-ik", capsys)
    assert ik["sides"] == "null" and ik["backend"] == "placo" and ik["arms"] == "{}"
    assert ik["arms.<name>.gripper"] == "true" and ik["arms.<name>.links"] == "[]"
    assert {"arms.<name>.scale", "arms.<name>.elbow.weight", "arms.<name>.links[].frame"} <= set(ik)
    synthetic = describe_defaults("synthetic", capsys)
    assert synthetic["hands"] == "true" and synthetic["amplitude"] == "[0.08, 0.06, 0.08]"


def test_argument_errors_are_one_line(capsys):
    for argv, want in [
        (
            ["run", "--duration", "-5"],
            "xrtk run: error: argument --duration: must be a number of seconds >= 0",
        ),
        (
            ["bench", "control", "--ticks", "0"],
            "xrtk bench control: error: argument --ticks: must be at least 1",
        ),
        (
            ["xr", "monitor", "--interval", "0"],
            "xrtk xr monitor: error: argument --interval: must be a number of",
        ),
    ]:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = lines_of(capsys.readouterr().err)
        assert exc.value.code == 2 and len(err) == 1 and err[0].startswith(want), err


def test_run_duration_zero_is_documented_as_until_ctrl_c(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "default 0: run until Ctrl-C" in " ".join(capsys.readouterr().out.split())


class _Boom:
    @hookimpl
    def xrtk_cli_commands(self):
        def run(args):
            raise RuntimeError("a bug")

        return [Command("boom", "raises", lambda p: None, run)]


def test_an_unexpected_error_is_one_line_and_debug_shows_it(monkeypatch, capsys):
    reg = Registry()
    reg.register(_Boom(), name="tests:boom")
    monkeypatch.setattr(xrtk.cli, "default_registry", lambda blocked=(): reg)
    assert main(["boom"]) == 1
    assert lines_of(capsys.readouterr().err) == [
        "xrtk: error: unexpected RuntimeError: a bug (run with --debug for the traceback)"
    ]
    with pytest.raises(RuntimeError, match="a bug"):
        main(["--debug", "boom"])


@pytest.mark.parametrize("argv", [["describe", "arm-ik"], ["list-plugins"]])
def test_a_closed_pipe_ends_quietly(argv):
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before xrtk writes a byte (`xrtk describe arm-ik | head -0`)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "xrtk.cli", *argv],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        os.close(write_end)
    assert proc.returncode == 141 and proc.stderr == ""


@dataclass
class _SerialSettings:
    port: str = setting("/dev/ttyUSB0", "serial device")


class _SerialArm(RobotBackend):
    description = read = write = None  # never built: only listed


class _SerialPlugins:
    @hookimpl
    def xrtk_robot_backends(self):
        return [
            Plugin(
                "serial-arm",
                _SerialArm,
                _SerialSettings,
                "an arm on a serial port",
                requires=("serial_not_installed_here",),
                distributions=("pyserial>=3.5",),
            ),
            Plugin(
                "extra-arm",
                _SerialArm,
                _SerialSettings,
                "an arm whose SDK is an extra",
                requires=("serial_not_installed_here",),
                extra="serial",
            ),
            Plugin(
                "bare-arm",
                _SerialArm,
                _SerialSettings,
                "an arm naming only a module",
                requires=("serial_not_installed_here",),
            ),
        ]


def test_a_missing_module_hint_names_a_distribution_not_the_module(monkeypatch, capsys):
    reg = Registry()
    reg.register(_SerialPlugins(), name="toy:serial", distribution="xrtk-toy-serial", version="1.0")
    monkeypatch.setattr(xrtk.cli, "default_registry", lambda blocked=(): reg)
    assert main(["list-plugins", "--json"]) == 0
    install = {r["name"]: r["install"] for r in json.loads(capsys.readouterr().out)}
    assert install == {
        "serial-arm": 'pip install "pyserial>=3.5"',
        "extra-arm": 'pip install "xrtk-toy-serial[serial]"',
        "bare-arm": "no pip distribution is named for it (see the documentation of xrtk-toy-serial)",
    }
    assert main(["describe", "serial-arm"]) == 0
    assert 'needs serial_not_installed_here: pip install "pyserial>=3.5"' in capsys.readouterr().out


def test_validate_warns_when_a_plugins_sdk_is_missing(tmp_path, capsys):
    from xrtk.errors import MissingDependencyError

    info = default_registry().info(Kind.ROBOT, "ur")
    if info is None or not info.missing:
        pytest.skip("the UR SDK is installed here")
    pipe = tmp_path / "cell.yaml"
    pipe.write_text("xr: {type: synthetic}\nrobot:\n  type: ur\ncontrol: []\n")
    assert main(["validate", str(pipe)]) == 0
    out = capsys.readouterr()
    assert out.out.startswith(f"{pipe}: ok")
    (warning,) = lines_of(out.err)
    assert warning == (
        f"xrtk: warning: {pipe}:3:9 robot.type: ur cannot connect on this machine: "
        f'needs rtde_control, rtde_receive: pip install "xrtk[ur]"'
    )
    assert 'pip install "xrtk[ur]"' in str(MissingDependencyError("rtde_control", "ur"))


def test_a_run_without_a_headset_says_so(capsys, tmp_path):
    summary = tmp_path / "s.json"
    over = ["xr.bind=127.0.0.1", "xr.port=0", "xr.discovery=false", "loop.start_timeout_s=0.05"]
    argv = ["run", "pico", "--duration", "0.3", "--json-summary", str(summary)]
    assert main([*argv, *(a for o in over for a in ("--set", o))]) == 0
    out, err = capsys.readouterr()
    note = "no headset ever connected: the robot held still (xrtk doctor shows the address to enter)"
    assert f"  xr: {note}" in out and f"xrtk: warning: {note}" in err
    assert "position_error_mm_mean: n/a" in out and "0.0 mm" not in out
    s = json.loads(summary.read_text())
    assert (
        s["waiting_xr_ticks"] == s["ticks"] > 0
        and s["stale_xr_ticks"] == 0
        and s["xr"]["ever_connected"] is False
    )


@dataclass
class _PickySettings:
    gain: float = setting(1.0, "a gain the constructor rejects")


class _PickyArm(RobotBackend):
    description = read = write = None  # never built: the constructor refuses

    def __init__(self, settings, ctx):
        _reject(settings.gain)


def _reject(gain: float) -> None:
    raise ValueError(f"gain {gain} does not suit this arm")


class _PickyPlugins:
    @hookimpl
    def xrtk_robot_backends(self):
        return [Plugin("picky-arm", _PickyArm, _PickySettings, "an arm whose constructor says no")]


def test_a_constructor_error_is_one_located_line_and_debug_shows_its_cause(monkeypatch, capsys, tmp_path):
    import xrtk.devices.synthetic

    reg = Registry()
    reg.register(xrtk.devices.synthetic, name="xrtk:synthetic")
    reg.register(_PickyPlugins(), name="tests:picky")
    monkeypatch.setattr(xrtk.cli, "default_registry", lambda blocked=(): reg)
    pipe = tmp_path / "p.yaml"
    pipe.write_text("xr: {type: synthetic}\nrobot: {type: picky-arm}\n")
    assert main(["validate", str(pipe)]) == 2
    assert lines_of(capsys.readouterr().err) == [
        f"xrtk: error: {pipe}:2:8 robot: gain 1.0 does not suit this arm"
    ]
    with pytest.raises(ConfigError) as exc:
        main(["--debug", "validate", str(pipe)])
    cause = exc.value.__cause__
    assert isinstance(cause, ValueError) and "_reject" in "".join(traceback.format_tb(cause.__traceback__))


class _RunAgain:
    @hookimpl
    def xrtk_cli_commands(self):
        return [Command("pipelines", "shadows a builtin", lambda p: None, lambda args: 99)]


def test_a_plugin_command_named_like_a_builtin_is_skipped_with_a_warning(monkeypatch, capsys):
    reg = Registry()
    reg.register(_RunAgain(), name="tests:again", distribution="xrtk-again", version="3")
    monkeypatch.setattr(xrtk.cli, "default_registry", lambda blocked=(): reg)
    assert main(["pipelines"]) == 0  # the builtin ran
    out, err = capsys.readouterr()
    assert "default" in out
    assert lines_of(err) == [
        (
            "xrtk: warning: the command 'pipelines' of distribution xrtk-again 3 () is not offered: "
            "xrtk has a command of that name"
        )
    ]


def test_list_plugins_kinds_are_the_enums_spellings(capsys):
    assert main(["list-plugins", "--json", "--kind", "control-mode"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["kind"] for r in rows if r["status"] == "active"} == {"control-mode"}
    with pytest.raises(SystemExit):
        main(["list-plugins", "--kind", "module"])  # failed modules are listed with every kind
    choices = capsys.readouterr().err.split("choose from ")[1]
    assert sorted(re.findall(r"'([a-z-]+)'", choices)) == sorted(str(k) for k in KINDS.values())


@pytest.mark.parametrize("where", ["missing-folder/out.json", "."])
def test_an_unwritable_json_file_is_refused_before_the_benchmark_runs(where, tmp_path, capsys, monkeypatch):
    ran = []
    monkeypatch.chdir(tmp_path)
    bench = xrtk.cli._bench_runner(
        type("B", (), {"name": "x", "summary": "", "run": lambda a: ran.append(a)})()
    )
    args = type("A", (), {"json": where})()
    with pytest.raises(ConfigError, match=r"--json .*(does not exist|is a folder)"):
        bench(args)
    assert ran == []  # nothing ran: minutes of measuring are not lost at the end


def test_validate_warns_for_a_composite_part_whose_sdk_is_missing(tmp_path, capsys):
    info = default_registry().info(Kind.ROBOT, "ur")
    if info is None or not info.missing:
        pytest.skip("the UR SDK is installed here")
    pipe = tmp_path / "cell.yaml"
    pipe.write_text(
        "xr: {type: synthetic}\nrobot:\n  type: composite\n  parts:\n    - type: ur\n"
        "      arms: {left: {host: 127.0.0.1}}\ncontrol: []\n"
    )
    assert main(["validate", str(pipe)]) == 0
    warnings = [w for w in lines_of(capsys.readouterr().err) if "cannot connect" in w]
    assert warnings == [
        (
            f"xrtk: warning: {pipe}:5:13 robot.parts[0].type: ur cannot connect on this machine: "
            'needs rtde_control, rtde_receive: pip install "xrtk[ur]"'
        )
    ]


def test_global_options_are_read_only_before_the_command():
    """``--debug``/``--block`` after the command belong to it (e.g. the script ``xrtk sdk-run`` runs)."""
    pre = xrtk.cli._pre_parse(["--block", "toy", "--debug", "sdk-run", "s.py", "--debug", "--block", "x"])
    assert (pre.debug, pre.block) == (True, ["toy"])
    pre = xrtk.cli._pre_parse(["sdk-run", "s.py", "--debug", "--block=x"])
    assert (pre.debug, pre.block) == (False, [])
    pre = xrtk.cli._pre_parse(["--block=a", "list-plugins"])
    assert pre.block == ["a"]
