"""The conftest's rule for ../shared: a test marked ``@pytest.mark.shared(PATH)`` is skipped when the
file is missing, and fails instead when XRTK_REQUIRE_SHARED=1 (as CI sets), so CI never passes by
silently skipping the tests against the protocol spec and the official fixtures."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TEST = """\
import pytest

@pytest.mark.shared("spec/no-such-file.md")
def test_needs_the_spec():
    pass
"""


@pytest.fixture
def suite(tmp_path) -> Path:
    """A copy of this conftest beside a test that needs a file of ../shared that is not there."""
    tests = tmp_path / "tests"
    tests.mkdir()
    shutil.copy(Path(__file__).with_name("conftest.py"), tests / "conftest.py")
    (tests / "test_needs_shared.py").write_text(TEST)
    return tests


def outcome(suite: Path, require: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "XRTK_REQUIRE_SHARED"}
    if require is not None:
        env["XRTK_REQUIRE_SHARED"] = require
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rsf", str(suite)],
        cwd=suite,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_missing_shared_file_is_a_skip_by_default(suite):
    run = outcome(suite, None)
    assert run.returncode == 0 and "1 skipped" in run.stdout and "no-such-file.md not present" in run.stdout


def test_missing_shared_file_fails_when_required(suite):
    run = outcome(suite, "1")
    assert run.returncode == 1 and "1 error" in run.stdout and "XRTK_REQUIRE_SHARED=1" in run.stdout


def test_ci_requires_shared_and_browser():
    """CI's test command (the one inside ``unshare -n``) fails rather than skips without ../shared
    or without the browser."""
    ci = (Path(__file__).resolve().parents[1] / ".ci" / "run").read_text()
    line = next(
        ln for ln in ci.splitlines() if "unshare -n sh -c 'ip link set lo up && python -m pytest" in ln
    )
    assert "XRTK_REQUIRE_SHARED=1" in line.split("unshare")[0]
    assert "XRTK_REQUIRE_BROWSER=1" in line.split("unshare")[0]
