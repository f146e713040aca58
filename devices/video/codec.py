"""H.264 for the headset: a low-latency libx264 encoder and a decoder, both through PyAV.

The encoder is configured the way the headset's MediaCodec decoder needs it: Annex-B byte stream,
SPS/PPS repeated in band before every IDR frame, constrained baseline profile, no B-frames, preset
ultrafast + tune zerolatency (x264 then emits each frame's access unit immediately instead of holding
back a lookahead), a fixed IDR interval and VBV-capped rate control at the requested bitrate.
Colour conversion RGB/BGR -> I420 uses ``cv2.cvtColor`` (about 3x faster than PyAV's reformat).
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import cv2
import numpy as np

_TIME_BASE = Fraction(1, 90_000)


class _Lazy:
    """A module imported on its first use: a process that encodes no video (``xrtk serve`` of a
    hardware robot, which discovers every plugin) never loads PyAV."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr: str) -> Any:
        return getattr(importlib.import_module(self._name), attr)


av: Any = _Lazy("av")


def rgb_to_i420(
    image: np.ndarray, width: int | None = None, height: int | None = None, order: str = "rgb"
) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or BGR with ``order="bgr"``) -> (H*3/2, W) I420, resized first if asked."""
    h, w = image.shape[:2]
    if width and height and (w, h) != (width, height):
        image = cv2.resize(
            image, (width, height), interpolation=cv2.INTER_AREA if width < w else cv2.INTER_LINEAR
        )
    code = cv2.COLOR_RGB2YUV_I420 if order == "rgb" else cv2.COLOR_BGR2YUV_I420
    return cv2.cvtColor(np.ascontiguousarray(image), code)


def i420_to_rgb(i420: np.ndarray) -> np.ndarray:
    """(H*3/2, W) I420 -> (H, W, 3) uint8 RGB."""
    return cv2.cvtColor(i420, cv2.COLOR_YUV2RGB_I420)


@dataclass(frozen=True)
class EncoderConfig:
    """Encoder settings: size in pixels (even), fps, bitrate in bit/s, IDR interval in frames."""

    width: int
    height: int
    fps: int = 60
    bitrate: int = 4_000_000
    idr_interval: int = 60
    threads: int = 1
    #: VBV buffer in seconds of bitrate; small keeps every frame close to bitrate/fps (low latency)
    vbv_seconds: float = 0.25
    #: highest quantiser; without a cap x264 skips whole frames after an IDR at low bitrates
    qp_max: int = 45


class H264Encoder:
    """One libx264 stream. ``encode(i420, capture_ns)`` returns the access units (bytes) it produced.

    With the low-latency settings every input frame yields exactly one access unit at once; the
    first one (and every IDR) starts with SPS and PPS NAL units.
    """

    def __init__(self, config: EncoderConfig):
        c = config
        if c.width % 2 or c.height % 2 or c.width < 16 or c.height < 16:
            raise ValueError(f"H.264 needs an even size of at least 16x16, got {c.width}x{c.height}")
        self.config = c
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height = c.width, c.height
        ctx.pix_fmt = "yuv420p"
        ctx.time_base = _TIME_BASE
        ctx.framerate = Fraction(c.fps, 1)
        ctx.bit_rate = c.bitrate
        ctx.gop_size = c.idr_interval
        ctx.max_b_frames = 0
        ctx.thread_count = max(1, c.threads)
        kbit = max(1, c.bitrate // 1000)
        ctx.options = {
            "preset": "ultrafast",
            "tune": "zerolatency",
            "profile": "baseline",
            "x264-params": ":".join(
                [
                    f"keyint={c.idr_interval}",
                    f"min-keyint={c.idr_interval}",
                    "scenecut=0",
                    "bframes=0",
                    "repeat-headers=1",
                    "annexb=1",
                    "aud=0",
                    f"qpmax={c.qp_max}",
                    f"vbv-maxrate={kbit}",
                    f"vbv-bufsize={max(1, int(kbit * c.vbv_seconds))}",
                    "sliced-threads=1" if c.threads > 1 else "threads=1",
                ]
            ),
        }
        ctx.open()
        self._ctx = ctx
        self._t0: int | None = None
        self._last_pts = -1
        self._force_idr = False
        self.frames = 0
        self.bytes = 0

    def request_idr(self) -> None:
        """Make the next frame an IDR (with SPS/PPS), e.g. after frames were lost downstream."""
        self._force_idr = True

    def encode(self, i420: np.ndarray, capture_ns: int | None = None) -> list[bytes]:
        """Encode one I420 frame; ``capture_ns`` (monotonic) sets its timestamp."""
        frame = av.VideoFrame.from_ndarray(i420, format="yuv420p")
        now = capture_ns if capture_ns is not None else time.monotonic_ns()
        if self._t0 is None:
            self._t0 = now
        pts = max(self._last_pts + 1, (now - self._t0) * 90_000 // 1_000_000_000)
        self._last_pts = pts
        frame.pts = pts
        frame.time_base = _TIME_BASE
        if self._force_idr:
            frame.pict_type = av.video.frame.PictureType.I
            self._force_idr = False
        out = [bytes(p) for p in self._ctx.encode(frame)]
        self.frames += 1
        self.bytes += sum(len(b) for b in out)
        return out

    def close(self) -> None:
        """Release the encoder (pending frames are discarded: there are none at zerolatency)."""
        self._ctx = None  # type: ignore[assignment]


class H264Decoder:
    """Decodes length-delimited access units (one per call) into I420 arrays or av.VideoFrames."""

    def __init__(self) -> None:
        self._ctx = av.CodecContext.create("h264", "r")
        self._ctx.thread_count = 1
        self.frames = 0
        self.errors = 0
        self.config_units = 0

    def decode(self, access_unit: bytes | bytearray | memoryview) -> list[av.VideoFrame]:
        """Decode one access unit; corrupt input counts as an error and yields nothing."""
        data = bytes(access_unit)
        try:
            frames = self._ctx.decode(av.Packet(data))
        except av.error.FFmpegError:
            if not {1, 5} & set(nal_types(data[:4096])):
                # a config-only chunk (SPS/PPS, as MediaCodec senders send first): FFmpeg keeps the
                # parameter sets but reports "invalid data" because there is no picture in it
                self.config_units += 1
                return []
            self.errors += 1
            return []
        self.frames += len(frames)
        return frames

    @staticmethod
    def to_i420(frame: av.VideoFrame) -> np.ndarray:
        return frame.to_ndarray(format="yuv420p")

    @staticmethod
    def luma(frame: av.VideoFrame) -> np.ndarray:
        """The Y plane as (H, W) uint8 without colour conversion (a view copy of the plane, no stride)."""
        plane = frame.planes[0]
        a = np.frombuffer(plane, dtype=np.uint8).reshape(plane.height, plane.line_size)
        return a[:, : plane.width]

    @staticmethod
    def to_rgb(frame: av.VideoFrame) -> np.ndarray:
        return i420_to_rgb(frame.to_ndarray(format="yuv420p"))


NAL_NAMES = {1: "slice", 5: "IDR", 6: "SEI", 7: "SPS", 8: "PPS", 9: "AUD"}


def nal_types(annexb: bytes) -> list[int]:
    """NAL unit types in an Annex-B buffer, in order (start codes 00 00 01 or 00 00 00 01)."""
    out = []
    i = annexb.find(b"\x00\x00\x01")
    while i >= 0 and i + 3 < len(annexb):
        out.append(annexb[i + 3] & 0x1F)
        i = annexb.find(b"\x00\x00\x01", i + 3)
    return out
