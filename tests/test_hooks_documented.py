"""Every hook has a docstring and a row in docs/plugins.md; the guide's example plugin really works."""

from __future__ import annotations

import importlib.util
import inspect
import re
import subprocess
import sys
from pathlib import Path

from xrtk import hookspecs

DOCS = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def hook_names():
    return [n for n, f in inspect.getmembers(hookspecs, inspect.isfunction) if n.startswith("xrtk_")]


def test_every_hook_is_documented():
    text = DOCS.read_text()
    names = hook_names()
    assert len(names) == 8
    for name in names:
        assert getattr(hookspecs, name).__doc__, f"{name} has no docstring"
        assert f"`{name}()`" in text, f"{name} is missing from docs/plugins.md"


def test_the_guides_example_distribution_installs_and_validates(tmp_path):
    text = DOCS.read_text()
    toml = re.search(r"`pyproject.toml`:\n\n```toml\n(.*?)```", text, re.DOTALL).group(1)
    code = re.search(r"`xrtk_toy/__init__.py`:\n\n```python\n(.*?)```", text, re.DOTALL).group(1)
    src = tmp_path / "xrtk-toy"
    (src / "xrtk_toy").mkdir(parents=True)
    (src / "pyproject.toml").write_text(toml.replace('dependencies = ["xrtk"]\n', ""))
    (src / "xrtk_toy" / "__init__.py").write_text(code)
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--target",
            str(target),
            str(src),
        ],
        check=True,
        capture_output=True,
    )
    pipe = tmp_path / "cell.yaml"
    pipe.write_text(re.search(r"name it in a pipeline:\n\n```yaml\n(.*?)```", text, re.DOTALL).group(1))
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"}
    run = subprocess.run(
        [sys.executable, "-m", "xrtk.cli", "validate", str(pipe)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert "toy-arm (toy, 2 joints)" in run.stdout
    if importlib.util.find_spec("serial") is None:  # the install hint names the distribution, not the module
        assert (
            "robot.type: toy-arm cannot connect on this machine: needs serial: pip install pyserial"
            in run.stderr
        )
    desc = subprocess.run(
        [sys.executable, "-m", "xrtk.cli", "describe", "toy-arm"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "max_speed" in desc.stdout and "joint speed limit (rad/s)" in desc.stdout
