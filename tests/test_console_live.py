"""The operator console of a running loop, in a real browser (Debian chromium, tests/browser.py).

One module-scoped run: the default scene (MuJoCo dual UR5e, placo arm IK, the scripted operator)
with a LeRobot recorder that starts nothing by itself, its console on 127.0.0.1 (port 0), one
headless page. Every wait is on a condition (Playwright's waits on the page, or ``wait_for`` on the
loop's state) with a generous bound; nothing asserts a wall-clock time (the e-stop's latency is
counted in ticks here and timed by ``xrtk bench console``).
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import browser
import numpy as np
import pytest
from browser import changed, foreground, open_page
from dataset_helpers import wait_for

from xrtk.loop import ControlLoop
from xrtk.pipeline import build_pipeline, load_pipeline
from xrtk.plugins.console.server import Console

chromium = browser.chromium  # the fixture
#: 1: the screenshot test writes docs/img/console.png (else a temporary file)
UPDATE_ENV = "XRTK_UPDATE_SCREENSHOTS"
DOCS_IMG = Path(__file__).resolve().parents[1] / "docs" / "img" / "console.png"

PIPELINE = """\
name: console-test
task: stack the blocks
rate_hz: 90
xr: {{type: synthetic}}
robot: {{type: mujoco, scene: dual_ur5e}}
control:
  - {{type: arm-ik, name: arms, backend: placo}}
  - {{type: head-gimbal, name: head}}
video:
  sources: [{{type: synthetic, name: scene, width: 320, height: 180, fps: 15, layout: mono}}]
recorder: {{type: lerobot, root: '{root}', fps: 30, keyboard: false, progress: false, min_frames: 5}}
safety: {{workspace_min: [0.05, -0.8, 0.78], workspace_max: [0.95, 0.8, 1.6]}}
console: {{port: 0}}
"""


class Live:
    """The running loop, its console and one open page."""

    def __init__(self, root: Path, chromium):
        spec = load_pipeline("console-test.yaml", text=PIPELINE.format(root=root))
        self.root = root
        self.loop = ControlLoop(build_pipeline(spec))
        self.console = Console(self.loop, spec.console)
        self.url = self.console.start()
        self.summary: dict = {}
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="test-loop", daemon=True)
        self.thread.start()
        wait_for(lambda: self.loop.ticks > 10 and self.loop.p.video.frames["scene"] > 5, "ticks and pictures")
        self.thumbnails_before_a_page = self.console._panel.thumbnails_sent
        self.page = open_page(chromium, self.url, viewport={"width": 1440, "height": 900})

    def _run(self) -> None:
        try:
            self.summary = self.loop.run(None, install_signals=False)
        except BaseException as exc:  # noqa: BLE001 - reported by the tests (and close())
            self.error = exc

    def number(self, key: str) -> float:
        return float(self.page.text_of(f"[data-xrtk={key}]").split()[0])

    def wait_number(self, key: str, above: float) -> float:
        """Wait until the page's number ``key`` exceeds ``above``; return it."""
        js = "([k, v]) => { const e = document.querySelector(`[data-xrtk=${k}]`); return e && parseFloat(e.textContent) > v }"
        self.page.wait_for(js, [key, above])
        return self.number(key)

    def wait_text(self, key: str, text: str) -> None:
        js = "([k, t]) => { const e = document.querySelector(`[data-xrtk=${k}]`); return e && e.textContent === t }"
        self.page.wait_for(js, [key, text])

    def click(self, label: str) -> None:
        self.page.page.get_by_role("button", name=label, exact=True).click()

    def close(self) -> None:
        self.page.close()
        self.loop.stop("test done")
        self.thread.join(60)
        self.console.stop()


@pytest.fixture(scope="module")
def live(chromium, tmp_path_factory):
    lv = Live(tmp_path_factory.mktemp("console") / "dataset", chromium)
    yield lv
    lv.close()


@pytest.fixture(autouse=True)
def loop_still_running(live):
    """Each test ends with the loop running (an error in its thread is this test's failure)."""
    yield
    assert live.error is None, f"the loop stopped: {live.error!r}"
    assert live.thread.is_alive(), f"the loop stopped: {live.loop.stop_reason}"


