"""The registry is strict per plugin: a mistyped hook, a hook returning the wrong thing or a bad record
fails that one plugin with a clear error (and its original exception), and every other plugin loads."""

from __future__ import annotations

import logging
import traceback

import pytest
from fakes import FakeRobot, FakeRobotSettings, SineMode, SineSettings

from xrtk.errors import PluginError
from xrtk.hookspecs import KINDS, Benchmark, Command, Kind, Plugin, hookimpl
from xrtk.registry import Registry


def good_robot() -> Plugin:
    return Plugin("fake-robot", FakeRobot, FakeRobotSettings, "a fake robot")


class Good:
    @hookimpl
    def xrtk_robot_backends(self):
        return [good_robot()]


def registry_with(*plugins: object) -> Registry:
    """A registry holding ``Good`` and then each of ``plugins``, as ``tests:<class name>``."""
    reg = Registry()
    reg.register(Good(), name="tests:good", distribution="xrtk-good", version="1.0")
    for p in plugins:
        reg.register(p, name=f"tests:{type(p).__name__}", distribution="xrtk-bad", version="0.1")
    return reg


def only_failure(reg: Registry) -> str:
    (row,) = reg.failures()
    assert row.kind is Kind.MODULE and row.status == "failed" and row.distribution == "xrtk-bad"
    assert reg.names(Kind.ROBOT) == ["fake-robot"]  # the good plugin still loaded
    return row.error


class Mistyped:
    @hookimpl
    def xrtk_control_mode(self):  # the spec is xrtk_control_modes
        return [Plugin("sine", SineMode, SineSettings, "a sine")]

    @hookimpl
    def xrtk_robot_backends(self):
        return [Plugin("other-robot", FakeRobot, FakeRobotSettings, "registered only if the plugin is sound")]


def test_a_mistyped_hook_name_fails_that_plugin_naming_the_closest_hook():
    plugin = Mistyped()
    reg = registry_with(plugin)
    error = only_failure(reg)
    assert "xrtk_control_mode" in error and "did you mean xrtk_control_modes?" in error
    assert reg.names(Kind.CONTROL_MODE) == []  # nothing of a plugin that failed is registered
    assert "other-robot" not in reg.names(Kind.ROBOT)
    assert not reg.pm.is_registered(plugin)  # and pluggy forgot it


class Unmarked:
    def xrtk_robot_backends(self):  # @hookimpl forgotten: pluggy ignores it silently
        return [Plugin("unmarked-robot", FakeRobot, FakeRobotSettings, "never seen")]


def test_a_hook_without_hookimpl_fails_that_plugin():
    error = only_failure(registry_with(Unmarked()))
    assert "xrtk_robot_backends is not marked @xrtk.hookimpl" in error


class Optional:
    @hookimpl(optionalhook=True)
    def xrtk_future_hook(self):  # pluggy's way to implement a hook of a later xrtk
        return []


def test_an_optional_hook_of_a_later_version_is_allowed():
    reg = registry_with(Optional())
    assert reg.failures() == [] and reg.names(Kind.ROBOT) == ["fake-robot"]


class WrongArguments:
    @hookimpl
    def xrtk_control_modes(self):  # pluggy adds this one before it finds the fault below
        return [Plugin("sine", SineMode, SineSettings, "a sine")]

    @hookimpl
    def xrtk_robot_backends(self, ctx):  # the hook passes no arguments
        return []


def test_pluggys_own_validation_fails_only_that_plugin_and_leaves_nothing_of_it():
    plugin = WrongArguments()
    reg = registry_with(plugin)
    error = only_failure(reg)
    assert "PluginValidationError" in error and "ctx" in error and "\n" not in error  # one line
    assert reg.names(Kind.CONTROL_MODE) == [] and not reg.pm.is_registered(plugin)
    assert all(i.plugin is not plugin for i in reg.pm.hook.xrtk_control_modes.get_hookimpls())


class ReturnsOne:
    @hookimpl
    def xrtk_control_modes(self):
        return Plugin("sine", SineMode, SineSettings, "a record, not a list")


class ReturnsNothing:
    @hookimpl
    def xrtk_control_modes(self):
        [Plugin("sine", SineMode, SineSettings, "the return was forgotten")]


class ReturnsDicts:
    @hookimpl
    def xrtk_robot_backends(self):
        return [{"name": "dict-robot"}]


class ReturnsCommands:
    @hookimpl
    def xrtk_robot_backends(self):
        return [Command("cmd", "a command in the robot hook", lambda p: None, lambda a: 0)]


