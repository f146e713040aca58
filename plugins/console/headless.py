"""Debian's chromium, headless with a software WebGL, through Playwright: for ``xrtk bench console``
and the browser tests (tests/browser.py). Nothing is downloaded: the system browser is used."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/bin/chromium")
ARGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)


@contextlib.contextmanager
def launch(executable: Path = CHROMIUM) -> Iterator[Any]:
    """A headless chromium (a Playwright ``Browser``), closed on exit."""
    from playwright.sync_api import sync_playwright

    # Playwright's driver is a node process (libuv). With io_uring it was seen spinning at 100 % CPU
    # with no browser left, on one core under load (a suite stuck for 20 min); libuv's epoll path is
    # what node used before io_uring and costs nothing here. The driver inherits this environment.
    os.environ.setdefault("UV_USE_IO_URING", "0")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(executable), headless=True, args=list(ARGS))
        try:
            yield browser
        finally:
            browser.close()
