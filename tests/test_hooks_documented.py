"""docs/plugins.md documents what the code defines (datasette-style): every hook with its signature and
kind, every record field with its meaning, the registry's checks; and the guide's example plugin works."""

from __future__ import annotations

import dataclasses
import importlib.util
import inspect
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from xrtk import hookspecs

DOCS = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"


def spec_functions() -> dict[str, Any]:
    """Every hookspec of the module (pluggy marks them), by name."""
    return {
        n: f
        for n, f in inspect.getmembers(hookspecs, inspect.isfunction)
        if hasattr(f, f"{hookspecs.PROJECT}_spec")
    }


def hook_signature(f: Any) -> str:
    """``xrtk_xr_sources() -> list[Plugin]``, the annotations as written in the source."""
    sig = inspect.signature(f)
    params = [
        p.name if p.annotation is p.empty else f"{p.name}: {p.annotation}" for p in sig.parameters.values()
    ]
    return f"{f.__name__}({', '.join(params)}) -> {sig.return_annotation}"


def record_signature(cls: type) -> str:
    """``Plugin(name, factory, settings, summary, requires=(), extra=None, distributions=())``."""

    def shown(v: Any) -> str:
        return v.__name__ if inspect.isfunction(v) else repr(v)

    fields = [
        f.name if f.default is dataclasses.MISSING else f"{f.name}={shown(f.default)}"
        for f in dataclasses.fields(cls)
    ]
    return f"{cls.__name__}({', '.join(fields)})"


def section(text: str, heading: str) -> str:
    """The body of the markdown section whose heading holds ``heading`` (up to the next heading)."""
    m = re.search(rf"^#+ [^\n]*{re.escape(heading)}[^\n]*\n(.*?)(?=^#|\Z)", text, re.MULTILINE | re.DOTALL)
    assert m, f"docs/plugins.md has no section headed {heading}"
    return m.group(1)


def test_the_hooks_table_is_the_hookspecs_module():
    assert set(spec_functions()) == set(hookspecs.HOOKS)  # the registry checks against every spec
    assert set(hookspecs.KINDS) <= set(hookspecs.HOOKS)


def test_every_hook_is_documented_with_its_signature_and_kind():
    text = DOCS.read_text()
    for name, f in spec_functions().items():
        assert (f.__doc__ or "").strip(), f"{name} has no docstring"
        sig = hook_signature(f)
        rows = [ln for ln in text.splitlines() if ln.startswith("|") and f"`{sig}`" in ln]
        assert rows, f"docs/plugins.md's hook table has no row for `{sig}`"
        if name in hookspecs.KINDS:
            assert f"`{hookspecs.KINDS[name]}`" in rows[0], f"the row of {name} does not name its kind"


def test_every_kind_is_documented():
    text = DOCS.read_text()
    for kind in hookspecs.Kind:
        assert f"`{kind}`" in text, f"kind {kind} is missing from docs/plugins.md"


@pytest.mark.parametrize("record", sorted(set(hookspecs.HOOKS.values()), key=lambda c: c.__name__))
def test_every_record_field_is_documented_with_its_meaning(record):
    body = section(DOCS.read_text(), f"`{record_signature(record)}`")
    for f in dataclasses.fields(record):
        m = re.search(rf"^- `{f.name}\b[^`]*`:? (.+)$", body, re.MULTILINE)
        assert m, f"{record.__name__}.{f.name} has no bullet in its section of docs/plugins.md"
        assert len(m.group(1).split()) >= 4, f"{record.__name__}.{f.name}: say what it means"


def test_the_registrys_checks_are_documented():
    body = section(DOCS.read_text(), "What the registry checks")
    for phrase in ("unknown hook", "did you mean", "@hookimpl", "list", "TypeError", "--debug", "failed"):
        assert phrase in body, f"docs/plugins.md: the registry's checks do not mention {phrase!r}"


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
        check=False,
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
        check=False,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "max_speed" in desc.stdout and "joint speed limit (rad/s)" in desc.stdout
