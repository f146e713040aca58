"""The shipped ``webxr`` pipeline end to end, as ``xrtk run webxr`` runs it: an emulated Quest 3
(IWER) in headless chromium opens the page, enters VR, drives the simulated dual UR5e with a
controller (grip held, moved) and sees the robot's head cameras (H.264 decoded and drawn per eye).

The pipeline is the shipped file with the page server on 127.0.0.1, an ephemeral port and plain
HTTP (``--set xr=...``, as a user would for ``adb reverse``); the loop runs in a thread. Every wait is
on a condition (the page's counters, the robot's joints) with a generous bound.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import browser
import numpy as np
import pytest
from browser import chromium  # noqa: F401 - the module-scoped browser fixture
from webxr_browser import open_xr_page, webxr_config  # noqa: F401

from xrtk.devices.webxr.server import WebXRServer
from xrtk.loop import ControlLoop, format_summary
from xrtk.pipeline import build_pipeline, load_pipeline

WAIT_S = 90.0  # SwiftShader and a MuJoCo render on a loaded 2-core machine: a bound, not a measurement
#: with XRTK_UPDATE_SCREENSHOTS=1 the test writes the picture in docs/webxr.md (else a temporary file)
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "img" / "webxr-video.png"
SCREENSHOT_ENV = "XRTK_UPDATE_SCREENSHOTS"
OVERRIDES = [
    "xr={type: webxr, bind: 127.0.0.1, port: 0, tls: false, qr_code: false}",
    # SwiftShader draws a VR frame in tens of ms on a loaded machine, and a page stalls for longer now
    # and then: a frame that old must not count as lost tracking (which releases the clutch)
    "safety.max_xr_age_s=1.0",
    # a quarter of the shipped pixels: the software render, x264 and chromium's decoder share the
    # test machine's cores with SwiftShader (the shipped size is checked by xrtk validate webxr)
    "video.sources[0].width=320",
    "video.sources[0].height=240",
    "video.sinks[0].width=640",
    "video.sinks[0].height=240",
]
HEAD_AT = (0.0, 1.6, 0.0)
RIGHT_AT = np.array([0.25, 1.2, -0.35])


def wait_for(pred, what, timeout=WAIT_S):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what() if callable(what) else what}"
        time.sleep(0.02)


class Run:
    """The pipeline's loop in a thread, and its page server."""

    def __init__(self):
        self.loop = ControlLoop(build_pipeline(load_pipeline("webxr", OVERRIDES)))
        self.summary: dict = {}
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="test-webxr-loop", daemon=True)
        self.thread.start()
        wait_for(lambda: self.loop.ticks > 0 or self.error is not None, "the loop's first tick")
        assert self.error is None, self.error
        server = WebXRServer.current()
        assert server is not None
        self.server = server
        self.sink = next(s for s in self.loop.p.video_sinks if s.name == "webxr")

    def _run(self):
        try:
            self.summary = self.loop.run(None, install_signals=False)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def right_arm(self) -> np.ndarray:
        st = self.loop.state
        assert st is not None
        idx = [i for i, n in enumerate(st.joint_names) if n.startswith("right_") and "gripper" not in n]
        return st.position[idx].copy()

    def why(self) -> str:
        """What the loop saw last (for a failure's message)."""
        ti, f = self.loop.tick_input, self.loop.frame
        right = None if f is None or f.right is None else (f.right.grip, f.right.pose)
        reports = {m.name: m.report() for m in self.loop.p.modes}
        return f"tick: {ti and ti.reason}, gate: {self.loop.gate.report()}, right controller: {right}, modes: {reports}"

    def close(self) -> dict:
        self.loop.stop("test done")
        self.thread.join(60)
        assert not self.thread.is_alive(), "the loop did not stop"
        assert self.error is None, self.error
        return self.summary


@pytest.fixture
def run(webxr_config):  # noqa: F811
    r = Run()
    try:
        yield r
    finally:
        if r.thread.is_alive():
            r.close()


def test_xrtk_run_webxr_drives_the_robot_and_shows_its_cameras(chromium, run, tmp_path):  # noqa: F811
    page = open_xr_page(chromium, run.server.url)
    page.wait_for("() => globalThis.xrtkVideo && xrtkVideo.stats.drawnPreview >= 3")  # before VR
    page.set_headset(HEAD_AT)
    page.set_controller("right", RIGHT_AT, (0, 0, 0, 1), buttons={"squeeze": 0.0})
    page.enter_vr()
    page.wait_for("() => xrtkVideo.stats.drawnXR >= 10")  # the cameras, per eye, in VR
    shot = SCREENSHOT if os.environ.get(SCREENSHOT_ENV) == "1" else tmp_path / "webxr-video.png"
    page.screenshot(shot)  # both eyes in IWER's view: each its half of the stereo pair
    eyes = browser.png_rgb(shot.read_bytes())
    assert browser.foreground(eyes[:, : eyes.shape[1] // 2]) > 10_000  # the picture, not the clear colour
    assert browser.foreground(eyes[:, eyes.shape[1] // 2 :]) > 10_000

    before = run.right_arm()

    def moved() -> float:
        return float(np.abs(run.right_arm() - before).max())

    for _attempt in range(3):  # a stall of the page (SwiftShader under load) releases the clutch:
        # the operator lets go of the grip and takes it again, as in a headset
        page.set_controller("right", RIGHT_AT, (0, 0, 0, 1), buttons={"squeeze": 0.0})
        page.wait_sent(5)
        page.set_controller("right", RIGHT_AT, (0, 0, 0, 1), buttons={"squeeze": 1.0})  # engage
        page.wait_sent(10)
        for k in range(1, 11):  # 10 cm to the right and 5 cm up, in steps, grip held
            page.set_controller("right", RIGHT_AT + k * np.array([0.01, 0.005, 0.0]), (0, 0, 0, 1))
            page.wait_sent(2)
        deadline = time.monotonic() + WAIT_S / 3
        while moved() <= 0.05 and time.monotonic() < deadline:
            time.sleep(0.02)
        if moved() > 0.05:
            break
    assert moved() > 0.05, f"the right arm did not follow (moved {moved():.4f} rad; {run.why()})"

    stats = page.page.evaluate("() => ({...xrtkVideo.stats})")
    assert stats["codec"] == "h264" and stats["errors"] == 0
    assert stats["decoded"] >= 10 and stats["drawnXR"] >= 10
    stream = run.sink.streams[0]
    assert stream.frames_sent >= stats["decoded"]
    wait_for(lambda: stream.page_counts["drawn"] >= 10, lambda: stream.page_counts)
    page.close()

    s = run.close()
    assert s["video"]["frames"]["head"] > 0
    assert s["xr_frames_seen"]
    drawn = s["video_latency"]["webxr"]["send_to_drawn"]
    assert drawn["count"] >= 10 and drawn["p50_us"] > 0  # the software part of glass-to-glass
    assert "video sink webxr: send -> decoded p50 " in format_summary(s)
