"""Discovery through entry points, with real distributions built and pip-installed during the test."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

TOY_ROBOT = '''
from dataclasses import dataclass
import numpy as np
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import RobotBackend
from xrtk.types import RobotDescription, RobotState


@dataclass
class ToySettings:
    joints: int = 2
    log: str = ""


class ToyArm(RobotBackend):
    """A two-joint arm that moves to its targets at once and writes a count of commands on close."""

    def __init__(self, settings, ctx):
        self.s = settings
        n = settings.joints
        self._d = RobotDescription("toy", tuple(f"toy{i}" for i in range(n)), np.full(n, -1.0), np.full(n, 1.0),
                                   np.full(n, 1.0))
        self.q = np.zeros(n)
        self.writes = 0

    @property
    def description(self):
        return self._d

    def read(self):
        return RobotState(self._d.joint_names, self.q.copy(), np.zeros_like(self.q))

    def write(self, command):
        self.q = command.position.copy()
        self.writes += 1

    def close(self):
        if self.s.log:
            open(self.s.log, "w").write(str(self.writes))

    def health(self):
        return {"writes": self.writes}


@hookimpl
def xrtk_robot_backends():
    return [Plugin("toy-arm", ToyArm, ToySettings, "a toy arm from a third-party distribution")]
'''


TYPO = """
from xrtk.hookspecs import hookimpl


@hookimpl
def xrtk_robot_backend():  # the hook is xrtk_robot_backends
    return []
