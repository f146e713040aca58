"""Video sources: ``synthetic``, ``uvc``, ``zed-mini``, ``pico-camera``, ``mujoco``.

Every source delivers RGB ``VideoFrame``s with a monotonic ``capture_ns`` taken as close to the
capture as the device allows, and ``layout`` "sbs" for stereo side by side (left half = left eye).
Construction never opens a device; ``connect()`` does and raises ``DeviceError`` with a clear
message. ``read(timeout)`` blocks at most ``timeout`` seconds (cameras: at most one frame period).
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from xrtk.capabilities import AdjustableRate, Renderable
from xrtk.devices.video import protocol as P
from xrtk.devices.video.pattern import PatternGenerator
from xrtk.errors import ConfigError, DeviceError
from xrtk.hookspecs import Plugin, hookimpl
from xrtk.interfaces import BuildContext, VideoFrame, VideoSource
from xrtk.settings import setting

log = logging.getLogger("xrtk.video.sources")


# --- synthetic ---------------------------------------------------------------------------------
@dataclass
class SyntheticVideoSettings:
    """A moving test pattern with the frame number and capture time in its pixels (no hardware)."""

    width: int = setting(1280, "frame width in pixels (both eyes for sbs), even", min=16)
    height: int = setting(720, "frame height in pixels, even", min=16)
    fps: float = setting(60.0, "frames per second", min=0.1, max=1000)
    layout: Literal["sbs", "mono"] = setting("sbs", "stereo side by side or one image")
    speed_px: int = setting(4, "pixels the scene scrolls per frame", min=0)

    def __post_init__(self) -> None:
        if self.width % 2 or self.height % 2:
            raise ValueError(f"width and height must be even (H.264 4:2:0), got {self.width}x{self.height}")


class SyntheticVideoSource(VideoSource):
    """Frames on a fixed monotonic schedule; a late reader skips slots (counted in ``skipped``).

    ``clock`` (ns) and ``sleep`` (s) are ``time.monotonic_ns`` and ``time.sleep``; tests pass a fake pair.
    """

    def __init__(
        self,
        settings: SyntheticVideoSettings,
        ctx: BuildContext | None = None,
        clock: Any = time.monotonic_ns,
        sleep: Any = time.sleep,
    ):
        self.settings = settings
        self._clock, self._sleep = clock, sleep
        self._gen: PatternGenerator | None = None
        self._period_ns = int(1e9 / settings.fps)
        self._t0 = 0
        self._seq = 0
        self.frames = 0
        self.skipped = 0

    def connect(self) -> None:
        s = self.settings
        self._gen = PatternGenerator(s.width, s.height, stereo=s.layout == "sbs", speed_px=s.speed_px)
        self._t0 = self._clock()
        self._seq = 0

    def read(self, timeout: float = 1.0) -> VideoFrame | None:
        if self._gen is None:
            self.connect()
        assert self._gen is not None
        due = self._t0 + self._seq * self._period_ns
        now = self._clock()
        if due - now > timeout * 1e9:
            self._sleep(timeout)
            return None
        if due > now:
            self._sleep((due - now) / 1e9)
        else:
            late = (now - due) // self._period_ns
            if late:
                self.skipped += int(late)
                self._seq += int(late)
        seq = self._seq
        self._seq += 1
        capture = self._clock()
        image = self._gen.frame(seq, capture)
        self.frames += 1
        return VideoFrame(image, capture, seq, self.name, self.settings.layout)

    @property
    def shape(self) -> tuple[int, int]:
        return self.settings.height, self.settings.width

    @property
    def fps(self) -> float:
        return self.settings.fps

    def health(self) -> dict[str, Any]:
        return {"frames": self.frames, "skipped": self.skipped}


# --- UVC / V4L2 through OpenCV -------------------------------------------------------------------
def _open_capture(device: int | str, width: int, height: int, fps: float, fourcc: str) -> Any:
    import cv2

    if isinstance(device, int) or (isinstance(device, str) and device.startswith("/dev/")):
        cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
    else:  # a file or URL (replays, tests)
        cap = cv2.VideoCapture(device)
    if not cap.isOpened():
        cap.release()
        raise DeviceError(
            f"cannot open camera {device!r} (is it plugged in, and readable by this user? "
            f"`v4l2-ctl --list-devices` lists them)"
        )
    if fourcc:
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
    if width and height:
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
    if fps:
        cap.set(cv2.CAP_PROP_FPS, fps)
    try:
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, not a queue of old ones
    except Exception as exc:  # noqa: BLE001 - not every backend has it
        log.debug("camera %r: no CAP_PROP_BUFFERSIZE (%s)", device, exc)
    return cap


@dataclass
class UVCSettings:
    """A UVC camera through OpenCV's V4L2 backend: one device, or two (left, right) for a stereo pair."""

    device: int | str = setting(0, "V4L2 index or path (/dev/video0); a video file also works")
    right_device: int | str | None = setting(
        None, "second camera of a stereo pair (frames become side by side: device left, this right)"
    )
    width: int = setting(1280, "requested width per camera (0: driver default)", min=0)
    height: int = setting(720, "requested height per camera (0: driver default)", min=0)
    fps: float = setting(30.0, "requested frame rate", min=0)
    fourcc: str = setting("MJPG", "pixel format asked of the driver ('' to leave it)")
    layout: Literal["auto", "mono", "sbs"] = setting(
        "auto",
        "auto: sbs for a pair, mono for one camera; sbs for one camera that already sends side by side",
    )

    def __post_init__(self) -> None:
        if self.fourcc and len(self.fourcc) != 4:
            raise ValueError(f"fourcc must be 4 characters, got {self.fourcc!r}")