@pytest.mark.parametrize(
    "plugin, message",
    [
        (ReturnsOne(), "xrtk_control_modes() returned a Plugin, not a list of Plugin records"),
        (ReturnsNothing(), "xrtk_control_modes() returned None, not a list of Plugin records"),
        (ReturnsDicts(), "xrtk_robot_backends() item 0 is a dict, not a Plugin record"),
        (ReturnsCommands(), "xrtk_robot_backends() item 0 is a Command, not a Plugin record"),
    ],
    ids=lambda v: type(v).__name__ if not isinstance(v, str) else "",
)
def test_a_hook_returning_the_wrong_type_fails_only_that_plugin(plugin, message):
    assert message in only_failure(registry_with(plugin))


class NotADataclass:
    port = "/dev/null"


class BadRecords:
    def __init__(self, **fields):
        self.fields = fields

    @hookimpl
    def xrtk_robot_backends(self):
        args = {"name": "bad", "factory": FakeRobot, "settings": FakeRobotSettings, "summary": "s"}
        return [Plugin(**{**args, **self.fields})]


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"settings": NotADataclass}, "settings: expected a dataclass (the settings model), got"),
        ({"settings": FakeRobotSettings()}, "settings: expected a dataclass (the settings model), got"),
        ({"factory": "FakeRobot"}, "factory: expected a callable, got 'FakeRobot'"),
        ({"name": ""}, "name: expected a non-empty string, got ''"),
        ({"requires": "serial"}, "requires: expected a tuple of strings, got 'serial'"),
        ({"extra": 3}, "extra: expected a string or None, got 3"),
    ],
)
def test_a_bad_plugin_record_fails_only_that_plugin(fields, message):
    error = only_failure(registry_with(BadRecords(**fields)))
    assert error.startswith("xrtk_robot_backends(): TypeError: Plugin '") and message in error


class BadCommand:
    @hookimpl
    def xrtk_cli_commands(self):
        return [Command("bad", "run is not callable", lambda p: None, run=0)]


class BadBenchmark:
    @hookimpl
    def xrtk_benchmarks(self):
        return [Benchmark("bad", "no run", run=None)]


def test_bad_command_and_benchmark_records_fail_only_their_plugin():
    reg = registry_with(BadCommand())
    assert "Command 'bad': run: expected a callable, got 0" in only_failure(reg) and "bad" not in reg.commands
    reg = registry_with(BadBenchmark())
    assert (
        "Benchmark 'bad': run: expected a callable, got None" in only_failure(reg)
        and "bad" not in reg.benchmarks
    )


def boom_on_purpose():
    raise RuntimeError("the SDK wrapper exploded")


class Raises:
    @hookimpl
    def xrtk_robot_backends(self):
        boom_on_purpose()


def test_the_original_exception_is_kept_and_logged_with_its_traceback(caplog):
    with caplog.at_level(logging.DEBUG, logger="xrtk"):
        reg = registry_with(Raises())
    (row,) = reg.failures()
    assert row.error == "xrtk_robot_backends(): RuntimeError: the SDK wrapper exploded"
    cause = row.exception.__cause__
    assert isinstance(cause, RuntimeError)
    assert "boom_on_purpose" in "".join(traceback.format_tb(cause.__traceback__))
    (logged,) = [r for r in caplog.records if r.exc_info]
    assert logged.levelno == logging.DEBUG and logged.exc_info[1] is row.exception


class CommandA:
    @hookimpl
    def xrtk_cli_commands(self):
        return [Command("twice", "from A", lambda p: None, lambda a: 0)]


class CommandB(CommandA):
    pass


def test_two_plugins_registering_one_command_name_both_distributions():
    reg = Registry()
    reg.register(CommandA(), name="a:cmd", distribution="xrtk-a", version="1")
    reg.register(CommandB(), name="b:cmd", distribution="xrtk-b", version="2")
    (conflict,) = reg.conflicts
    assert "two plugins register the command 'twice'" in conflict
    assert "xrtk-a 1" in conflict and "xrtk-b 2" in conflict
    assert "twice" not in reg.commands  # neither wins by load order


def test_kinds_are_an_enum_named_as_written_in_pipelines_and_lists():
    assert {str(k) for k in KINDS.values()} == {
        "xr-source",
        "control-mode",
        "robot",
        "video-source",
        "video-sink",
        "recorder",
    }
    assert f"{Kind.CONTROL_MODE}" == "control-mode" and Kind("robot") is Kind.ROBOT
    reg = registry_with()
    assert reg.info(Kind.ROBOT, "fake-robot").kind is Kind.ROBOT
    with pytest.raises(PluginError, match="unknown robot 'nope'; choose one of: fake-robot"):
        reg.get(Kind.ROBOT, "nope")


def test_a_failed_module_is_mentioned_when_a_name_is_unknown():
    reg = registry_with(Raises())
    with pytest.raises(PluginError) as exc:
        reg.get(Kind.CONTROL_MODE, "sine")
    assert "unknown control-mode 'sine'" in str(exc.value)
    assert "1 plugin module failed to load (tests:Raises); see xrtk list-plugins" in str(exc.value)
