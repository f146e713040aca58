"""The synthetic test pattern: a scrolling scene with the frame number and capture time in the pixels.

A grid of 32 x 4 black/white blocks in the top-left corner of the left (or only) image carries 128
bits: a 16-bit sync word, the frame number (u32), the capture time (u64, ``time.monotonic_ns``) and a
CRC-16 of the 96 payload bits. Each block is 1/40 of the eye image's width by 1/45 of its height
(16 x 16 pixels for 1280x720 side by side, macroblock aligned) so the code survives H.264 at 1 Mbit/s and scaling to
another size: :func:`read_code` finds it again from the proportions alone, in an RGB image or in the
luma plane of a decoded frame. A receiver subtracts the capture time from its own monotonic clock
to get capture-to-display latency (same machine, or clocks in sync). The code needs blocks of at
least ~4 pixels: eye images of 160 x 180 pixels or more.
"""

from __future__ import annotations

import binascii
import functools

import cv2
import numpy as np

SYNC = 0xA5C3
COLS, ROWS = 32, 4
_BITS = COLS * ROWS


def code_bits(seq: int, capture_ns: int) -> np.ndarray:
    """The 128 bits (MSB first) for frame ``seq`` captured at ``capture_ns``."""
    payload = (seq & 0xFFFFFFFF).to_bytes(4, "big") + (capture_ns & 0xFFFFFFFFFFFFFFFF).to_bytes(8, "big")
    crc = binascii.crc_hqx(payload, 0xFFFF)
    data = SYNC.to_bytes(2, "big") + payload + crc.to_bytes(2, "big")
    return np.unpackbits(np.frombuffer(data, dtype=np.uint8))


def _edges(n: int, size: float) -> np.ndarray:
    return np.round(np.arange(n + 1) * size).astype(int)


def block_size(width: int, height: int) -> tuple[float, float]:
    """(block width, block height) in pixels for a code image of this size."""
    return width / 40.0, height / 45.0


@functools.lru_cache(maxsize=16)
def _code_layout(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Block row of every code pixel row and block column of every code pixel column."""
    bw, bh = block_size(width, height)
    xs, ys = _edges(COLS, bw), _edges(ROWS, bh)
    cols = np.repeat(np.arange(COLS), np.diff(xs))
    rows = np.repeat(np.arange(ROWS), np.diff(ys))
    return rows, cols


def draw_code(image: np.ndarray, seq: int, capture_ns: int, width: int | None = None) -> None:
    """Write the code into ``image`` (H, W, 3) in place; ``width`` is the width of the eye image it sits in."""
    h = image.shape[0]
    rows, cols = _code_layout(width or image.shape[1], h)
    bits = code_bits(seq, capture_ns).reshape(ROWS, COLS)
    block = bits[rows][:, cols] * np.uint8(255)
    image[: len(rows), : len(cols)] = block[:, :, None]


def read_code(plane: np.ndarray, width: int | None = None) -> tuple[int, int] | None:
    """(seq, capture_ns) from an RGB image or a luma plane, or None when the code does not check out.

    ``width`` is the width of the eye image holding the code (half the frame for side by side);
    by default the whole width.
    """
    if plane.ndim == 3:
        plane = plane[..., 1]  # green is close enough to luma for black/white blocks
    h, w = plane.shape[:2]
    bw, bh = block_size(width or w, h)
    cx = ((np.arange(COLS) + 0.5) * bw).astype(int)
    cy = ((np.arange(ROWS) + 0.5) * bh).astype(int)
    d = max(1, int(min(bw, bh) / 4))
    acc = np.zeros((ROWS, COLS), dtype=np.int32)
    for dy in (-d, 0, d):
        for dx in (-d, 0, d):
            acc += plane[np.ix_(cy + dy, cx + dx)]
    bits = (acc > 9 * 128).astype(np.uint8).reshape(-1)
    data = np.packbits(bits).tobytes()
    if int.from_bytes(data[:2], "big") != SYNC:
        return None
    payload = data[2:14]
    if binascii.crc_hqx(payload, 0xFFFF) != int.from_bytes(data[14:16], "big"):
        return None
    return int.from_bytes(payload[:4], "big"), int.from_bytes(payload[4:], "big")


class PatternGenerator:
    """Makes frames of a scrolling colour scene (mono or side by side with a small disparity).

    ``frame(seq, capture_ns)`` costs one image copy plus the code blocks (about 1 ms at 1280x720).
    """

    def __init__(
        self, width: int, height: int, stereo: bool = True, speed_px: int = 4, disparity_px: int = 12
    ):
        if width % 2 or height % 2:
            raise ValueError(f"the pattern size must be even, got {width}x{height}")
        self.width, self.height, self.stereo = width, height, stereo
        self.eye_w = width // 2 if stereo else width
        self.speed, self.disparity = speed_px, disparity_px
        self.period = 256
        strip_w = self.eye_w + self.period + disparity_px
        x = np.arange(strip_w)
        y = np.arange(height)[:, None]
        phase = 2 * np.pi * x / self.period
        strip = np.empty((height, strip_w, 3), dtype=np.uint8)
        strip[..., 0] = (127 + 100 * np.sin(phase)).astype(np.uint8)[None, :]
        strip[..., 1] = (40 + 180 * y / max(1, height - 1)).astype(np.uint8)
        strip[..., 2] = (127 + 100 * np.cos(phase + y / 40.0)).astype(np.uint8)
        strip[::32, :, :] = 255  # horizontal grid lines
        strip[:, ::64, :] = 255  # vertical lines that scroll
        self._strip = strip
        self._out = np.empty((height, width, 3), dtype=np.uint8)

    def frame(self, seq: int, capture_ns: int) -> np.ndarray:
        """A new (H, W, 3) RGB frame (a fresh array each call) for frame ``seq``."""
        off = (seq * self.speed) % self.period
        out = np.empty((self.height, self.width, 3), dtype=np.uint8)
        ew = self.eye_w
        out[:, :ew] = self._strip[:, off + self.disparity : off + self.disparity + ew]
        if self.stereo:
            out[:, ew:] = self._strip[:, off : off + ew]
        draw_code(out[:, :ew], seq, capture_ns, ew)
        cv2.putText(
            out,
            f"#{seq}",
            (int(ew * 0.05), int(self.height * 0.2)),
            cv2.FONT_HERSHEY_SIMPLEX,
            self.height / 360.0,
            (255, 255, 255),
            max(1, self.height // 240),
            cv2.LINE_8,
        )
        return out
