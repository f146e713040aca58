"""Video sources without hardware: synthetic, uvc/zed-mini from video files, mujoco with a render stub.

Also the encoder wrapper (IDR interval, SPS/PPS at every IDR, one access unit per frame) and the
pattern code, and that every piece is registered through the entry points.
"""

from __future__ import annotations

import contextlib
import threading
import time

import cv2
import numpy as np
import pytest

from xrtk.capabilities import Renderable
from xrtk.devices.video.codec import EncoderConfig, H264Decoder, H264Encoder, nal_types, rgb_to_i420
from xrtk.devices.video.pattern import PatternGenerator, draw_code, read_code
from xrtk.devices.video.sources import (
    MujocoVideoSettings,
    MujocoVideoSource,
    SyntheticVideoSettings,
    SyntheticVideoSource,
    UVCSettings,
    UVCSource,
    ZedMiniSettings,
    ZedMiniSource,
)
from xrtk.errors import ConfigError, DeviceError
from xrtk.hookspecs import Kind
from xrtk.interfaces import BuildContext
from xrtk.settings import from_dict


def test_pattern_code_roundtrip_and_crc():
    img = np.zeros((180, 320, 3), np.uint8)
    draw_code(img, 123456, 987654321012345)
    assert read_code(img) == (123456, 987654321012345)
    img[2, 2] = 0 if img[2, 2, 0] else 255  # one corner pixel is not a block centre: still fine
    assert read_code(img) == (123456, 987654321012345)
    bw = 320 / 40
    x = int(5.5 * bw)
    img[0:4, x - 2 : x + 3] = 255 - img[2, x]  # flip a bit: the CRC catches it
    assert read_code(img) is None
    assert read_code(np.full((180, 320), 128, np.uint8)) is None


class FakeClock:
    """Monotonic ns that only ``sleep`` moves: the synthetic schedule without the wall clock."""

    def __init__(self) -> None:
        self.ns = 1_000_000_000

    def __call__(self) -> int:
        return self.ns

    def sleep(self, seconds: float) -> None:
        self.ns += round(seconds * 1e9)


def test_synthetic_source_frames_and_schedule():
    clock = FakeClock()
    settings = from_dict(SyntheticVideoSettings, {"width": 320, "height": 180, "fps": 100})
    src = SyntheticVideoSource(settings, clock=clock, sleep=clock.sleep)
    src.name = "syn"
    src.connect()
    frames = [src.read(timeout=1.0) for _ in range(5)]
    assert all(f is not None for f in frames)
    assert [f.seq for f in frames] == list(range(5))
    assert [f.capture_ns - frames[0].capture_ns for f in frames] == [
        0,
        10**7,
        2 * 10**7,
        3 * 10**7,
        4 * 10**7,
    ]
    f = frames[-1]
    assert (
        f.image.shape == (180, 320, 3)
        and f.image.dtype == np.uint8
        and f.layout == "sbs"
        and f.camera == "syn"
    )
    assert read_code(f.image, 160) == (4, f.capture_ns)
    assert not np.array_equal(frames[0].image[100:, 200:], frames[1].image[100:, 200:])  # it moves
    assert src.shape == (180, 320) and src.fps == 100
    clock.sleep(0.06)  # a reader 60 ms late (slot 5 was due 10 ms after frame 4) skips 5 slots, no burst
    g = src.read(timeout=1.0)
    assert g is not None and g.seq == 10 and src.skipped == 5 and g.capture_ns == clock.ns


def test_synthetic_source_timeout_and_mono():
    clock = FakeClock()
    settings = from_dict(SyntheticVideoSettings, {"width": 64, "height": 48, "fps": 0.5, "layout": "mono"})
    src = SyntheticVideoSource(settings, clock=clock, sleep=clock.sleep)
    src.connect()
    assert src.read(timeout=1.0).layout == "mono"
    t = clock.ns
    assert src.read(timeout=0.05) is None  # the next frame is 2 s away: wait the timeout, not the frame
    assert clock.ns - t == 50_000_000
    with pytest.raises(ConfigError, match="even"):
        from_dict(SyntheticVideoSettings, {"width": 321})


def _write_video(path, w, h, n=5, color=(0, 0, 255)):
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (w, h))
    assert wr.isOpened()
    for _i in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        img[:] = color
        wr.write(img)
    wr.release()