class UVCSource(VideoSource):
    """OpenCV capture of one camera or a synchronised pair (grab both, then retrieve both)."""

    def __init__(self, settings: UVCSettings, ctx: BuildContext | None = None):
        self.settings = settings
        self._caps: list[Any] = []
        self._seq = 0
        self._shape = (settings.height, settings.width * (2 if settings.right_device is not None else 1))
        self._fps = settings.fps
        self.failures = 0

    @property
    def layout(self) -> str:
        s = self.settings
        if s.layout != "auto":
            return s.layout
        return "sbs" if s.right_device is not None else "mono"

    def connect(self) -> None:
        import cv2

        s = self.settings
        devices = [s.device] + ([s.right_device] if s.right_device is not None else [])
        try:
            for d in devices:
                self._caps.append(_open_capture(d, s.width, s.height, s.fps, s.fourcc))
        except DeviceError:
            self.close()
            raise
        w = int(self._caps[0].get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self._caps[0].get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._fps = float(self._caps[0].get(cv2.CAP_PROP_FPS) or s.fps)
        if w and h:
            self._shape = (h, w * len(self._caps))
        if s.width and s.height and (w, h) != (s.width, s.height):
            log.warning(
                "camera %r delivers %dx%d, not the %dx%d asked for", s.device, w, h, s.width, s.height
            )

    def read(self, timeout: float = 1.0) -> VideoFrame | None:
        import cv2

        if not self._caps:
            raise DeviceError("uvc source: read() before connect()")
        ok = all(cap.grab() for cap in self._caps)
        capture = time.monotonic_ns()
        if not ok:
            self.failures += 1
            time.sleep(min(timeout, 0.05))
            return None
        images = []
        for cap in self._caps:
            ok, bgr = cap.retrieve()
            if not ok or bgr is None:
                self.failures += 1
                return None
            images.append(bgr)
        if len(images) == 2 and images[0].shape != images[1].shape:
            images[1] = cv2.resize(images[1], (images[0].shape[1], images[0].shape[0]))
        bgr = images[0] if len(images) == 1 else np.hstack(images)
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        self._seq += 1
        return VideoFrame(rgb, capture, self._seq, self.name, self.layout)

    def close(self) -> None:
        for cap in self._caps:
            cap.release()
        self._caps = []

    @property
    def shape(self) -> tuple[int, int]:
        return self._shape

    @property
    def fps(self) -> float:
        return self._fps

    def health(self) -> dict[str, Any]:
        return {"frames": self._seq, "failures": self.failures}


#: ZED Mini UVC modes: name -> (side-by-side width, height, allowed fps)
ZED_MODES: dict[str, tuple[int, int, tuple[int, ...]]] = {
    "2K": (4416, 1242, (15,)),
    "HD1080": (3840, 1080, (15, 30)),
    "HD720": (2560, 720, (15, 30, 60)),
    "VGA": (1344, 376, (15, 30, 60, 100)),
}


@dataclass
class ZedMiniSettings:
    """A ZED Mini as a plain UVC camera: one side-by-side frame (left | right); the ZED SDK is not needed."""

    device: int | str = setting(0, "V4L2 index or path of the ZED (a video file also works)")
    resolution: Literal["2K", "HD1080", "HD720", "VGA"] = setting(
        "HD720", "2K 4416x1242@15, HD1080 3840x1080@15/30, HD720 2560x720@15/30/60, VGA 1344x376@15/30/60/100"
    )
    fps: int = setting(60, "frame rate (must be one the mode offers)", min=1)

    def __post_init__(self) -> None:
        w, h, rates = ZED_MODES[self.resolution]
        if self.fps not in rates:
            raise ValueError(
                f"the ZED Mini offers {self.resolution} ({w}x{h}) at {', '.join(map(str, rates))} fps, "
                f"not {self.fps}"
            )


class ZedMiniSource(UVCSource):
    """The ZED Mini's UVC stream, already side by side (YUYV; the driver offers no MJPG)."""

    def __init__(self, settings: ZedMiniSettings, ctx: BuildContext | None = None):
        w, h, _ = ZED_MODES[settings.resolution]
        super().__init__(
            UVCSettings(
                device=settings.device, width=w, height=h, fps=float(settings.fps), fourcc="", layout="sbs"
            ),
            ctx,
        )
        self.zed_settings = settings


# --- PICO headset camera -----------------------------------------------------------------------
@dataclass
class PicoCameraSettings:
    """A PICO headset on the robot streaming its cameras: we send OPEN_CAMERA (camera "VR") and decode its H.264."""

    host: str = setting("", "the robot PICO's IP address (its app listens on 13579)")
    control_port: int = setting(P.CONTROL_PORT, "the PICO's control port", min=1, max=65535)
    listen_host: str = setting("0.0.0.0", "where we accept the PICO's video connection")
    listen_port: int = setting(P.VIDEO_PORT, "our video port (0: any free port)", min=0, max=65535)
    reply_ip: str = setting(
        "", "IP the PICO connects back to ('': the local address of the control connection)"
    )
    camera: str = setting("VR", "camera name in the request (a PICO sender wants VR)")
    width: int = setting(2160, "side-by-side width (the PICO honours width/height)", min=16)
    height: int = setting(810, "height", min=16)
    fps: int = setting(60, "requested fps (the PICO streams 60 whatever is asked)", min=1)
    bitrate: int = setting(20_971_520, "requested bit/s (the PICO uses 5 242 880)", min=1)
    connect_timeout_s: float = setting(5.0, "control connect and first-frame wait", min=0.1)

    def __post_init__(self) -> None:
        if len(self.camera.encode("utf-8")) > 255:
            raise ValueError("camera: at most 255 bytes")


class PicoCameraSource(VideoSource):
    """Receives the robot PICO's side-by-side H.264 and hands out decoded RGB frames (newest only)."""

    def __init__(self, settings: PicoCameraSettings, ctx: BuildContext | None = None):
        if not settings.host:
            raise ValueError("host: the PICO's IP address is required")
        self.settings = settings
        self._receiver: Any = None
        self._cv = threading.Condition()
        self._frame: VideoFrame | None = None
        self._seq = 0
        self.frames = 0
        self.replaced = 0

    def connect(self) -> None:
        from xrtk.devices.video.loopback import StreamReceiver

        s = self.settings
        try:
            self._receiver = StreamReceiver(
                s.listen_host,
                s.listen_port,
                read_codes=False,
                on_frame=self._on_frame,
                max_records=1,
                accept_timeout_s=s.connect_timeout_s + 5.0,
            )
            self._receiver.request(
                s.host,
                s.control_port,
                width=s.width,
                height=s.height,
                fps=s.fps,
                bitrate=s.bitrate,
                camera=s.camera,
                reply_ip=s.reply_ip or None,
                connect_timeout_s=s.connect_timeout_s,
            )
        except OSError as exc:
            self.close()
            raise DeviceError(
                f"pico-camera: cannot reach the PICO at {s.host}:{s.control_port} or listen on "
                f"{s.listen_host}:{s.listen_port}: {exc}"
            ) from None

    def _on_frame(self, frame: Any, received_ns: int) -> None:
        from xrtk.devices.video.codec import H264Decoder

        rgb = H264Decoder.to_rgb(frame)
        self._seq += 1
        vf = VideoFrame(rgb, received_ns, self._seq, self.name, "sbs")
        with self._cv:
            if self._frame is not None:
                self.replaced += 1
            self._frame = vf
            self.frames += 1
            self._cv.notify_all()

    def read(self, timeout: float = 1.0) -> VideoFrame | None:
        if self._receiver is None:
            raise DeviceError("pico-camera: read() before connect()")
        with self._cv:
            if self._frame is None:
                self._cv.wait(timeout)
            frame, self._frame = self._frame, None
        if frame is None and self._receiver.ended.is_set():
            raise DeviceError(
                f"pico-camera: the stream from {self.settings.host} ended: "
                f"{self._receiver.end_reason or 'no video connection'}"
            )
        return frame

    def close(self) -> None:
        r, self._receiver = self._receiver, None
        if r is not None:
            r.close_camera()
            r.close()

    @property
    def shape(self) -> tuple[int, int]:
        return self.settings.height, self.settings.width

    @property
    def fps(self) -> float:
        return 60.0

    def health(self) -> dict[str, Any]:
        out = {"frames": self.frames, "replaced": self.replaced}
        if self._receiver is not None:
            out.update(self._receiver.health())
        return out


# --- MuJoCo head cameras -------------------------------------------------------------------------
@dataclass
class MujocoVideoSettings:
    """A stereo render of the simulated robot's head camera pair, side by side."""

    cameras: tuple[str, ...] = setting(
        ("head_left", "head_right"),
        "camera names in the MuJoCo model: two for stereo (left, right), one for mono",
    )
    width: int = setting(640, "width per eye in pixels", min=16)
    height: int = setting(480, "height in pixels", min=16)
    fps: float = setting(
        30.0, "render rate (a headset asking for more raises it, up to max_fps)", min=0.1, max=240
    )
    max_fps: float = setting(
        60.0,
        "the highest rate a headset's request may raise the render to (never below fps)",
        min=0.1,
        max=240,
    )
    ipd_m: float | None = setting(
        None, "distance between the two cameras in metres (null: as in the model)", min=0.0, max=0.5
    )

    def __post_init__(self) -> None:
        if len(self.cameras) not in (1, 2):
            raise ValueError(f"cameras: one (mono) or two (left, right) names, got {len(self.cameras)}")
        if self.width % 2 or self.height % 2:
            raise ValueError(f"width and height must be even, got {self.width}x{self.height}")
        if self.ipd_m is not None and len(self.cameras) != 2:
            raise ValueError("ipd_m needs a stereo pair: give two cameras (left, right)")


def _robot_type(robot: object) -> str:
    """The ``type:`` a pipeline names ``robot``'s backend by (its class name when no plugin registers the class)."""
    hook = getattr(sys.modules.get(type(robot).__module__), "xrtk_robot_backends", None)
    for record in hook() if callable(hook) else ():
        if record.factory is type(robot):
            return record.name
    return type(robot).__name__


class MujocoVideoSource(VideoSource, AdjustableRate):
    """Renders the pipeline's :class:`~xrtk.capabilities.Renderable` robot's cameras, side by side from one
    simulation state, at ``fps`` or at the rate a viewer asks for (:meth:`request_fps`, up to ``max_fps``).

    ``read`` keeps an absolute schedule: a render that ends late starts the next one at once, and
    slots it could not keep are skipped (counted in ``health()["late"]``), never bunched.
    """

    def __init__(self, settings: MujocoVideoSettings, ctx: BuildContext | None = None):
        robot = ctx.robot if ctx is not None else None
        if not isinstance(robot, Renderable):
            kind = f"robot type {_robot_type(robot)!r}" if robot is not None else "there is no robot"
            raise ConfigError(
                f"the mujoco video source renders the robot's cameras, but {kind} cannot render "
                f"(it is not xrtk.capabilities.Renderable); use robot type: mujoco"
            )
        self.settings = settings
        self.robot: Renderable = robot
        self._seq = 0
        self._next = 0
        self._rate = settings.fps
        self._period_ns = int(1e9 / settings.fps)
        self.frames = 0
        self.late = 0

    def connect(self) -> None:
        s = self.settings
        have = self.robot.cameras
        missing = [c for c in s.cameras if c not in have]
        if missing:
            raise DeviceError(
                f"mujoco video: the scene has no camera {', '.join(map(repr, missing))}; it has: "
                f"{', '.join(have) or '(none)'}"
            )
        if s.ipd_m is not None:
            left, right = s.cameras  # a pair: the settings refuse ipd_m for one camera
            self.robot.set_camera_ipd((left, right), float(s.ipd_m))
        try:  # start the renderer now (a render process takes seconds on a loaded machine), not at tick 0
            self.robot.render_side_by_side(s.cameras, s.width, s.height)
        except DeviceError as exc:  # the video thread retries and reports it; the robot runs without video
            log.warning("mujoco video: cannot render yet: %s", exc)
        self._next = time.monotonic_ns()

    def read(self, timeout: float = 1.0) -> VideoFrame | None:
        now = time.monotonic_ns()
        if self._next - now > timeout * 1e9:
            time.sleep(timeout)
            return None
        if self._next > now:
            time.sleep((self._next - now) / 1e9)
        period, now = self._period_ns, time.monotonic_ns()
        if now - self._next >= period:
            self.late += (now - self._next) // period
        self._next = max(self._next + period, now - period)
        s = self.settings
        capture = time.monotonic_ns()
        try:
            image = np.asarray(self.robot.render_side_by_side(s.cameras, s.width, s.height))
        except (KeyError, ValueError) as exc:
            raise DeviceError(
                f"mujoco video: cannot render camera(s) {', '.join(s.cameras)}: {exc}"
            ) from None
        expected = (s.height, s.width * len(s.cameras), 3)
        if image.shape != expected or image.dtype != np.uint8:
            raise DeviceError(
                f"mujoco video: camera(s) {', '.join(s.cameras)} rendered {image.shape} {image.dtype}, "
                f"expected {expected} uint8"
            )
        self._seq += 1
        self.frames += 1
        return VideoFrame(image, capture, self._seq, self.name, "sbs" if len(s.cameras) == 2 else "mono")

    def request_fps(self, fps: float | None) -> float:
        """Run at ``fps`` within ``fps``..``max_fps`` of the settings (None: at ``fps``); the new rate."""
        s = self.settings
        rate = s.fps if fps is None else min(max(float(fps), s.fps), max(s.max_fps, s.fps))
        self._rate, self._period_ns = rate, int(1e9 / rate)
        return rate

    @property
    def shape(self) -> tuple[int, int]:
        return self.settings.height, self.settings.width * len(self.settings.cameras)

    @property
    def fps(self) -> float:
        """The rate it runs at now (``fps``, or what a viewer asked for)."""
        return self._rate

    def health(self) -> dict[str, Any]:
        return {"frames": self.frames, "fps": self._rate, "late": self.late}


@hookimpl
def xrtk_video_sources() -> list[Plugin]:
    return [
        Plugin(
            "synthetic",
            SyntheticVideoSource,
            SyntheticVideoSettings,
            "moving test pattern with frame number and capture time in the pixels (latency tests)",
        ),
        Plugin("uvc", UVCSource, UVCSettings, "UVC/V4L2 camera through OpenCV: one camera or a stereo pair"),
        Plugin(
            "zed-mini",
            ZedMiniSource,
            ZedMiniSettings,
            "ZED Mini as a UVC camera: side by side 2560x720@60 and its other modes (no ZED SDK)",
        ),
        Plugin(
            "pico-camera",
            PicoCameraSource,
            PicoCameraSettings,
            "the cameras of a PICO on the robot: OPEN_CAMERA 'VR', receive and decode its H.264",
        ),
        Plugin(
            "mujoco",
            MujocoVideoSource,
            MujocoVideoSettings,
            "stereo render of the simulated robot's head camera pair (side by side)",
        ),
    ]
