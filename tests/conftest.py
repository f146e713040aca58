"""Shared fixtures: an empty plugin registry, a fake robot, loopback-only networking."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

# MuJoCo renders offscreen without a display.
os.environ.setdefault("MUJOCO_GL", "egl")
# Never let a test broadcast headset discovery or load plugins a developer happens to have installed blocked.
os.environ.pop("XRTK_BLOCK_PLUGINS", None)

sys.path.insert(0, str(Path(__file__).resolve().parent))

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
#: set to 1 (CI does) and a test marked ``@pytest.mark.shared(PATH)`` fails when ../shared/PATH is
#: missing, instead of being skipped
REQUIRE_SHARED_ENV = "XRTK_REQUIRE_SHARED"


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        f"shared(*paths): needs ../shared/PATH; skipped when absent, failed when {REQUIRE_SHARED_ENV}=1",
    )


def pytest_runtest_setup(item):
    for mark in item.iter_markers("shared"):
        missing = [p for p in mark.args if not (SHARED / p).exists()]
        if not missing:
            continue
        what = f"{SHARED / missing[0]} not present"
        if os.environ.get(REQUIRE_SHARED_ENV) == "1":
            pytest.fail(f"{what} ({REQUIRE_SHARED_ENV}=1: the reference files must be there)", pytrace=False)
        pytest.skip(what)


@pytest.fixture
def empty_registry():
    """A registry with no plugins at all (nothing discovered from entry points)."""
    from xrtk.registry import Registry

    return Registry()


@pytest.fixture
def fake_registry():
    """A registry holding only the synthetic XR source and the test fakes (robot, mode)."""
    import fakes

    from xrtk.devices import synthetic
    from xrtk.registry import Registry

    reg = Registry()
    reg.register(synthetic, name="xrtk:synthetic", distribution="xrtk", version="test")
    reg.register(fakes, name="tests:fakes", distribution="tests", version="0")
    return reg
