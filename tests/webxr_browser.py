"""The webxr page in a real browser with an emulated Quest 3, for pytest: :mod:`xrtk.devices.webxr.emulate`
(IWER injected into the page; ``XRPage`` scripts the headset) behind the tests' rules.

:func:`open_xr_page` skips the test when chromium, Playwright or the IWER bundle is missing (it
fails with ``XRTK_REQUIRE_BROWSER=1``, set by CI; ``.ci/run`` installs IWER with npm into
``${XRTK_NPM_CACHE:-~/.cache/xrtk/npm}``). :func:`webxr_config` (a fixture) points
``XDG_CONFIG_HOME`` at a temporary folder, so no test writes the certificate or the session files
into the user's config folder. :func:`frame_where` waits for the frame a test scripted.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from browser import REQUIRE_ENV, TIMEOUT_MS, require_browser

from xrtk.devices.webxr import emulate
from xrtk.devices.webxr.emulate import XRPage, pose_matrix

__all__ = ["XRPage", "frame_where", "open_xr_page", "pose_matrix", "webxr_config"]


def require_iwer() -> None:
    """Skip (or fail, with ``XRTK_REQUIRE_BROWSER=1``) when the IWER bundle is not installed."""
    try:
        emulate.iwer_bundle()
    except FileNotFoundError as exc:
        if os.environ.get(REQUIRE_ENV) == "1":
            pytest.fail(f"{exc} ({REQUIRE_ENV}=1: the browser tests must run)", pytrace=False)
        pytest.skip(str(exc))


def open_xr_page(browser: Any, url: str, **context_options: Any) -> XRPage:
    """:func:`xrtk.devices.webxr.emulate.open_xr_page`, skipped without the browser or IWER."""
    require_browser()
    require_iwer()
    return emulate.open_xr_page(browser, url, TIMEOUT_MS, **context_options)


def frame_where(src: Any, pred, what: str, timeout_s: float = TIMEOUT_MS / 1000):
    """The source's newest frame once ``pred`` holds (AssertionError after ``timeout_s``, a bound)."""
    try:
        return emulate.frame_where(src, pred, what, timeout_s)
    except TimeoutError as exc:
        raise AssertionError(str(exc)) from None


@pytest.fixture
def webxr_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    yield tmp_path / "config"
