"""The webxr page with an emulated headset in a real browser: for the tests and ``xrtk bench webxr``.

Meta's Immersive Web Emulation Runtime (the npm package ``iwer``, a JavaScript bundle; no browser
download) is installed with ``npm install --prefix "${XRTK_NPM_CACHE:-$HOME/.cache/xrtk/npm}"
iwer@2.5.0`` (``.ci/run`` does it); :func:`iwer_bundle` finds its UMD bundle there.
:func:`open_xr_page` opens the page in a new browser context (its own sessionStorage, so its own
page id) with IWER injected before any page script runs (Playwright's ``add_init_script``): an
emulated Meta Quest 3 (``new IWER.XRDevice(IWER.metaQuest3)`` + ``installRuntime({forceInstall:
true})``) as ``window.__iwer``, standing at (0, 1.6, 0). :class:`XRPage` scripts it: the headset's
pose, controller poses, buttons and thumbsticks, hand poses (a custom IWER hand pose holding the
joints given), the input mode, and presses "Enter VR". Every wait is on a page condition
(``wait_for_function``), never a sleep. The browser is any Playwright ``Browser`` (for Debian's
chromium: :func:`xrtk.plugins.console.headless.launch`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from xrtk.types import quat_to_matrix

IWER_VERSION = "2.5.0"
NPM_CACHE_ENV = "XRTK_NPM_CACHE"
TIMEOUT_MS = 60_000  # SwiftShader on a loaded 2-core machine: a bound, not a measurement
VIEWPORT = {"width": 1280, "height": 800}

#: runs before the page's own scripts: an emulated Quest 3 replaces the browser's WebXR
DEVICE_SCRIPT = """
(() => {
  const dev = new IWER.XRDevice(IWER.metaQuest3, { stereoEnabled: true });
  dev.installRuntime({ forceInstall: true });
  dev.position.set(0, 1.6, 0);
  window.__iwer = dev;
})();
"""


def npm_cache() -> Path:
    """``$XRTK_NPM_CACHE``, default ``~/.cache/xrtk/npm``."""
    return Path(os.environ.get(NPM_CACHE_ENV) or Path.home() / ".cache" / "xrtk" / "npm")


def install_command() -> str:
    return f"npm install --prefix {npm_cache()} iwer@{IWER_VERSION}"


def iwer_bundle() -> Path:
    """The IWER UMD bundle; FileNotFoundError (saying how to install it) when it is missing."""
    path = npm_cache() / "node_modules" / "iwer" / "build" / "iwer.min.js"
    if not path.exists():
        raise FileNotFoundError(f"{path} missing: {install_command()}")
    return path


def _origin(url: str) -> str:
    u = urlsplit(url)
    return f"{u.scheme}://{u.netloc}"


def open_xr_page(browser: Any, url: str, timeout_ms: int = TIMEOUT_MS, **context_options: Any) -> XRPage:
    """``url`` in a new context of ``browser`` with an emulated Quest 3; waits until the page's
    socket is open and it knows whether VR is supported. ``context_options`` go to Playwright's
    ``new_context`` (``ignore_https_errors=True`` takes the self-signed certificate, as a user does
    once). Every request leaving the page's origin is recorded in ``XRPage.external``."""
    bundle = iwer_bundle().read_text()
    context = browser.new_context(**{"viewport": VIEWPORT, **context_options})
    context.add_init_script(script=bundle)
    context.add_init_script(script=DEVICE_SCRIPT)
    page = context.new_page()
    page.set_default_timeout(timeout_ms)
    out = XRPage(page, context, _origin(url), timeout_ms)
    ws_origin = out.origin.replace("http", "ws", 1)

    def record(u: str) -> None:
        if not u.startswith(("data:", "blob:")) and _origin(u) not in (out.origin, ws_origin):
            out.external.append(u)

    page.on("request", lambda request: record(request.url))
    page.on("websocket", lambda ws: record(ws.url))
    page.goto(url, wait_until="load", timeout=timeout_ms)
    out.wait_for(
        "() => window.xrtk && window.xrtk.state.opened && window.xrtk.state.status && window.xrtk.state.vr"
    )
    return out


def frame_where(src: Any, pred: Callable[[Any], bool], what: str, timeout_s: float = TIMEOUT_MS / 1000):
    """An XR source's newest frame once ``pred`` holds for it (woken by the source's frame signal;
    TimeoutError after ``timeout_s``, a bound)."""
    deadline = time.monotonic() + timeout_s
    f = src.latest()
    while f is None or not pred(f):
        if time.monotonic() >= deadline:
            raise TimeoutError(f"no frame with {what} within {timeout_s:.0f} s")
        f = src.wait_frame(f, 0.2)
    return f


class XRPage:
    """The page (``page``: Playwright's) with its emulated headset (``window.__iwer``)."""

    def __init__(self, page: Any, context: Any, origin: str, timeout_ms: int = TIMEOUT_MS):
        self.page = page
        self.context = context
        self.origin = origin
        self.timeout_ms = timeout_ms
        self.external: list[str] = []

    # -- the page ----------------------------------------------------------------------------------
    def wait_for(self, js: str, arg: Any = None, timeout_ms: int | None = None) -> Any:
        """Wait until the JavaScript function ``js`` (given ``arg``) returns a truthy value; that value."""
        return self.page.wait_for_function(js, arg=arg, timeout=timeout_ms or self.timeout_ms).json_value()

    def state(self) -> dict[str, Any]:
        """``window.xrtk.state`` (page id, connection, token, driving, robot, session, sent, ...)."""
        return self.page.evaluate("() => window.xrtk.state")

    def text_of(self, selector: str) -> str:
        return str(self.page.locator(selector).first.text_content(timeout=self.timeout_ms))

    def screenshot(self, path: str | Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(path), timeout=self.timeout_ms)

    def close(self) -> None:
        self.page.close()
        self.context.close()

    def enter_vr(self) -> None:
        """Click "Enter VR" and wait until tracking messages go out."""
        self.page.click("#enter-vr")
        self.wait_for("() => window.xrtk.state.session === 'immersive-vr' && window.xrtk.state.sent > 2")

    def wait_sent(self, more: int = 3) -> None:
        """Wait until ``more`` further tracking messages went out (the scripted state is in them)."""
        n = self.page.evaluate("() => window.xrtk.state.sent")
        self.wait_for("(n) => window.xrtk.state.sent >= n", n + more)

    # -- the emulated headset ---------------------------------------------------------------------
    def set_headset(self, position, quaternion=(0.0, 0.0, 0.0, 1.0)) -> None:
        self.page.evaluate(
            "([p, q]) => { __iwer.position.set(...p); __iwer.quaternion.set(...q); }",
            [_floats(position), _floats(quaternion)],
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
            [side, _floats(position), _floats(quaternion), buttons or {}, _floats(thumbstick)],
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
        mats = [pose_matrix(j[:3], j[3:]).T.ravel().tolist() for j in np.asarray(joints, dtype=float)]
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
            [side, _floats(position), _floats(quaternion), mats, [float(r) for r in radii]],
        )


def _floats(v) -> list[float] | None:
    return None if v is None else [float(x) for x in v]


def pose_matrix(p, q) -> np.ndarray:
    """4x4 of position ``p`` and quaternion ``q`` (x, y, z, w)."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(np.asarray(q, dtype=float))
    m[:3, 3] = p
    return m
