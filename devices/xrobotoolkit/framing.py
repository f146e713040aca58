"""The XRoboToolkit binary framing (spec section 2.1), both directions.

One frame on the wire::

    head(1) cmd(1) length(4, uint32 LE) payload(length) timestamp(8, uint64 LE) tail(1) = 0xA5

``head`` is 0x3F from the headset and 0xCF from the PC side (us). The headset stamps frames with
Unix milliseconds, the PC side with Unix seconds; nobody validates the stamp. There is no checksum.

:class:`FrameParser` is an incremental parser for the headset -> PC direction: feed it whatever
``recv()`` returned and it yields every complete frame, reassembling across reads and splitting
coalesced writes. Anything that is not a frame is skipped byte by byte until the next 0x3F (the
official service resynchronises the same way); a frame whose tail is not 0xA5 is dropped and the
scan restarts one byte after its head, so a good frame hidden behind a truncated one is found; a
length beyond ``max_payload`` is refused at once (the parser never waits for gigabytes).
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

HEAD_FROM_HEADSET = 0x3F
HEAD_FROM_PC = 0xCF
TAIL = 0xA5
OVERHEAD = 15  # head + cmd + length + timestamp + tail
HEADER = struct.Struct("<BBI")
TRAILER = struct.Struct("<QB")

# command codes (spec table 2.3)
CMD_CONNECT = 0x19  # HS->PC "<SN>|-1": identifies the device
CMD_BATTERY = 0x1A  # HS->PC, identification only (never sent by the stock app)
CMD_SENSOR = 0x1B  # HS->PC, identification only (never sent by the stock app)
CMD_HEARTBEAT = 0x23  # HS->PC "<SN>"
CMD_MONITOR_START = 0x2E  # defined, unused
CMD_VERSION = 0x6C  # HS->PC "<SN>|1.0|<appVersion>"
CMD_STATE_JSON = 0x6D  # HS->PC tracking JSON envelope, other function JSON, or bare "timeTest"
CMD_CUSTOM_TO_PC = 0x72  # HS->PC arbitrary bytes (tracker pass-through packet)
CMD_CONTROL_JSON = 0x5F  # PC->HS function JSON
CMD_BYTES_TO_DEVICE = 0x71  # PC->HS arbitrary bytes (ignored by the stock app)
CMD_DISCOVERY = 0x7E  # PC->HS over UDP: the PC's IPv4 as ASCII
CMD_MEDIA_IP = 0x7F  # defined, unused

#: commands a headset may send; anything else after a 0x3F is treated as junk while scanning
HEADSET_COMMANDS = frozenset(
    {
        CMD_CONNECT,
        CMD_BATTERY,
        CMD_SENSOR,
        CMD_HEARTBEAT,
        CMD_MONITOR_START,
        CMD_VERSION,
        CMD_STATE_JSON,
        CMD_CUSTOM_TO_PC,
    }
)
IDENTIFYING_COMMANDS = frozenset({CMD_CONNECT, CMD_BATTERY, CMD_SENSOR})

#: the headset's receive buffer is 63 * 1024 bytes: a PC->headset payload above this is never parsed
HEADSET_MAX_PAYLOAD = 1024 * 63 - OVERHEAD

#: default cap on a headset->PC payload (a full tracking packet is ~16 kB)
DEFAULT_MAX_PAYLOAD = 256 * 1024


def encode_frame(
    cmd: int, payload: bytes | str, *, head: int = HEAD_FROM_PC, timestamp: int | None = None
) -> bytes:
    """One frame. ``timestamp`` defaults to Unix seconds for PC frames and Unix ms for headset frames."""
    if isinstance(payload, str):
        payload = payload.encode("utf-8")
    if timestamp is None:
        timestamp = int(time.time()) if head == HEAD_FROM_PC else int(time.time() * 1000)
    return HEADER.pack(head, cmd, len(payload)) + payload + TRAILER.pack(timestamp & 0xFFFFFFFFFFFFFFFF, TAIL)


@dataclass(slots=True)
class Frame:
    """A parsed frame: ``cmd``, raw ``payload`` bytes, the sender's ``timestamp`` (unvalidated)."""

    cmd: int
    payload: bytes
    timestamp: int


class FrameParser:
    """Incremental parser of headset -> PC frames (head 0x3F). Never raises on bad input.

    Counters (bytes or frames): ``junk_bytes`` skipped while scanning for a head, ``bad_tail``
    frames dropped for a tail other than 0xA5, ``oversize`` length fields beyond ``max_payload``,
    ``unknown_cmd`` heads followed by a command no headset sends, ``frames`` good frames.
    ``pending`` is the number of buffered bytes of an unfinished frame (truncated if the socket closes).
    """

    __slots__ = (
        "_buf",
        "bad_tail",
        "frames",
        "head",
        "junk_bytes",
        "known",
        "max_payload",
        "oversize",
        "unknown_cmd",
    )

    def __init__(
        self,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
        head: int = HEAD_FROM_HEADSET,
        known_commands: frozenset[int] | None = HEADSET_COMMANDS,
    ):
        self.max_payload = int(max_payload)
        self.head = head
        self.known = known_commands
        self._buf = bytearray()
        self.frames = 0
        self.junk_bytes = 0
        self.bad_tail = 0
        self.oversize = 0
        self.unknown_cmd = 0

    @property
    def pending(self) -> int:
        return len(self._buf)

    def counters(self) -> dict[str, int]:
        return {
            "frames": self.frames,
            "junk_bytes": self.junk_bytes,
            "bad_tail": self.bad_tail,
            "oversize": self.oversize,
            "unknown_cmd": self.unknown_cmd,
        }

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add received bytes; return every frame completed by them (possibly none)."""
        buf = self._buf
        buf += data
        out: list[Frame] = []
        pos = 0
        n = len(buf)
        head = self.head
        known = self.known
        max_payload = self.max_payload
        while True:
            if pos >= n:
                break
            if buf[pos] != head:
                nxt = buf.find(head, pos)
                if nxt < 0:
                    self.junk_bytes += n - pos
                    pos = n
                    break
                self.junk_bytes += nxt - pos
                pos = nxt
            if n - pos < 6:
                break  # wait for the header
            _, cmd, length = HEADER.unpack_from(buf, pos)
            if known is not None and cmd not in known:
                self.unknown_cmd += 1
                self.junk_bytes += 1
                pos += 1
                continue
            if length > max_payload:
                self.oversize += 1
                self.junk_bytes += 1
                pos += 1
                continue
            end = pos + OVERHEAD + length
            if end > n:
                break  # wait for the rest
            if buf[end - 1] != TAIL:
                self.bad_tail += 1
                self.junk_bytes += 1
                pos += 1
                continue
            payload = bytes(buf[pos + 6 : pos + 6 + length])
            (stamp,) = struct.unpack_from("<Q", buf, end - 9)
            out.append(Frame(cmd, payload, stamp))
            self.frames += 1
            pos = end
        if pos:
            del buf[:pos]
        return out

    def reset(self) -> int:
        """Forget buffered bytes (on disconnect); returns how many were pending (a truncated frame)."""
        n = len(self._buf)
        self._buf.clear()
        return n
