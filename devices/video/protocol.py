"""The XRoboToolkit video protocol (spec section 5), byte by byte.

Control channel (TCP 13579): every message is ``[u32 BIG-endian L][body of L bytes]`` and the body
is ``[i32 LE command length][command UTF-8][i32 LE data length][data]``. ``OPEN_CAMERA`` carries a
:class:`CameraRequest`; ``CLOSE_CAMERA`` carries no data. No replies are sent on this channel.

Video channel (TCP, the headset listens, 12345 by default): ``[u32 BIG-endian L][L bytes]`` chunks,
each one H.264 Annex-B access unit.

Everything here is pure (no sockets) except the two small blocking helpers :func:`recv_exact` and
:func:`read_message`/:func:`read_chunk`, which take a socket-like object with ``recv_into``.
"""

from __future__ import annotations

import ipaddress
import struct
from dataclasses import dataclass

#: outer lengths above this are rejected (BRAL TcpClient/TcpServer check)
MAX_MESSAGE_BYTES = 10 * 1024 * 1024
#: video chunks above this are rejected by our receivers (an encoded 4K IDR frame is far smaller)
MAX_CHUNK_BYTES = MAX_MESSAGE_BYTES
CONTROL_PORT = 13579
VIDEO_PORT = 12345

OPEN_CAMERA = "OPEN_CAMERA"
CLOSE_CAMERA = "CLOSE_CAMERA"
COMMANDS = (OPEN_CAMERA, CLOSE_CAMERA)

CAMERA_REQUEST_MAGIC = b"\xca\xfe"
CAMERA_REQUEST_VERSION = 1
RENDER_MODE_STEREO_SBS = 2  # PXRCapture_RenderMode_3D

_BE_U32 = struct.Struct(">I")
_LE_I32 = struct.Struct("<i")
_REQUEST_INTS = struct.Struct("<7i")  # width, height, fps, bitrate, enableMvHevc, renderMode, port


class ProtocolError(ValueError):
    """Bytes that do not follow spec section 5 (the message says which rule they break)."""


@dataclass(frozen=True)
class CameraRequest:
    """What a headset asks for in ``OPEN_CAMERA``: size in pixels, fps, bitrate in bit/s, where to send.

    ``camera`` is the source name the headset's video_source.yml gives ("ZED", "VR"); ``ip``/``port``
    is where the headset's decoder listens (the sender connects back there).
    """

    width: int
    height: int
    fps: int
    bitrate: int
    port: int
    camera: str
    ip: str
    enable_mv_hevc: int = 0
    render_mode: int = RENDER_MODE_STEREO_SBS

    def pack(self) -> bytes:
        """The CameraRequest bytes (magic, version, 7 int32 LE, two 1-byte-length strings)."""
        for name in ("width", "height", "fps", "bitrate", "enable_mv_hevc", "render_mode", "port"):
            v = getattr(self, name)
            if not isinstance(v, int) or not -(2**31) <= v < 2**31:
                raise ProtocolError(f"CameraRequest.{name} must be an int32, got {v!r}")
        return (
            CAMERA_REQUEST_MAGIC
            + bytes([CAMERA_REQUEST_VERSION])
            + _REQUEST_INTS.pack(
                self.width,
                self.height,
                self.fps,
                self.bitrate,
                self.enable_mv_hevc,
                self.render_mode,
                self.port,
            )
            + _short_string(self.camera, "camera")
            + _short_string(self.ip, "ip")
        )

    @classmethod
    def unpack(cls, data: bytes) -> CameraRequest:
        """Parse CameraRequest bytes; raise ProtocolError on a wrong magic/version or truncation."""
        data = bytes(data)
        if len(data) < 3:
            raise ProtocolError(f"CameraRequest too short ({len(data)} bytes; the header alone is 3)")
        if data[:2] != CAMERA_REQUEST_MAGIC:
            raise ProtocolError(f"CameraRequest magic is {data[:2].hex(' ').upper()}, expected CA FE")
        if data[2] != CAMERA_REQUEST_VERSION:
            raise ProtocolError(
                f"CameraRequest version is {data[2]}, only version {CAMERA_REQUEST_VERSION} is known"
            )
        end = 3 + _REQUEST_INTS.size
        if len(data) < end:
            raise ProtocolError(f"CameraRequest truncated: {len(data)} bytes, the 7 int32 fields need {end}")
        width, height, fps, bitrate, mv_hevc, render_mode, port = _REQUEST_INTS.unpack_from(data, 3)
        camera, end = _read_short_string(data, end, "camera")
        ip, end = _read_short_string(data, end, "ip")
        if end != len(data):
            raise ProtocolError(f"CameraRequest has {len(data) - end} trailing bytes after the ip string")
        return cls(
            width=width,
            height=height,
            fps=fps,
            bitrate=bitrate,
            port=port,
            camera=camera,
            ip=ip,
            enable_mv_hevc=mv_hevc,
            render_mode=render_mode,
        )

    def problems(self, max_width: int = 8192, max_height: int = 8192) -> list[str]:
        """What makes this request unusable for an H.264 sender (empty when it is fine)."""
        out = []
        if not (16 <= self.width <= max_width) or self.width % 2:
            out.append(f"width {self.width} (must be even, 16..{max_width})")
        if not (16 <= self.height <= max_height) or self.height % 2:
            out.append(f"height {self.height} (must be even, 16..{max_height})")
        if not 1 <= self.fps <= 240:
            out.append(f"fps {self.fps} (must be 1..240)")
        if not 10_000 <= self.bitrate <= 500_000_000:
            out.append(f"bitrate {self.bitrate} bit/s (must be 10 kbit/s .. 500 Mbit/s)")
        if not 1 <= self.port <= 65535:
            out.append(f"port {self.port} (must be 1..65535)")
        try:
            ipaddress.ip_address(self.ip)
        except ValueError:
            out.append(f"ip {self.ip!r} (must be an IPv4 or IPv6 address)")
        return out


