"""The receiving side of the video protocol: what the headset app does, in Python.

:class:`StreamReceiver` listens for the video connection (TCP, 12345 on a headset), asks a sender
for a stream over its 13579 control channel (``OPEN_CAMERA``), reads the 4-byte big-endian
length-prefixed access units and decodes them with PyAV. It is the loopback "headset" of
``xrtk video test``, ``xrtk bench video`` and the tests, and the receiver inside the
``pico-camera`` video source (where the PICO on the robot is the sender).
"""

from __future__ import annotations

import collections
import logging
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import av

from xrtk.devices.video import protocol as P
from xrtk.devices.video.codec import H264Decoder
from xrtk.devices.video.pattern import read_code

log = logging.getLogger("xrtk.video.receiver")


@dataclass(slots=True)
class ReceivedFrame:
    """Receiver-side record of one decoded frame (monotonic ns); seq/capture from the pixel code."""

    index: int
    seq: int
    capture_ns: int
    header_ns: int
    received_ns: int
    decoded_ns: int
    nbytes: int


class StreamReceiver:
    """Plays the headset: listen, send OPEN_CAMERA, receive and decode one H.264 stream.

    ``on_frame(frame, received_ns)`` (optional) gets every decoded ``av.VideoFrame`` on the receiver
    thread. With ``read_codes`` the synthetic pattern's code is read from the luma plane and kept in
    ``records`` (the last ``max_records``). ``pause()`` stops reading the socket (a stalled headset).
    """

    def __init__(
        self,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        read_codes: bool = True,
        on_frame: Callable[[av.VideoFrame, int], None] | None = None,
        max_records: int = 100_000,
        accept_timeout_s: float = 10.0,
        recv_buffer_bytes: int = 0,
    ):
        self.listen_host = listen_host
        self.read_codes = read_codes
        self.on_frame = on_frame
        self.accept_timeout_s = accept_timeout_s
        self._server = socket.create_server((listen_host, listen_port))
        if recv_buffer_bytes:  # inherited by the accepted socket (tests of a slow headset)
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer_bytes)
        self._server.settimeout(0.2)
        self.port = self._server.getsockname()[1]
        self._control: socket.socket | None = None
        self._video: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reading = threading.Event()
        self._reading.set()
        self.connected = threading.Event()
        self.records: collections.deque[ReceivedFrame] = collections.deque(maxlen=max_records)
        self.code_width: int | None = None
        self.chunks = 0
        self.bytes = 0
        self.decoded = 0
        self.unreadable = 0
        self.decode_errors = 0
        self.first_chunk: bytes = b""
        self.ended = threading.Event()
        self.end_reason = ""
        self._lock = threading.Lock()

    # --- control -------------------------------------------------------------------------------
    def request(
        self,
        host: str,
        control_port: int = P.CONTROL_PORT,
        *,
        width: int,
        height: int,
        fps: int = 60,
        bitrate: int = 4_000_000,
        camera: str = "ZED",
        reply_ip: str | None = None,
        sbs: bool = True,
        render_mode: int = P.RENDER_MODE_STEREO_SBS,
        connect_timeout_s: float = 5.0,
    ) -> P.CameraRequest:
        """Connect to the sender's control port (once) and send OPEN_CAMERA for this receiver."""
        if self._control is None:
            self._control = socket.create_connection((host, control_port), timeout=connect_timeout_s)
            self._control.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        ip = reply_ip or self._control.getsockname()[0]
        req = P.CameraRequest(
            width=width,
            height=height,
            fps=fps,
            bitrate=bitrate,
            port=self.port,
            camera=camera,
            ip=ip,
            render_mode=render_mode,
        )
        self.code_width = width // 2 if sbs else width
        self.start()
        self._control.sendall(P.open_camera(req))
        return req

    def send_raw(self, data: bytes) -> None:
        """Write raw bytes on the control connection (tests of bad input)."""
        assert self._control is not None, "request() first"
        self._control.sendall(data)

    def close_camera(self) -> None:
        if self._control is not None:
            try:
                self._control.sendall(P.close_camera())
            except OSError:
                pass

    # --- video ---------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"xrtk-receiver-{self.port}", daemon=True)
            self._thread.start()

    def pause(self) -> None:
        """Stop reading the video socket (the sender's queue fills up)."""
        self._reading.clear()

    def resume(self) -> None:
        self._reading.set()

    def _run(self) -> None:
        deadline = time.monotonic() + self.accept_timeout_s
        conn = None
        try:
            while not self._stop.is_set():
                try:
                    conn, _ = self._server.accept()
                    break
                except TimeoutError:
                    if time.monotonic() > deadline:
                        self.end_reason = "no video connection arrived"
                        return
                except OSError:
                    return
            else:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(None)
            self._video = conn
            self.connected.set()
            self._receive(conn)
        finally:
            if conn is not None:
                conn.close()
            self.ended.set()

    def _receive(self, conn: socket.socket) -> None:
        decoder = H264Decoder()
        index = 0
        while not self._stop.is_set():
            if not self._reading.is_set():
                self._reading.wait(0.1)
                continue
            try:
                (length,) = struct.unpack(">I", P.recv_exact(conn, 4))
                header = time.monotonic_ns()
                if length <= 0 or length > P.MAX_CHUNK_BYTES:
                    raise P.ProtocolError(f"video chunk length {length} is outside 1..{P.MAX_CHUNK_BYTES}")
                au = P.recv_exact(conn, length)
            except P.ConnectionClosed:
                self.end_reason = "the sender closed the connection"
                return
            except P.ProtocolError as exc:
                self.end_reason = f"bad video chunk: {exc}"
                log.warning("receiver: %s", self.end_reason)
                return
            except OSError as exc:
                self.end_reason = f"video connection lost: {exc}"
                return
            received = time.monotonic_ns()
            if not self.chunks:
                self.first_chunk = bytes(au)
            self.chunks += 1
            self.bytes += len(au) + 4
            frames = decoder.decode(au)
            self.decode_errors = decoder.errors
            for frame in frames:
                decoded = time.monotonic_ns()
                self.decoded += 1
                if self.on_frame is not None:
                    self.on_frame(frame, received)
                if self.read_codes:
                    code = read_code(H264Decoder.luma(frame), self.code_width or frame.width)
                    if code is None:
                        self.unreadable += 1
                    else:
                        with self._lock:
                            self.records.append(
                                ReceivedFrame(index, code[0], code[1], header, received, decoded, len(au))
                            )
                index += 1

    def snapshot(self) -> list[ReceivedFrame]:
        with self._lock:
            return list(self.records)

    def close(self) -> None:
        """Close everything (no CLOSE_CAMERA: call :meth:`close_camera` first for a polite goodbye)."""
        self._stop.set()
        self._reading.set()
        for s in (self._video, self._control, self._server):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        if self._thread is not None:
            self._thread.join(timeout=3.0)

    def health(self) -> dict[str, Any]:
        return {
            "port": self.port,
            "chunks": self.chunks,
            "bytes": self.bytes,
            "decoded": self.decoded,
            "unreadable": self.unreadable,
            "decode_errors": self.decode_errors,
            "end_reason": self.end_reason,
        }

    def __enter__(self) -> StreamReceiver:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
