"""A real browser for the tests: Debian's chromium, headless, driven by Playwright (no browser download).

* :func:`launch` (a context manager) starts ``/usr/bin/chromium`` headless with a software WebGL
  (SwiftShader) and no background traffic (the arguments of :mod:`xrtk.plugins.console.headless`);
  :data:`chromium` is the same as a module-scoped fixture (``chromium = browser.chromium`` in a
  test module makes it that module's fixture).
  Without the browser the test is skipped with the reason, or fails when ``XRTK_REQUIRE_BROWSER=1``
  (CI sets it).
* :func:`open_page` opens a URL in a fresh page and records every request that leaves the page's
  origin (``BrowserPage.external``: a page served by xrtk must fetch nothing from elsewhere).
* :meth:`BrowserPage.canvas` is the 3-D canvas as an RGB array, :meth:`BrowserPage.wait_canvas`
  takes pictures until one satisfies a predicate; :func:`foreground` counts the
  pixels that differ from the background colour; :func:`changed` counts the pixels two pictures
  differ in. Waiting is Playwright's (``page.wait_for_function``, locators' ``wait_for``), never a
  sleep.
"""

from __future__ import annotations

import contextlib
import io
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest

from xrtk.plugins.console import headless
from xrtk.plugins.console.headless import CHROMIUM

#: 1: a missing browser fails the test instead of skipping it
REQUIRE_ENV = "XRTK_REQUIRE_BROWSER"
#: generous: SwiftShader on a loaded 2-core machine compiles shaders slowly
TIMEOUT_MS = 60_000
VIEWPORT = {"width": 1280, "height": 800}


def require_browser() -> None:
    """Skip (or fail, with ``XRTK_REQUIRE_BROWSER=1``) when chromium or Playwright is missing."""
    missing = None
    if not CHROMIUM.exists():
        missing = f"{CHROMIUM} not installed (apt-get install chromium)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            missing = "playwright not installed (pip install '.[test]')"
    if missing is None:
        return
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{missing} ({REQUIRE_ENV}=1: the browser tests must run)", pytrace=False)
    pytest.skip(missing)


@contextlib.contextmanager
def launch() -> Iterator[Any]:
    """A headless chromium (a Playwright ``Browser``), closed on exit; skipped when missing."""
    require_browser()
    with headless.launch() as browser:
        yield browser


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    with launch() as browser:
        yield browser


@dataclass
class BrowserPage:
    """One open page: ``page`` (Playwright's), ``origin`` (scheme://host:port) and ``external``,
    every requested URL outside that origin (data: and blob: URLs are the page's own)."""

    page: Any
    origin: str
    external: list[str] = field(default_factory=list)

    def canvas(self) -> np.ndarray:
        """The first canvas as an (H, W, 3) uint8 RGB array."""
        # a page screenshot of the canvas's box: an element screenshot waits for the element to be
        # "stable" over animation frames, which a software-rendered 3-D page delivers slowly
        box = self.page.locator("canvas").first.bounding_box(timeout=TIMEOUT_MS)
        return png_rgb(self.page.screenshot(clip=box, timeout=TIMEOUT_MS))

    def wait_canvas(
        self, predicate: Callable[[np.ndarray], bool], timeout_s: float = TIMEOUT_MS / 1000
    ) -> np.ndarray:
        """Take canvas pictures back to back until ``predicate(picture)`` holds; that picture.
        AssertionError after ``timeout_s`` (a bound, not a measurement)."""
        deadline = time.monotonic() + timeout_s
        while True:
            img = self.canvas()
            if predicate(img):
                return img
            if time.monotonic() > deadline:
                raise AssertionError(f"the canvas never showed what was waited for within {timeout_s:.0f} s")

    def wait_for(self, js: str, arg: Any = None, timeout_ms: int = TIMEOUT_MS) -> Any:
        """Wait until the JavaScript function ``js`` (given ``arg``) returns a truthy value; that value."""
        return self.page.wait_for_function(js, arg=arg, timeout=timeout_ms).json_value()

    def text_of(self, selector: str) -> str:
        return str(self.page.locator(selector).first.text_content(timeout=TIMEOUT_MS))

    def screenshot(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(path), timeout=TIMEOUT_MS)

    def close(self) -> None:
        self.page.close()


def _origin(url: str) -> str:
    u = urlsplit(url)
    return f"{u.scheme}://{u.netloc}"


def open_page(browser: Any, url: str, viewport: dict[str, int] | None = None) -> BrowserPage:
    """``url`` in a new page (waits for the document's load event)."""
    page = browser.new_page(viewport=viewport or VIEWPORT)
    page.set_default_timeout(TIMEOUT_MS)
    out = BrowserPage(page, _origin(url))
    ws_origin = out.origin.replace("http", "ws", 1)

    def record(u: str) -> None:
        if not u.startswith(("data:", "blob:")) and _origin(u) not in (out.origin, ws_origin):
            out.external.append(u)

    page.on("request", lambda request: record(request.url))
    page.on("websocket", lambda ws: record(ws.url))
    page.goto(url, wait_until="load", timeout=TIMEOUT_MS)
    return out


def png_rgb(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def background(img: np.ndarray) -> np.ndarray:
    """The most common colour of an image (its background)."""
    flat = img.reshape(-1, 3)
    colours, counts = np.unique(flat, axis=0, return_counts=True)
    return colours[np.argmax(counts)]


def foreground(img: np.ndarray, bg: np.ndarray | None = None, tolerance: int = 12) -> int:
    """How many pixels differ from ``bg`` (default: the most common colour) by more than ``tolerance``."""
    bg = background(img) if bg is None else bg
    return int((np.abs(img.astype(np.int16) - bg.astype(np.int16)).max(axis=2) > tolerance).sum())


def changed(a: np.ndarray, b: np.ndarray, tolerance: int = 12) -> int:
    """How many pixels two same-sized pictures differ in by more than ``tolerance``."""
    return int((np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2) > tolerance).sum())