def test_uvc_source_mono_and_stereo_pair(tmp_path):
    left, right = tmp_path / "l.avi", tmp_path / "r.avi"
    _write_video(left, 64, 48, color=(0, 0, 255))  # BGR red
    _write_video(right, 64, 48, color=(255, 0, 0))  # BGR blue
    mono = UVCSource(from_dict(UVCSettings, {"device": str(left), "width": 0, "height": 0}))
    with mono:
        f = mono.read()
        assert f.image.shape == (48, 64, 3) and f.layout == "mono"
        assert f.image[20, 20, 0] > 200 and f.image[20, 20, 2] < 50  # RGB out
    pair = UVCSource(
        from_dict(UVCSettings, {"device": str(left), "right_device": str(right), "width": 0, "height": 0})
    )
    with pair:
        f = pair.read()
        assert f.image.shape == (48, 128, 3) and f.layout == "sbs" and pair.shape == (48, 128)
        assert f.image[20, 10, 0] > 200 and f.image[20, 100, 2] > 200  # left red, right blue


def test_uvc_missing_device(tmp_path):
    src = UVCSource(from_dict(UVCSettings, {"device": str(tmp_path / "nope.avi")}))
    with pytest.raises(DeviceError, match="cannot open camera"):
        src.connect()
    src.close()
    with pytest.raises(DeviceError, match="before connect"):
        src.read()


def test_zed_mini_modes(tmp_path):
    with pytest.raises(ConfigError, match=r"HD720 .*2560x720.* at 15, 30, 60 fps, not 100"):
        from_dict(ZedMiniSettings, {"fps": 100})
    with pytest.raises(ConfigError, match="choose one of"):
        from_dict(ZedMiniSettings, {"resolution": "4K"})
    assert from_dict(ZedMiniSettings, {"resolution": "VGA", "fps": 100}).fps == 100
    path = tmp_path / "zed.avi"
    _write_video(path, 128, 36)
    src = ZedMiniSource(from_dict(ZedMiniSettings, {"device": str(path)}))
    with src:
        f = src.read()
        assert f.layout == "sbs" and f.image.shape == (36, 128, 3)


class FakeSimRobot(Renderable):
    """A renderer declaring the capability, as the mujoco backend does."""

    cameras = ("head_left", "head_right", "wrist")

    def __init__(self):
        self.ipd = None
        self.renders = 0

    def render(self, camera, width, height):
        img = np.zeros((height, width, 3), np.uint8)
        img[..., 0 if camera == "head_left" else 2] = 200
        return img

    def render_side_by_side(self, cameras, width, height):
        self.renders += 1
        return np.hstack([self.render(c, width, height) for c in cameras])

    def set_camera_ipd(self, cameras, ipd_m):
        self.ipd = (cameras, ipd_m)


class RendersButCannotMoveCameras:
    """Has render() but not the whole capability: not accepted (no guessing from a lone method)."""

    cameras = ("head_left", "head_right")

    def render(self, camera, width, height):
        return np.zeros((height, width, 3), np.uint8)


def test_mujoco_source_side_by_side():
    src = MujocoVideoSource(
        from_dict(MujocoVideoSettings, {"width": 32, "height": 24, "fps": 200}),
        BuildContext(robot=FakeSimRobot()),
    )
    with src:
        f = src.read()
    assert f.image.shape == (24, 64, 3) and f.layout == "sbs" and src.shape == (24, 64)
    assert f.image[0, 0, 0] == 200 and f.image[0, 40, 2] == 200


def test_mujoco_source_needs_a_renderable_robot_and_names_its_type():
    from xrtk.robots.kinematic import KinematicBackend, KinematicSettings

    kinematic = KinematicBackend(KinematicSettings(), BuildContext())
    with pytest.raises(ConfigError, match="robot type 'kinematic' cannot render") as err:
        MujocoVideoSource(MujocoVideoSettings(), BuildContext(robot=kinematic))
    assert "\n" not in str(err.value) and "use robot type: mujoco" in str(err.value)
    with pytest.raises(ConfigError, match="robot type 'RendersButCannotMoveCameras' cannot render"):
        MujocoVideoSource(MujocoVideoSettings(), BuildContext(robot=RendersButCannotMoveCameras()))
    with pytest.raises(ConfigError, match="there is no robot"):
        MujocoVideoSource(MujocoVideoSettings(), BuildContext())


