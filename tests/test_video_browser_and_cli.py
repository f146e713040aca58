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
    browser.put(_frame(1))  # a viewer is registered (the 200 came back): this frame is encoded for it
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
    r.close()  # the stream's response owns its socket (no Content-Length)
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
    assert res["frames_measured"] > 0 and res["decode_errors"] == 0 and res["unreadable"] == 0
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
    assert res["rows"][0]["encode_p50_ms"] != "" and res["rows"][1]["encode_p50_ms"] == ""  # JPEG: none
    assert any("Open-TeleVision 121.5 ms" in n for n in res["notes"])
    from xrtk.stats import machine_description

    assert res["machine"] == machine_description()  # the one description every benchmark prints


def test_bench_encode_median_comes_from_the_live_stream_else_the_last_ended():
    from xrtk.devices.video.commands import _encode_p50_us

    def stream(us):
        return {"stages_us": {"encode": {"p50_us": us}}}

    assert _encode_p50_us({"streams": [stream(7.0)], "ended": [stream(1.0)]}) == 7.0
    assert _encode_p50_us({"streams": [], "ended": [stream(1.0), stream(2.0)]}) == 2.0
    assert _encode_p50_us({"streams": [], "ended": []}) is None


@pytest.mark.parametrize(
    "argv, words",
    [
        (["video", "test", "--width", "641"], ["--width 641", "even", "320..8192"]),
        (["video", "test", "--width", "0"], ["--width 0", "320..8192"]),
        (["video", "test", "--width", "100000"], ["--width 100000", "320..8192"]),
        (["video", "test", "--layout", "mono", "--width", "100"], ["--width 100", "160..8192"]),
        (["video", "test", "--height", "-2"], ["--height -2", "180..8192"]),
        (["video", "test", "--height", "721"], ["--height 721", "even"]),
        (["video", "test", "--fps", "0"], ["--fps 0", "1..240"]),
        (["video", "test", "--fps", "1000"], ["--fps 1000", "1..240"]),
        (["video", "test", "--bitrate", "-1"], ["--bitrate -1", "10000..500000000"]),
        (["video", "test", "--duration", "0"], ["--duration 0", "0 < seconds <= 3600"]),
        (["video", "test", "--duration", "nan"], ["--duration nan", "0 < seconds <= 3600"]),
        (["video", "test", "--duration", "1e300"], ["--duration 1e+300", "0 < seconds <= 3600"]),
        (["bench", "video", "--duration", "-5"], ["--duration -5", "0 < seconds <= 3600"]),
        (["bench", "video", "--duration", "inf"], ["--duration inf", "0 < seconds <= 3600"]),
        (["bench", "video", "--warmup", "-1"], ["--warmup -1", "0 <= seconds <= 60"]),
        (["bench", "video", "--rounds", "0"], ["--rounds 0", "1..100"]),
        (["bench", "video", "--rounds", "1000000"], ["--rounds 1000000", "1..100"]),
        (["bench", "video", "--cases", "4k"], ["--cases '4k'", "unknown case 4k", "720p, 810p"]),
        (["bench", "video", "--cases", "720p,,"], ["--cases '720p,,'", "choose from: all, 720p, 810p"]),
    ],
)
def test_bad_options_are_one_line_errors(capsys, argv, words):
    """Every option of the video commands: a bad value is one line naming it and what is valid, exit 2."""
    from xrtk.cli import main

    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("xrtk: error: "), captured.err
    for w in words:
        assert w in lines[0]
    assert captured.out == ""  # nothing started: no table, no title


def test_bench_video_shows_progress_at_once(capsys, monkeypatch):
    """The title is out before the first round starts, then one line per round (stderr on a pipe)."""
    import argparse

    from xrtk.devices.video import commands

    seen: list[str] = []
    real = commands._bench_one

    def spy(*a, **kw):
        seen.append(capsys.readouterr().err)
        return real(*a, **kw)

    monkeypatch.setattr(commands, "_bench_one", spy)
    commands.run_bench(argparse.Namespace(duration=0.4, warmup=0.1, cases="720p", no_jpeg=True, rounds=2))
    assert seen[0].startswith("xrtk bench video: 1 case x 1 transport x 2 rounds of 0.2 s")
    rest = seen[1] + capsys.readouterr().err
    assert "1/2 rounds" in rest and "2/2 rounds" in rest and "720p SBS H.264" in rest


def test_a_new_frame_is_encoded_even_at_a_reused_address(browser, monkeypatch):
    """CPython reuses a freed frame's address for the next one: "already encoded" must not go by id()."""
    import xrtk.devices.video.browser as browser_module

    monkeypatch.setattr(browser_module, "id", lambda obj: 0, raising=False)  # every object at one address
    c, r = _get(browser, "/stream/cam.mjpg")
    try:
        for seq in (1, 2):
            browser.put(_frame(seq))
            deadline = time.monotonic() + 5.0
            while browser.encoded < seq and time.monotonic() < deadline:
                time.sleep(0.01)
            assert browser.encoded == seq
    finally:
        r.close()
        c.close()