def _short_string(s: str, what: str) -> bytes:
    b = s.encode("utf-8")
    if len(b) > 255:
        raise ProtocolError(
            f"CameraRequest {what} is {len(b)} bytes in UTF-8; at most 255 fit a 1-byte length"
        )
    return bytes([len(b)]) + b


def _read_short_string(data: bytes, at: int, what: str) -> tuple[str, int]:
    if at >= len(data):
        raise ProtocolError(f"CameraRequest truncated: no length byte for the {what} string at offset {at}")
    n = data[at]
    if at + 1 + n > len(data):
        raise ProtocolError(
            f"CameraRequest truncated: {what} string says {n} bytes, {len(data) - at - 1} left"
        )
    try:
        return data[at + 1 : at + 1 + n].decode("utf-8"), at + 1 + n
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"CameraRequest {what} string is not UTF-8: {exc}") from None


def encode_body(command: str, data: bytes = b"") -> bytes:
    """The NetworkDataProtocol body: LE command length, command, LE data length, data."""
    c = command.encode("utf-8")
    return _LE_I32.pack(len(c)) + c + _LE_I32.pack(len(data)) + bytes(data)


def encode_message(command: str, data: bytes = b"") -> bytes:
    """One control message as sent in a single write: BE outer length + body."""
    body = encode_body(command, data)
    if len(body) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message body is {len(body)} bytes, above the 10 MiB limit")
    return _BE_U32.pack(len(body)) + body


def open_camera(request: CameraRequest) -> bytes:
    """The full OPEN_CAMERA message for ``request``."""
    return encode_message(OPEN_CAMERA, request.pack())


def close_camera() -> bytes:
    """The full CLOSE_CAMERA message (data length 0)."""
    return encode_message(CLOSE_CAMERA)


def check_outer_length(length: int) -> None:
    """Reject outer lengths <= 0 or > 10 MiB, as the headset app does."""
    if length <= 0 or length > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"outer length {length} is outside 1..{MAX_MESSAGE_BYTES} (10 MiB)")


def decode_body(body: bytes) -> tuple[str, bytes]:
    """Split a body into (command, data); raise ProtocolError on bad lengths or trailing bytes.

    An unknown command is not an error here (it parses); the caller decides what to do with it.
    """
    body = bytes(body)
    if len(body) < 8:
        raise ProtocolError(f"body is {len(body)} bytes; at least 8 (two int32 lengths) are needed")
    (clen,) = _LE_I32.unpack_from(body, 0)
    if clen <= 0 or 4 + clen + 4 > len(body):
        raise ProtocolError(f"command length {clen} does not fit a body of {len(body)} bytes")
    try:
        command = body[4 : 4 + clen].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"command is not UTF-8: {exc}") from None
    (dlen,) = _LE_I32.unpack_from(body, 4 + clen)
    start = 8 + clen
    if dlen < 0 or start + dlen != len(body):
        raise ProtocolError(
            f"data length {dlen} does not match the {len(body) - start} bytes left in the body"
        )
    return command, body[start:]


def decode_message(message: bytes) -> tuple[str, bytes]:
    """Parse one complete message (outer length included)."""
    if len(message) < 4:
        raise ProtocolError("message shorter than its 4-byte length")
    (length,) = _BE_U32.unpack_from(message, 0)
    check_outer_length(length)
    if len(message) - 4 != length:
        raise ProtocolError(f"outer length says {length} bytes, {len(message) - 4} follow")
    return decode_body(message[4:])


class ConnectionClosed(EOFError):
    """The peer closed the connection (cleanly, between messages, unless ``partial``)."""

    def __init__(self, partial: bool = False):
        super().__init__("connection closed mid-message" if partial else "connection closed")
        self.partial = partial


def recv_exact(sock, n: int, buf: bytearray | None = None) -> bytearray:
    """Read exactly ``n`` bytes from ``sock`` (blocking, honours the socket timeout)."""
    out = buf if buf is not None and len(buf) == n else bytearray(n)
    view = memoryview(out)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise ConnectionClosed(partial=got > 0)
        got += k
    return out


def read_body(sock) -> bytearray:
    """Read one control message's body. ProtocolError for a bad outer length (the stream cannot resync)."""
    (length,) = _BE_U32.unpack(recv_exact(sock, 4))
    check_outer_length(length)
    return recv_exact(sock, length)


def read_message(sock) -> tuple[str, bytes]:
    """Read and decode one control message from a socket."""
    return decode_body(read_body(sock))


def chunk_header(length: int) -> bytes:
    """The 4-byte big-endian length in front of each video chunk."""
    return _BE_U32.pack(length)


def read_chunk(sock, max_bytes: int = MAX_CHUNK_BYTES) -> bytearray:
    """Read one length-prefixed video chunk (one access unit)."""
    (length,) = _BE_U32.unpack(recv_exact(sock, 4))
    if length <= 0 or length > max_bytes:
        raise ProtocolError(f"video chunk length {length} is outside 1..{max_bytes}")
    return recv_exact(sock, length)