def test_mujoco_backend_declares_renderable():
    from xrtk.robots.mujoco.backend import MujocoBackend, MujocoSettings

    assert Renderable in MujocoBackend.__mro__  # declared in its class line, not guessed
    assert isinstance(MujocoBackend(MujocoSettings(), BuildContext()), Renderable)


def test_a_pipeline_with_a_mujoco_source_on_a_kinematic_robot_is_one_located_line():
    from xrtk.pipeline import build_pipeline, load_pipeline

    text = (
        "xr: {type: synthetic}\nrobot: {type: kinematic}\ncontrol: []\n"
        "video:\n  sources:\n    - {type: mujoco, name: head}\n"
    )
    with pytest.raises(ConfigError) as err:
        build_pipeline(load_pipeline("p.yaml", text=text))
    (line,) = err.value.issues
    assert line.startswith("p.yaml:6:7 video.sources[0]: ") and "robot type 'kinematic' cannot render" in line


def test_mujoco_source_camera_names_and_ipd():
    bad = MujocoVideoSource(
        from_dict(MujocoVideoSettings, {"cameras": ["head_left", "eye"]}), BuildContext(robot=FakeSimRobot())
    )
    with pytest.raises(DeviceError, match="no camera 'eye'; it has: head_left, head_right, wrist"):
        bad.connect()
    robot = FakeSimRobot()
    MujocoVideoSource(from_dict(MujocoVideoSettings, {"ipd_m": 0.064}), BuildContext(robot=robot)).connect()
    assert robot.ipd == (("head_left", "head_right"), 0.064)
    untouched = FakeSimRobot()
    MujocoVideoSource(MujocoVideoSettings(), BuildContext(robot=untouched)).connect()
    assert untouched.ipd is None  # no ipd_m: the model's baseline
    with pytest.raises(ConfigError, match="ipd_m needs a stereo pair"):
        from_dict(MujocoVideoSettings, {"cameras": ["a"], "ipd_m": 0.06})
    with pytest.raises(ConfigError, match="one \\(mono\\) or two"):
        from_dict(MujocoVideoSettings, {"cameras": ["a", "b", "c"]})


def test_encoder_idr_interval_and_in_band_headers():
    w, h = 128, 96
    enc = H264Encoder(EncoderConfig(w, h, fps=30, bitrate=200_000, idr_interval=10))
    dec = H264Decoder()
    gen = PatternGenerator(w, h, stereo=False)
    idr_at = []
    for i in range(25):
        units = enc.encode(rgb_to_i420(gen.frame(i, i)), capture_ns=i * 33_333_333)
        assert len(units) == 1  # zerolatency: one access unit per frame, at once
        types = nal_types(units[0])
        assert units[0].startswith(b"\x00\x00\x00\x01")
        if 5 in types:
            idr_at.append(i)
            assert 7 in types and 8 in types  # SPS/PPS repeated in band
        assert len(dec.decode(units[0])) == 1
    assert idr_at == [0, 10, 20]
    assert units[0][4] & 0x1F in (1, 5)
    enc.request_idr()
    assert 5 in nal_types(enc.encode(rgb_to_i420(gen.frame(25, 25)))[0])
    with pytest.raises(ValueError, match="even"):
        H264Encoder(EncoderConfig(127, 96))


def test_encoder_baseline_profile():
    enc = H264Encoder(EncoderConfig(64, 64, bitrate=100_000))
    au = enc.encode(rgb_to_i420(np.zeros((64, 64, 3), np.uint8)))[0]
    sps = au.index(b"\x00\x00\x01\x67") + 4
    assert au[sps] == 66  # profile_idc 66 = baseline
    assert au[sps + 1] & 0x40  # constraint_set1: constrained baseline


def test_decoder_counts_garbage_instead_of_raising():
    dec = H264Decoder()
    assert dec.decode(b"\x00\x00\x00\x01\x65" + b"\xff" * 50) == []  # an IDR slice with no SPS/PPS
    assert dec.decode(b"\x00\x00\x00\x01\x41" + b"\xff" * 50) == []  # a P slice with no SPS/PPS
    assert dec.errors == 2


