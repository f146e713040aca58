"""The page's video.js in headless chromium: it decodes the sink's H.264 with WebCodecs (or takes
JPEG), draws every eye its half of the side-by-side picture, and reports its times back.

The sink streams to a small page served beside the real one (``add_static``) that runs
``video.js`` as xr.js does: ``startVideo`` with a WebGL2 context, ``drawPreview`` per animation
frame, and ``drawXR`` for two views of a framebuffer (left eye in its left half, as an
XRWebGLLayer has them); the full page in an emulated Quest 3 is tests/test_webxr_run.py's.
Debian's chromium decodes H.264 with WebCodecs (checked in the first test), so CI runs the H.264
path; the JPEG fallback is forced with ``?video=jpeg`` and by a page without ``VideoDecoder``.
"""

from __future__ import annotations

import contextlib
from types import SimpleNamespace

import browser
import numpy as np
import pytest
from browser import open_page
from test_webxr_video import Feeder, red_blue, running_sink, wait_for

chromium = browser.chromium
W, H = 640, 360

TEST_PAGE = b"""<!doctype html><meta charset=utf-8><title>video.js test</title><body>
<canvas id=gl width=256 height=128></canvas>
<script type=module>
import {startVideo} from './video.js';
const q = new URLSearchParams(location.search);
const gl = document.getElementById('gl').getContext('webgl2', {preserveDrawingBuffer: true});
const video = await startVideo({token: q.get('token'), base: location, gl, page: 'videotest'});
// a projection that puts the quad (1.5 m ahead) over the middle of each view
const projectionMatrix = new Float32Array([1,0,0,0, 0,2,0,0, 0,0,-1,-1, 0,0,-0.2,0]);
globalThis.drawEyes = () => {
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  gl.viewport(0, 0, 256, 128);
  gl.clearColor(0, 0, 0, 1);
  gl.clear(gl.COLOR_BUFFER_BIT);
  for (const eye of [0, 1]) video.drawXR(gl, {projectionMatrix}, {x: eye * 128, y: 0, width: 128, height: 128}, eye);
  const px = new Uint8Array(8);
  gl.readPixels(64, 64, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px.subarray(0, 4));
  gl.readPixels(192, 64, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px.subarray(4, 8));
  return Array.from(px);
};
function tick() { if (!q.has('nopreview')) video.drawPreview(); requestAnimationFrame(tick); }
requestAnimationFrame(tick);
</script>"""


def green(seq: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 1] = 220
    img[(seq % H), :, 0] = 128
    return img


def stereo(seq: int) -> np.ndarray:
    return red_blue(seq, W, H)


@contextlib.contextmanager
def page_with_video(chromium, make=stereo, layout="sbs", query="", init_script=None, **settings):
    with (
        running_sink(width=W, height=H, **settings) as (srv, sink),
        Feeder(sink, make, layout=layout) as feed,
    ):
        srv.add_static("video-test.html", TEST_PAGE, "text/html")
        ctx = chromium.new_context(viewport=browser.VIEWPORT)
        if init_script:
            ctx.add_init_script(init_script)
        try:
            url = f"http://127.0.0.1:{srv.port}/video-test.html?token={srv.token}{query}"
            page = open_page(SimpleNamespace(new_page=lambda viewport: ctx.new_page()), url)
            page.wait_for("() => globalThis.xrtkVideo && xrtkVideo.stats.state === 'streaming'")
            yield SimpleNamespace(srv=srv, sink=sink, feed=feed, page=page)
            assert page.external == []
        finally:
            ctx.close()


def stats(page) -> dict:
    return page.page.evaluate("() => ({...xrtkVideo.stats})")


def all_sent_decoded(page, sink, feed) -> dict:
    """Stop the frames, then wait until the page decoded every frame the sink sent (or, for JPEG,
    dropped it because a newer picture was decoded first); the page's stats."""
    feed.stop.set()
    feed.thread.join(5.0)
    st = sink.streams[0]
    wait_for(
        lambda: st.frames_sent == stats(page)["decoded"] + stats(page)["overtaken"],
        timeout=60,
        what=lambda: f"sent {st.frames_sent}, page {stats(page)}",
    )
    return stats(page)