def test_the_page_shows_the_moving_robot_and_live_status(live, tmp_path):
    ticks = live.wait_number("ticks", 0)
    live.wait_number("ticks", ticks + 45)  # the status follows the loop
    assert live.page.text_of("[data-xrtk=xr_reason]") in ("ok", "stale")
    first = live.page.wait_canvas(lambda img: foreground(img) > 20_000)
    live.page.wait_canvas(lambda img: changed(first, img) > 1_000)  # the scripted operator moves it
    assert live.page.external == []  # everything from the console's own origin
    _screenshot(live, DOCS_IMG if os.environ.get(UPDATE_ENV) == "1" else tmp_path / "console.png")


def test_estop_from_the_page_latches_in_the_loop_and_rearm_releases_it(live):
    gate = live.loop.gate
    before = gate.report()["estops"]
    live.click("E-stop")
    wait_for(lambda: gate.estopped, "the e-stop to latch")
    latched_at = live.loop.ticks
    live.wait_text("estop", "E-STOPPED")
    assert gate.report()["estops"] == before + 1
    assert live.console.report()["actions"]["estop"] >= 1
    # the robot holds: every tick from now on is an e-stop tick and the command is a hold
    wait_for(lambda: live.loop.ticks > latched_at + 20, "ticks while e-stopped")
    tick = live.console.feed.latest
    assert tick.estopped and tick.tick_input.reason in ("estop", "stale")
    q0 = tick.state.position.copy()
    wait_for(lambda: live.console.feed.latest.index > tick.index + 20, "more ticks while e-stopped")
    assert np.max(np.abs(live.console.feed.latest.state.position - q0)) < 0.01
    live.click("Re-arm")
    wait_for(lambda: not gate.estopped, "the re-arm")
    live.wait_text("estop", "armed")
    assert live.console.report()["actions"]["rearm"] >= 1


def test_camera_thumbnails_are_encoded_only_while_a_page_watches(live):
    assert live.thumbnails_before_a_page == 0
    js = "() => Array.from(document.images).map(i => i.src).filter(s => /^(blob|data):/.test(s))"
    first = live.page.wait_for(f"() => {{ const s = ({js})(); return s.length ? s : null }}")
    live.page.wait_for(f"(first) => ({js})().some(s => !first.includes(s))", first)  # a newer picture
    assert live.console._panel.thumbnails_sent > 1


def _episodes_on_disk(root: Path) -> int:
    info = root / "meta" / "info.json"
    return json.loads(info.read_text())["total_episodes"] if info.exists() else 0


def test_start_and_stop_from_the_page_record_one_episode_and_discard_leaves_none(live):
    rec = live.loop.p.recorder
    saved = rec.totals["episodes_saved"]
    discarded = rec.totals["episodes_discarded"]
    # viser's label names no input (its "for" is another id): the input in the label's row
    task = live.page.page.locator("xpath=//label[text()='Task']/ancestor::div[.//input][1]//input")
    task.fill("wave at the camera")
    task.press("Enter")
    wait_for(lambda: live.console.task == "wave at the camera", "the task to reach the console")
    live.click("Start episode")
    live.wait_text("recording", "yes")
    wait_for(lambda: rec.episode_frames >= 15, "frames of the episode")
    live.click("Stop episode")
    wait_for(lambda: rec.totals["episodes_saved"] == saved + 1, "the episode to be saved")
    live.wait_text("recording", "no")
    assert _episodes_on_disk(live.root) == saved + 1
    tasks = (live.root / "meta" / "tasks.parquet").read_bytes()
    assert b"wave at the camera" in tasks

    live.click("Start episode")
    live.wait_text("recording", "yes")
    wait_for(lambda: rec.episode_frames >= 15, "frames of the second episode")
    live.click("Discard episode")
    wait_for(lambda: rec.totals["episodes_discarded"] == discarded + 1, "the discard")
    assert rec.totals["episodes_saved"] == saved + 1
    assert _episodes_on_disk(live.root) == saved + 1
    actions = live.console.report()["actions"]
    assert actions["start_episode"] >= 2 and actions["stop_episode"] >= 1 and actions["discard_episode"] >= 1


def _screenshot(live: Live, path: Path) -> None:
    """The page as an operator sees it (the software-WebGL notice closed): docs/img/console.png."""
    notice = live.page.page.get_by_text("Software WebGL rendering detected")
    if notice.count():
        live.page.page.locator(".mantine-Notification-closeButton").first.click()
        notice.wait_for(state="hidden")
    live.page.wait_for("() => document.querySelectorAll('.u-wrap canvas, .uplot').length > 0")
    live.page.screenshot(path)
    assert path.stat().st_size > 10_000