def test_decoder_takes_a_config_only_chunk_first():
    """MediaCodec senders (a PICO) send SPS/PPS as their own first chunk, then the IDR."""
    enc = H264Encoder(EncoderConfig(64, 64, bitrate=100_000))
    au = enc.encode(rgb_to_i420(np.zeros((64, 64, 3), np.uint8)))[0]
    starts = [i for i in range(len(au) - 3) if au[i : i + 3] == b"\x00\x00\x01"]
    cut = starts[2] - (1 if au[starts[2] - 1] == 0 else 0)  # the third NAL (after SPS, PPS) starts here
    assert nal_types(au[:cut]) == [7, 8]
    dec = H264Decoder()
    assert dec.decode(au[:cut]) == [] and dec.errors == 0 and dec.config_units == 1
    assert len(dec.decode(au[cut:])) == 1
    assert len(dec.decode(enc.encode(rgb_to_i420(np.zeros((64, 64, 3), np.uint8)))[0])) == 1
    assert dec.errors == 0


def test_plugins_are_registered():
    from xrtk.registry import default_registry

    reg = default_registry()
    assert {"synthetic", "uvc", "zed-mini", "pico-camera", "mujoco"} <= set(reg.names(Kind.VIDEO_SOURCE))
    assert {"headset", "browser"} <= set(reg.names(Kind.VIDEO_SINK))
    assert "video" in reg.commands and "video" in reg.benchmarks


def test_frames_reach_the_recorder_through_the_hub():
    """The recorder reads VideoHub.latest(): a running source is there, newest frame, source name as camera."""
    from xrtk.video import VideoHub

    hub = VideoHub()
    src = SyntheticVideoSource(from_dict(SyntheticVideoSettings, {"width": 320, "height": 180, "fps": 100}))
    src.name = "head"
    hub.add_source("head", src)
    src.connect()
    hub.start()
    try:
        deadline = time.monotonic() + 5.0
        while "head" not in hub.latest() and time.monotonic() < deadline:
            time.sleep(0.01)
        frame = hub.latest()["head"]
    finally:
        hub.stop()
    assert frame.camera == "head" and frame.image.shape == (180, 320, 3) and frame.layout == "sbs"
    assert read_code(frame.image, 160) == (frame.seq, frame.capture_ns)


def mujoco_source(**kw) -> MujocoVideoSource:
    src = MujocoVideoSource(from_dict(MujocoVideoSettings, kw), BuildContext(robot=FakeSimRobot()))
    src.name = "head"
    return src


def test_mujoco_source_runs_at_the_rate_asked_within_its_bounds():
    """A viewer's request raises the render rate up to max_fps; never below fps; None: back to fps."""
    src = mujoco_source(fps=30, max_fps=60)
    assert src.fps == 30
    assert src.request_fps(60) == 60 and src.fps == 60 and src.health()["fps"] == 60
    assert src.request_fps(90) == 60  # the cap
    assert src.request_fps(20) == 30  # fps is the floor (the recorder and the browser take frames too)
    assert src.request_fps(None) == 30
    assert mujoco_source(fps=90, max_fps=60).request_fps(120) == 90  # the cap is never below fps


def test_hub_follows_the_highest_request_and_reports_rates():
    from xrtk.video import VideoHub

    hub = VideoHub()
    src = mujoco_source(fps=30, max_fps=60)
    hub.add_source("head", src)
    synthetic = SyntheticVideoSource(from_dict(SyntheticVideoSettings, {"width": 32, "height": 16}))
    hub.add_source("pattern", synthetic)
    a, b = object(), object()
    assert hub.request_fps("head", a, 45) == 45
    assert hub.request_fps("head", b, 60) == 60
    assert hub.request_fps("head", b, None) == 45  # b withdrew: a's request stands
    assert hub.request_fps("head", a, None) == 30  # nobody asks: the source's own rate
    assert hub.request_fps("pattern", a, 10) is None  # a source that cannot change its rate
    assert src.fps == 30 and hub.health()["target_fps"] == {"head": 60, "pattern": 60}  # the peak asked