"""


def make_dist(root: Path, dist: str, version: str, module: str, source: str, ep_name: str) -> Path:
    src = root / dist
    (src / module).mkdir(parents=True)
    (src / module / "__init__.py").write_text(source)
    (src / "pyproject.toml").write_text(
        textwrap.dedent(f"""\
        [build-system]
        requires = ["setuptools>=61"]
        build-backend = "setuptools.build_meta"

        [project]
        name = "{dist}"
        version = "{version}"

        [tool.setuptools]
        packages = ["{module}"]

        [project.entry-points.xrtk]
        {ep_name} = "{module}"
        """)
    )
    return src


def pip_install(src: Path, target: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--disable-pip-version-check",
            "--target",
            str(target),
            str(src),
        ],
        check=True,
        capture_output=True,
        text=True,
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """An isolated folder holding four plugin distributions installed with pip."""
    root = tmp_path_factory.mktemp("dists")
    target = root / "site"
    pip_install(make_dist(root, "xrtk-toy-robot", "1.2.3", "xrtk_toy", TOY_ROBOT, "toy"), target)
    pip_install(
        make_dist(
            root,
            "xrtk-broken",
            "0.0.1",
            "xrtk_broken",
            "raise RuntimeError('driver board not found')\n",
            "broken",
        ),
        target,
    )
    pip_install(make_dist(root, "xrtk-toy-clone", "9.0", "xrtk_toy_clone", TOY_ROBOT, "toyclone"), target)
    pip_install(make_dist(root, "xrtk-typo", "0.2", "xrtk_typo", TYPO, "typo"), target)
    return target


def xrtk(site: Path, *args: str, block: str = "") -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(site) + os.pathsep + env.get("PYTHONPATH", "")
    env["XRTK_BLOCK_PLUGINS"] = block
    return subprocess.run(
        [sys.executable, "-m", "xrtk.cli", *args],
        check=False,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_installed_plugin_is_listed_with_distribution_and_version(site):
    out = xrtk(site, "list-plugins", "--json", block="toyclone")
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)
    toy = [r for r in rows if r["name"] == "toy-arm"]
    assert toy == [
        {
            "name": "toy-arm",
            "kind": "robot",
            "distribution": "xrtk-toy-robot",
            "version": "1.2.3",
            "status": "active",
            "summary": "a toy arm from a third-party distribution",
            "entry_point": "xrtk_toy",
        }
    ]
    # builtins arrive through the same entry-point group
    assert any(r["name"] == "synthetic" and r["distribution"] == "xrtk" for r in rows)


def test_failing_plugin_is_listed_as_failed_and_others_still_work(site):
    rows = json.loads(xrtk(site, "list-plugins", "--json", block="toyclone").stdout)
    broken = [r for r in rows if r["distribution"] == "xrtk-broken"]
    assert len(broken) == 1 and broken[0]["status"] == "failed"
    assert "RuntimeError: driver board not found" in broken[0]["error"]
    assert any(r["name"] == "toy-arm" and r["status"] == "active" for r in rows)


def test_a_mistyped_hook_fails_its_plugin_naming_the_hook_meant(site):
    rows = json.loads(xrtk(site, "list-plugins", "--json", block="toyclone").stdout)
    (typo,) = [r for r in rows if r["distribution"] == "xrtk-typo"]
    assert typo["status"] == "failed" and typo["kind"] == "module"
    assert typo["error"] == "unknown hook xrtk_robot_backend (did you mean xrtk_robot_backends?)"


def test_debug_shows_the_traceback_of_a_plugin_that_failed(site):
    quiet = xrtk(site, "list-plugins", block="toyclone")
    assert quiet.returncode == 0 and "Traceback" not in quiet.stderr
    out = xrtk(site, "--debug", "list-plugins", block="toyclone")
    assert out.returncode == 0
    assert "Traceback (most recent call last)" in out.stderr
    assert f"xrtk_broken{os.sep}__init__.py" in out.stderr
    assert "RuntimeError: driver board not found" in out.stderr


def test_two_plugins_claiming_one_name_name_both_distributions(site, tmp_path):
    out = xrtk(site, "list-plugins")
    assert "two plugins register the robot 'toy-arm'" in out.stderr
    assert "xrtk-toy-robot 1.2.3" in out.stderr and "xrtk-toy-clone 9.0" in out.stderr
    pipe = tmp_path / "p.yaml"
    pipe.write_text("xr: {type: synthetic}\nrobot: {type: toy-arm}\n")
    run = xrtk(site, "validate", str(pipe))
    assert run.returncode == 2
    assert "xrtk-toy-robot" in run.stderr and "xrtk-toy-clone" in run.stderr


def test_blocked_plugin_is_listed_as_blocked(site):
    rows = json.loads(xrtk(site, "--block", "toyclone", "--block", "broken", "list-plugins", "--json").stdout)
    status = {r["entry_point"]: r["status"] for r in rows if r["distribution"].startswith("xrtk-")}
    assert status == {
        "xrtk_toy_clone": "blocked",
        "xrtk_broken": "blocked",
        "xrtk_toy": "active",
        "xrtk_typo": "failed",
    }


def test_pipeline_naming_the_third_party_robot_runs(site, tmp_path):
    log = tmp_path / "writes.txt"
    pipe = tmp_path / "toy.yaml"
    pipe.write_text(
        f"rate_hz: 100\nxr: {{type: synthetic}}\nrobot: {{type: toy-arm, joints: 3, log: '{log}'}}\n"
    )
    summary = tmp_path / "s.json"
    out = xrtk(site, "run", str(pipe), "--duration", "0.5", "--json-summary", str(summary), block="toyclone")
    assert out.returncode == 0, out.stderr
    s = json.loads(summary.read_text())
    assert s["ticks"] >= 25 and s["robot"]["writes"] == s["ticks"] + 1  # every tick, plus the final hold
    assert int(log.read_text()) == s["ticks"] + 1


def test_unknown_plugin_name_lists_choices(site, tmp_path):
    pipe = tmp_path / "p.yaml"
    pipe.write_text("xr: {type: synthetic}\nrobot: {type: toy-arms}\n")
    out = xrtk(site, "validate", str(pipe), block="toyclone")
    assert out.returncode == 2
    assert f"xrtk: error: {pipe}:2:15 robot.type: unknown robot 'toy-arms'; choose one of:" in out.stderr
    assert "toy-arm" in out.stderr


def test_sigterm_stops_cleanly_with_a_summary(site, tmp_path):
    import signal
    import time

    log = tmp_path / "writes.txt"
    pipe = tmp_path / "toy.yaml"
    pipe.write_text(f"xr: {{type: synthetic}}\nrobot: {{type: toy-arm, log: '{log}'}}\n")
    env = dict(os.environ, PYTHONPATH=str(site), XRTK_BLOCK_PLUGINS="toyclone")
    proc = subprocess.Popen(
        [sys.executable, "-m", "xrtk.cli", "run", str(pipe)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # "xrtk: running ..." once the pipeline is built
        assert "running" in first
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "(SIGTERM)" in out
    assert int(log.read_text()) > 0  # the robot was closed (after holding) by the loop