def eye_pixels(page) -> tuple[np.ndarray, np.ndarray]:
    px = np.array(page.page.evaluate("() => drawEyes()"), dtype=int)
    return px[:3], px[4:7]


def test_debian_chromium_decodes_h264_with_webcodecs(chromium):
    with page_with_video(chromium) as run:
        ok = run.page.page.evaluate(
            "async () => (await VideoDecoder.isConfigSupported({codec: 'avc1.42E01F'})).supported"
        )
        assert ok is True  # if this fails, CI exercises only the JPEG fallback: say so in docs/webxr.md
        assert run.sink.streams[0].codec == "h264"


def test_h264_frames_decoded_drawn_and_reported(chromium):
    with page_with_video(chromium) as run:
        run.page.wait_for("() => xrtkVideo.stats.drawnPreview >= 20")
        s = all_sent_decoded(run.page, run.sink, run.feed)
        assert s["codec"] == "h264" and s["errors"] == 0 and s["skippedWaitingKey"] == 0
        assert s["overtaken"] == 0  # H.264 decodes in order
        assert s["decoded"] >= 20 and s["drawn"] >= 20
        st = run.sink.streams[0]
        drawn = s["drawn"]  # the page reports each frame once drawn (or replaced undrawn)
        wait_for(lambda: st.page_counts["drawn"] >= drawn, what=lambda: (st.page_counts, drawn))
        h = st.health()
        assert h["codec"] == "h264" and h["clock"]["same"]
        assert h["latency_us"]["send_to_decoded"]["count"] >= 20
        assert h["latency_us"]["send_to_drawn"]["count"] >= 20
        assert run.sink.counters.get("bad_message", 0) == 0
        preview = browser.png_rgb(run.page.page.locator("#xrtk-video-preview").screenshot())
        mid = preview.shape[0] // 2
        left, right = preview[mid, preview.shape[1] // 4], preview[mid, 3 * preview.shape[1] // 4]
        assert left[0] > 180 and left[2] < 80 and right[2] > 180 and right[0] < 80, (left, right)


def test_each_eye_draws_its_half(chromium):
    with page_with_video(chromium, query="&nopreview=1") as run:
        run.page.wait_for("() => xrtkVideo.stats.decoded >= 5")
        left, right = eye_pixels(run.page)
        assert left[0] > 180 and left[2] < 80, left  # eye 0: the left (red) half
        assert right[2] > 180 and right[0] < 80, right  # eye 1: the right (blue) half
        assert stats(run.page)["drawnXR"] >= 1


def test_a_mono_picture_goes_to_both_eyes(chromium):
    with page_with_video(chromium, make=green, layout="mono", query="&nopreview=1") as run:
        run.page.wait_for("() => xrtkVideo.stats.decoded >= 5")
        left, right = eye_pixels(run.page)
        assert left[1] > 180 and right[1] > 180 and left[0] < 80 and right[2] < 80, (left, right)


@pytest.mark.parametrize(
    "how",
    [
        {"query": "&video=jpeg"},
        {"init_script": "delete globalThis.VideoDecoder;"},  # a browser without WebCodecs
    ],
    ids=["forced", "no-webcodecs"],
)
def test_jpeg_fallback(chromium, how):
    with page_with_video(chromium, **how) as run:
        run.page.wait_for("() => xrtkVideo.stats.drawnPreview >= 10")
        assert run.sink.streams[0].codec == "jpeg"
        left, right = eye_pixels(run.page)
        assert left[0] > 180 and right[2] > 180, (left, right)
        s = all_sent_decoded(run.page, run.sink, run.feed)
        assert s["codec"] == "jpeg" and s["errors"] == 0