def test_hub_reports_the_achieved_rate_per_source():
    """Achieved fps = frames between the first and the newest over their arrival times (a fake clock)."""
    from xrtk.video import VideoHub

    clock = [0]

    def tick():
        clock[0] += 20_000_000  # a frame arrives every 20 ms
        return clock[0]

    class Counted(SyntheticVideoSource):
        def read(self, timeout=1.0):
            if self.frames >= 11:
                done.set()
                return None
            return super().read(timeout)

    done = threading.Event()
    hub = VideoHub(clock=tick)
    src = Counted(from_dict(SyntheticVideoSettings, {"width": 32, "height": 16, "fps": 1000}))
    hub.add_source("pattern", src)
    assert hub.health()["fps"] == {"pattern": None}  # nothing yet
    src.connect()
    hub.start()
    try:
        assert done.wait(30.0)
    finally:
        hub.stop()
    h = hub.health()
    assert h["frames"] == {"pattern": 11} and h["fps"] == {"pattern": 50.0}


@contextlib.contextmanager
def headset_on_hub(camera_source: str):
    """A mujoco source (30 fps, max 60) in a hub, a headset sink mapping camera ZED to ``camera_source``,
    a listening receiver; yields (source, sink, a function sending OPEN_CAMERA at an fps)."""
    from xrtk.devices.video import protocol as P
    from xrtk.devices.video.headset import HeadsetSink, HeadsetSinkSettings
    from xrtk.devices.video.loopback import StreamReceiver
    from xrtk.video import VideoHub

    hub = VideoHub()
    src = mujoco_source(fps=30, max_fps=60)
    hub.add_source("head", src)
    settings = from_dict(
        HeadsetSinkSettings, {"bind": "127.0.0.1", "port": 0, "cameras": {"ZED": camera_source}}
    )
    sink = HeadsetSink(settings, BuildContext(video=hub))
    rx = StreamReceiver()
    rx.start()

    def open_camera(fps: int) -> None:
        req = P.CameraRequest(
            width=64, height=24, fps=fps, bitrate=300_000, port=rx.port, camera="ZED", ip="127.0.0.1"
        )
        sink.handle_command(1, "test", P.OPEN_CAMERA, req.pack())

    try:
        yield src, sink, open_camera
    finally:
        sink.close()
        rx.close()


def test_headset_request_sets_the_source_rate_while_its_stream_lives():
    """OPEN_CAMERA at 60 fps -> the render runs at 60; CLOSE_CAMERA -> back to its own 30."""
    from xrtk.devices.video import protocol as P

    with headset_on_hub("head") as (src, sink, open_camera):
        open_camera(60)
        assert src.fps == 60 and len(sink.streams) == 1
        sink.handle_command(1, "test", P.CLOSE_CAMERA, b"")
        assert src.fps == 30 and sink.streams == ()


def test_headset_request_for_the_first_source_asks_once_its_frame_names_it():
    """cameras: {ZED: ''} (the first source this sink receives): the source is asked at its first frame."""
    from xrtk.devices.video import protocol as P
    from xrtk.interfaces import VideoFrame

    with headset_on_hub("") as (src, sink, open_camera):
        open_camera(50)
        assert src.fps == 30  # which source is not known yet
        sink.put(VideoFrame(np.zeros((24, 64, 3), np.uint8), 0, 1, "head", "sbs"))
        assert src.fps == 50
        sink.handle_command(1, "test", P.CLOSE_CAMERA, b"")
        assert src.fps == 30


def test_mujoco_source_starts_the_renderer_when_it_connects(caplog):
    """The first render happens in connect() (not on the loop's first tick); a failure there is a warning."""
    robot = FakeSimRobot()
    src = MujocoVideoSource(MujocoVideoSettings(), BuildContext(robot=robot))
    src.connect()
    assert robot.renders == 1

    class NoGL(FakeSimRobot):
        def render_side_by_side(self, cameras, width, height):
            raise DeviceError("mujoco offscreen rendering is unavailable (MUJOCO_GL='egl')")

    src = MujocoVideoSource(MujocoVideoSettings(), BuildContext(robot=NoGL()))
    with caplog.at_level("WARNING", logger="xrtk.video.sources"):
        src.connect()
    assert "cannot render yet: mujoco offscreen rendering is unavailable" in caplog.text
