"""The webxr page in a real browser with an emulated headset: Debian's chromium (tests/browser.py) plus
Meta's Immersive Web Emulation Runtime (the npm package ``iwer``, no browser download).

IWER is installed by ``.ci/run`` with ``npm install --prefix "${XRTK_NPM_CACHE:-$HOME/.cache/xrtk/npm}"
iwer@2.5.0``; :func:`iwer_bundle` finds its UMD bundle there (the test is skipped without it, or fails
with ``XRTK_REQUIRE_BROWSER=1``, like a missing browser). :func:`open_xr_page` opens the page with IWER
injected before any page script runs (Playwright's ``add_init_script``): an emulated Meta Quest 3
(``new IWER.XRDevice(IWER.metaQuest3)`` + ``installRuntime({forceInstall: true})``) as ``window.__iwer``.
:class:`XRPage` scripts it: the headset's pose, controller poses, buttons and thumbsticks, hand
poses (a custom IWER hand pose with the joints the test chooses), the input mode, and presses
"Enter VR". Everything waits on page conditions (``wait_for_function``), never sleeps.

:func:`webxr_config` (a fixture) points ``XDG_CONFIG_HOME`` at a temporary folder, so no test
writes the certificate or the session files into the user's config folder.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser import REQUIRE_ENV, TIMEOUT_MS, VIEWPORT, BrowserPage, open_page, require_browser

from xrtk.types import quat_to_matrix

IWER_VERSION = "2.5.0"
NPM_CACHE_ENV = "XRTK_NPM_CACHE"


def npm_cache() -> Path:
    return Path(os.environ.get(NPM_CACHE_ENV) or Path.home() / ".cache" / "xrtk" / "npm")


def iwer_bundle() -> Path:
    """The IWER UMD bundle (skip, or fail with XRTK_REQUIRE_BROWSER=1, when it is not installed)."""
    path = npm_cache() / "node_modules" / "iwer" / "build" / "iwer.min.js"
    if not path.exists():
        why = f"{path} missing (npm install --prefix {npm_cache()} iwer@{IWER_VERSION})"
        if os.environ.get(REQUIRE_ENV) == "1":
            pytest.fail(f"{why} ({REQUIRE_ENV}=1: the browser tests must run)", pytrace=False)
        pytest.skip(why)
    return path


@pytest.fixture
def webxr_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    yield tmp_path / "config"


#: runs before the page's own scripts: an emulated Quest 3 replaces the browser's WebXR
_DEVICE = """
(() => {
  const dev = new IWER.XRDevice(IWER.metaQuest3, { stereoEnabled: true });
  dev.installRuntime({ forceInstall: true });
  dev.position.set(0, 1.6, 0);
  window.__iwer = dev;
})();
"""


class _EmulatedContext:
    """What :func:`browser.open_page` opens its page in: a browser context (its own sessionStorage,
    so its own page id) whose pages get IWER and the emulated Quest 3 before any page script."""

    def __init__(self, browser: Any, **options: Any):
        self.context = browser.new_context(viewport=VIEWPORT, **options)
        self.context.add_init_script(script=iwer_bundle().read_text())
        self.context.add_init_script(script=_DEVICE)

    def new_page(self, viewport: dict[str, int] | None = None) -> Any:
        return self.context.new_page()  # the context has the viewport


def open_xr_page(browser: Any, url: str, **context_options: Any) -> XRPage:
    """``url`` in a new page with an emulated Quest 3 (tests/browser.py's :func:`open_page`, so the
    requests leaving the page's origin are recorded); waits until the page's socket is open and it
    knows whether VR is supported. ``context_options`` go to Playwright's ``new_context``
    (``ignore_https_errors=True`` for the self-signed certificate)."""
    require_browser()
    ctx = _EmulatedContext(browser, **context_options)
    bp = open_page(ctx, url)
    out = XRPage(bp.page, bp.origin, bp.external)
    out.context = ctx.context
    out.wait_for(
        "() => window.xrtk && window.xrtk.state.opened && window.xrtk.state.status && window.xrtk.state.vr"
    )
    return out


def frame_where(src: Any, pred: Callable[[Any], bool], what: str, timeout_s: float = TIMEOUT_MS / 1000):
    """The source's newest frame once ``pred`` holds for it (woken by the source's frame signal;
    AssertionError after ``timeout_s``, a bound)."""
    deadline = time.monotonic() + timeout_s
    f = src.latest()
    while f is None or not pred(f):
        assert time.monotonic() < deadline, f"no frame with {what} within {timeout_s:.0f} s"
        f = src.wait_frame(f, 0.2)
    return f


class XRPage(BrowserPage):
    """The page with its emulated headset (``window.__iwer``); closing it closes its context."""

    context: Any = None

    def close(self) -> None:
        self.page.close()
        if self.context is not None:
            self.context.close()

    def state(self) -> dict[str, Any]:
        return self.page.evaluate("() => window.xrtk.state")

    def enter_vr(self) -> None:
        """Click "Enter VR" and wait until tracking messages go out."""
        self.page.click("#enter-vr")
        self.wait_for("() => window.xrtk.state.session === 'immersive-vr' && window.xrtk.state.sent > 2")

    def wait_sent(self, more: int = 3) -> None:
        """Wait until ``more`` further tracking messages went out (the scripted state is in them)."""
        n = self.page.evaluate("() => window.xrtk.state.sent")
        self.wait_for("(n) => window.xrtk.state.sent >= n", n + more)

    def set_headset(self, position, quaternion=(0.0, 0.0, 0.0, 1.0)) -> None:
        self.page.evaluate(
            "([p, q]) => { __iwer.position.set(...p); __iwer.quaternion.set(...q); }",
            [list(position), list(quaternion)],
        )

    def set_input_mode(self, mode: str) -> None:
        """``controller`` or ``hand``."""
        self.page.evaluate("(m) => { __iwer.primaryInputMode = m; }", mode)

    def set_controller(
        self,
        side: str,
        position=None,
        quaternion=None,
        buttons: dict[str, float] | None = None,
        thumbstick: tuple[float, float] | None = None,
    ) -> None:
        """A controller's pose (its target-ray pose, as IWER takes it), button values by IWER id
        (``trigger``, ``squeeze``, ``thumbstick``, ``x-button``/``a-button``, ...) and thumbstick axes
        (WebXR's: +y pulled back). Values apply at IWER's next frame."""
        self.page.evaluate(
            """([side, p, q, buttons, stick]) => {
              const c = __iwer.controllers[side];
              if (p) c.position.set(...p);
              if (q) c.quaternion.set(...q);
              for (const [id, v] of Object.entries(buttons || {})) c.updateButtonValue(id, v);
              if (stick) c.updateAxes('thumbstick', stick[0], stick[1]);
            }""",
            [side, _list(position), _list(quaternion), buttons or {}, _list(thumbstick)],
        )

    def grip_offset(self, side: str) -> np.ndarray:
        """The controller's grip-space offset from its target-ray space (IWER's device geometry), 4x4."""
        m = self.page.evaluate(
            "(side) => Array.from(__iwer.controllers[side].inputSource.gripSpace[IWER.P_SPACE].offsetMatrix)",
            side,
        )
        return np.array(m, dtype=float).reshape(4, 4).T  # gl-matrix is column-major

    def set_hand(self, side: str, position, quaternion, joints: np.ndarray, radii: np.ndarray) -> None:
        """A hand at ``position``/``quaternion`` whose 25 joints (WebXR order) sit at ``joints`` (25, 7:
        position + quaternion, in the hand's frame) with ``radii`` (25,): a custom IWER hand pose,
        which the emulated hand then holds (pinch 0)."""
        mats = [_matrix(j[:3], j[3:]).T.ravel().tolist() for j in np.asarray(joints, dtype=float)]
        self.page.evaluate(
            """([side, p, q, mats, radii]) => {
              const h = __iwer.hands[side];
              const names = Array.from(h.inputSource.hand.keys());
              const pose = { jointTransforms: {} };
              names.forEach((n, i) => { pose.jointTransforms[n] = { offsetMatrix: mats[i], radius: radii[i] }; });
              h[IWER.P_HAND_INPUT].poses.xrtk = pose;
              h.poseId = 'xrtk';
              h.updatePinchValue(0);
              h.position.set(...p);
              h.quaternion.set(...q);
            }""",
            [side, list(position), list(quaternion), mats, [float(r) for r in radii]],
        )


def _list(v) -> list[float] | None:
    return None if v is None else [float(x) for x in v]


def _matrix(p, q) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(np.asarray(q, dtype=float))
    m[:3, 3] = p
    return m


def pose_matrix(p, q) -> np.ndarray:
    """4x4 of position ``p`` and quaternion ``q`` (x, y, z, w)."""
    return _matrix(p, q)
