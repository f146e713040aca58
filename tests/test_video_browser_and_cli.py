"""The MJPEG browser sink over loopback HTTP, a video pipeline built from YAML with the real MuJoCo
robot, ``xrtk video test`` and a very short ``xrtk bench video``."""

from __future__ import annotations

import http.client
import json
import time

import cv2
import numpy as np
import pytest
from xrtk.devices.video.browser import BOUNDARY, BrowserSink, BrowserSinkSettings
from xrtk.devices.video.pattern import PatternGenerator
from xrtk.interfaces import VideoFrame
from xrtk.settings import from_dict


def _frame(seq: int, camera: str = "cam") -> VideoFrame:
    return VideoFrame(PatternGenerator(320, 180).frame(seq, seq), time.monotonic_ns(), seq, camera, "sbs")


@pytest.fixture
def browser():
    sink = BrowserSink(from_dict(BrowserSinkSettings, {"port": 0, "max_clients": 1}))
    sink.connect()
    yield sink
    sink.close()


def _get(sink, path):
    c = http.client.HTTPConnection("127.0.0.1", sink.port, timeout=5)
    c.request("GET", path)
    return c, c.getresponse()


def test_defaults_bind_loopback():
    s = BrowserSinkSettings()
    assert s.bind == "127.0.0.1" and s.port == 8080


def test_index_snapshot_and_404(browser):
    c, r = _get(browser, "/snapshot/cam.jpg")
    assert r.status == 404
    r.read()
    c.close()
    browser.put(_frame(1))
    c, r = _get(browser, "/")
    assert r.status == 200 and b"/stream/cam.mjpg" in r.read()
    c.close()
    c, r = _get(browser, "/snapshot/cam.jpg")
    assert r.status == 200 and r.getheader("Content-Type") == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (180, 320, 3)
    c.close()
    c, r = _get(browser, "/etc/passwd")
    assert r.status == 404
    c.close()


def test_mjpeg_stream_and_client_limit(browser):
    c, r = _get(browser, "/stream/cam.mjpg")
    assert (
        r.status == 200 and r.getheader("Content-Type") == f"multipart/x-mixed-replace; boundary={BOUNDARY}"
    )
    for i in range(3):  # until the first part arrives
        browser.put(_frame(i))
        time.sleep(0.05)
    assert r.readline() == f"--{BOUNDARY}\r\n".encode()
    assert r.readline() == b"Content-Type: image/jpeg\r\n"
    length = int(r.readline().split(b":")[1])
    r.readline()
    img = cv2.imdecode(np.frombuffer(r.read(length), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (180, 320, 3)
    c2, r2 = _get(browser, "/stream/cam.mjpg")  # max_clients 1
    assert r2.status == 503
    r2.read()
    c2.close()
    c.close()
    assert browser.encoded >= 1


def test_pipeline_with_video_builds_from_yaml():
    """Video sections validate and build against the real MuJoCo robot; the mujoco source renders."""
    from xrtk.pipeline import build_pipeline, load_pipeline, resolve_pipeline_path

    spec = load_pipeline(
        resolve_pipeline_path("default_video"),
        overrides=[
            "video.sinks.0.port=0",
            "video.sinks.0.bind=127.0.0.1",
            "video.sinks.1.port=0",
            "video.sources.0.ipd_m=0.07",
        ],
    )
    pipe = build_pipeline(spec)
    assert [type(s).__name__ for s in pipe.video_sinks] == ["HeadsetSink", "BrowserSink"]
    src = pipe.video_sources[0]
    pipe.robot.connect()
    try:
        src.connect()
        try:
            frame = src.read(timeout=10.0)
        except Exception as exc:  # noqa: BLE001 - no offscreen GL on this machine
            pytest.skip(f"offscreen rendering unavailable: {exc}")
        assert frame.layout == "sbs" and frame.image.shape == (src.shape[0], src.shape[1], 3)
        assert frame.image.std() > 1.0  # a real picture, not a blank buffer
        import mujoco

        m, d = pipe.robot.model, pipe.robot.data
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in ("head_left", "head_right")]
        assert abs(np.linalg.norm(d.cam_xpos[ids[0]] - d.cam_xpos[ids[1]]) - 0.07) < 1e-6  # ipd_m applied
    finally:
        pipe.robot.close()


def test_video_test_command_loopback():
    from xrtk.devices.video.commands import run_video_test

    res = run_video_test(width=320, height=180, fps=60, bitrate=300_000, duration=1.0, warmup_s=0.2)
    assert res["frames_measured"] > 20 and res["decode_errors"] == 0 and res["unreadable"] == 0
    assert res["first_access_unit"][:2] == ["SPS", "PPS"] and "IDR" in res["first_access_unit"]
    stages = {r["stage"]: r for r in res["rows"]}
    assert set(stages) == {"capture", "queue", "convert", "encode", "send", "receive", "decode", "total"}
    parts = sum(stages[k]["median_ms"] for k in stages if k != "total")
    assert all(stages[k]["median_ms"] >= 0 for k in stages)
    assert stages["total"]["median_ms"] > 0 and parts > 0


def test_cli_video_test_and_bench(tmp_path, capsys):
    from xrtk.cli import main

    assert main(["video", "test", "--width", "320", "--height", "180", "--duration", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "encode" in out and "decode" in out and "first access unit: SPS + PPS" in out
    out_json = tmp_path / "bench.json"
    argv = ["bench", "video", "--duration", "0.5", "--warmup", "0.2", "--cases", "720p", "--rounds", "1"]
    argv += ["--json", str(out_json)]
    assert main(argv) == 0
    res = json.loads(out_json.read_text())
    transports = [r["transport"] for r in res["rows"]]
    assert transports == ["H.264 headset sink, 1 Mbit/s", "JPEG q80 over TCP"]
    assert all(r["frames"] > 0 and r["cpu_ms_per_frame"] > 0 for r in res["rows"])
    assert any("Open-TeleVision 121.5 ms" in n for n in res["notes"])
