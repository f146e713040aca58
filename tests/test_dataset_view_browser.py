"""``xrtk dataset view`` in a real browser (tests/browser.py: Debian chromium, headless, SwiftShader WebGL).

A recording of the shipped ``record`` pipeline (the simulated dual UR5e, its head camera), as v3.0 and
as its v2.1 export: the page shows the episode's video frame (the decoded frame, at the size recorded),
the replayed robot (the canvas with the robot differs from the canvas without it), and scrubbing the
time slider moves the frame index, the robot and the picture. Every wait is on a condition, bounded.
With ``XRTK_UPDATE_SCREENSHOTS=1`` the v3.0 case writes docs/img/viewer.png (the picture in the docs).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import browser
from browser import changed, open_page, png_rgb
from test_dataset_view import record_robot_dataset

chromium = browser.chromium
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "img" / "viewer.png"
SCREENSHOT_ENV = "XRTK_UPDATE_SCREENSHOTS"
SCREENSHOT_VIEWPORT = {"width": 1440, "height": 1000}
EPISODE_S = 2.0  # episode 0 is shown: 100 frames
STEPS = 5
SCREENSHOT_FRAME = 40  # mid-episode
ROBOT_PIXELS = 2000  # the dual UR5e covers far more of the 1280x800 view; the grid and axes alone far less


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    from xrtk.plugins.lerobot.export import export_v21

    browser.require_browser()
    base = tmp_path_factory.mktemp("viewb")
    record_robot_dataset(base / "v30", episode_s=EPISODE_S)
    export_v21(base / "v30", base / "v21")
    return {"v3.0": base / "v30", "v2.1": base / "v21"}


def _frame(page, k: int) -> None:
    page.wait_for("(k) => document.body.innerText.includes(`frame ${k} /`)", k)


def _picture(page, width: int) -> np.ndarray:
    """The camera picture on the page (the <img> of the recorded width) as RGB at its natural size."""
    i = page.wait_for(
        "(w) => { const i = [...document.images].findIndex(m => m.complete && m.naturalWidth === w);"
        " return i >= 0 ? i + 1 : 0; }",
        width,
    )
    img = page.page.locator("img").nth(i - 1)
    png = img.screenshot()
    return png_rgb(png)


def _like(shown: np.ndarray, frame: np.ndarray) -> float:
    """Mean |difference| (levels) between a picture on the page and a decoded frame scaled to its size."""
    from PIL import Image

    h, w = shown.shape[:2]
    scaled = np.asarray(Image.fromarray(frame).resize((w, h), Image.BILINEAR))
    return float(np.abs(shown.astype(np.int16) - scaled).mean())


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_the_viewer_page_replays_an_episode(chromium, datasets, version):
    from xrtk.plugins.console.viewer import ViewerOptions, robot_model, serve
    from xrtk.plugins.console.viewer_data import VideoReader
    from xrtk.plugins.lerobot.check import Dataset

    ds = Dataset(datasets[version])
    v = serve(ds, robot_model(ds), ViewerOptions(port=0, episode=0))
    ep = v.episode
    frames = VideoReader(ep.videos[0], ep.fps)
    try:
        page = open_page(chromium, v.url)
        _frame(page, 0)
        # the episode's video frame 0, as recorded (424x240), is on the page
        shown = _picture(page, 424)
        assert shown.std() > 5 and _like(shown, frames.frame(0)) < 12
        # the replayed robot: hiding it (and its ghost) changes the canvas by a robot's worth of pixels
        with_robot = page.wait_canvas(lambda img: browser.foreground(img) > ROBOT_PIXELS)
        v.robot.visible = v.ghost.visible = False
        hidden = page.wait_canvas(lambda img: changed(img, with_robot) > ROBOT_PIXELS)
        v.robot.visible = v.ghost.visible = True  # back (compared with the hidden picture: the first one
        before = page.wait_canvas(lambda img: changed(img, hidden) > ROBOT_PIXELS)  # may predate shading)
        # scrub: the slider to its end (keyboard, as a user can) -> the last frame, the robot moved
        last = ep.length - 1
        page.page.get_by_role("slider").first.focus()
        page.page.keyboard.press("End")
        _frame(page, last)
        page.wait_canvas(lambda img: changed(img, before) > 50)
        assert _like(_picture(page, 424), frames.frame(last)) < 12
        assert v.shown_frame == last
        # the arrow keys step one frame at a time
        page.page.keyboard.press("Home")
        _frame(page, 0)
        for _ in range(STEPS):
            page.page.keyboard.press("ArrowRight")
        _frame(page, STEPS)
        assert page.external == []  # nothing fetched from anywhere else
        if version == "v3.0" and os.environ.get(SCREENSHOT_ENV) == "1":
            _screenshot(page)
        page.close()
    finally:
        frames.close()
        v.close()


def _screenshot(page) -> None:
    """docs/img/viewer.png: the notification about software WebGL closed, a window that shows the plots too."""
    page.page.set_viewport_size(SCREENSHOT_VIEWPORT)
    for _ in range(SCREENSHOT_FRAME - STEPS):
        page.page.keyboard.press("ArrowRight")
    _frame(page, SCREENSHOT_FRAME)
    close = page.page.locator(".mantine-Notification-closeButton")
    for i in range(close.count()):
        close.nth(i).click()
    page.page.locator(".mantine-Notification-root").first.wait_for(state="detached")
    page.wait_canvas(lambda img: browser.foreground(img) > ROBOT_PIXELS)
    page.screenshot(SCREENSHOT)
