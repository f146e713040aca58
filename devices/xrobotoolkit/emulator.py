"""A loopback headset: speaks the app's side of the link (for the benchmark, self-tests and tests).

It connects like the app (0x19 ``"<SN>|-1"`` then 0x6C ``"<SN>|1.0|<version>"``), sends 0x23
heartbeats and 0x6D tracking frames stamped in Unix milliseconds, and, like the app's receive
thread, answers any 0x5F frame containing ``timeTest`` with a bare ``timeTest`` 0x6D frame.

Its reader thread owns the socket it was started with (never ``self.sock``, which ``close()``
clears); ``close()`` shuts the socket down, joins the reader, and only then closes it, so the
reader never touches a closed descriptor. ``wait_closed()`` waits for the server to close the link.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from xrtk import xrframe
from xrtk.devices.xrobotoolkit.encode import tracking_payload
from xrtk.devices.xrobotoolkit.framing import (
    CMD_CONNECT,
    CMD_HEARTBEAT,
    CMD_STATE_JSON,
    CMD_VERSION,
    HEAD_FROM_HEADSET,
    HEAD_FROM_PC,
    Frame,
    FrameParser,
    encode_frame,
)
from xrtk.types import XRFrame


def headset_frame(cmd: int, payload: bytes | str, timestamp: int | None = None) -> bytes:
    """A frame as the headset writes it (head 0x3F, Unix-ms stamp)."""
    return encode_frame(cmd, payload, head=HEAD_FROM_HEADSET, timestamp=timestamp)


def full_frame(t: float = 1.234, seed: int = 1) -> XRFrame:
    """A full tracking frame: head, both controllers, both hands (26 joints), 24 body joints with
    velocities, and 3 motion trackers (what the benchmark decodes; ~15 kB on the wire)."""
    from xrtk.devices.synthetic import SyntheticOperator, SyntheticSettings

    f = SyntheticOperator(SyntheticSettings()).frame_at(t)
    rng = np.random.default_rng(seed)
    assert f.body is not None
    vel = [rng.normal(size=(24, 3)) * 0.1 for _ in range(4)]
    f.body = xrframe.body(f.body.poses, *vel, 1733287634681000 + np.arange(24))
    extra = xrframe.tracker("PC2310SYNTH00003", xrframe.pose((0.1, -0.9, 0.1), (0.0, 0.0, 0.0, 1.0)))
    f.trackers = {
        sn: xrframe.tracker(sn, tr.pose, rng.normal(size=6) * 0.1, rng.normal(size=6) * 0.1)
        for sn, tr in [*f.trackers.items(), (extra.serial, extra)]
    }
    f.device_stamp_ns = 1733287634681000000 + int(t * 1e9)
    return f


class HeadsetEmulator:
    """A TCP client behaving like the XRoboToolkit app. Use as a context manager."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 63901,
        serial: str = "TestDevice",
        app_version: str = "1.1.1",
        answer_time_test: bool = True,
    ):
        self.host, self.port = host, port
        self.serial = serial
        self.app_version = app_version
        self.answer_time_test = answer_time_test
        self.sock: socket.socket | None = None
        self.received: list[Frame] = []
        self._lock = threading.Lock()
        self._got = threading.Condition()
        self._reader: threading.Thread | None = None
        self._closed = threading.Event()
        self.peer_closed = threading.Event()  # set when the server closed the connection

    def connect(self, handshake: bool = True) -> HeadsetEmulator:
        s = socket.create_connection((self.host, self.port), timeout=5.0)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(5.0)  # sendall; the reader blocks in recv until data, EOF or shutdown
        self.sock = s
        self._closed.clear()
        self.peer_closed.clear()
        self._reader = threading.Thread(target=self._read, args=(s,), daemon=True, name="headset-emulator")
        self._reader.start()
        if handshake:
            self.handshake()
        return self

    def handshake(self) -> None:
        self.send(
            headset_frame(CMD_CONNECT, f"{self.serial}|-1")
            + headset_frame(CMD_VERSION, f"{self.serial}|1.0|{self.app_version}")
        )

    def heartbeat(self) -> None:
        self.send(headset_frame(CMD_HEARTBEAT, self.serial))

    def send_tracking(self, frame: XRFrame | bytes) -> None:
        payload = frame if isinstance(frame, (bytes, bytearray)) else tracking_payload(frame)
        self.send(headset_frame(CMD_STATE_JSON, bytes(payload)))

    def send(self, data: bytes) -> None:
        sock = self.sock
        if sock is None:
            raise OSError("headset emulator: not connected")
        with self._lock:
            sock.sendall(data)

    def _read(self, sock: socket.socket) -> None:
        parser = FrameParser(head=HEAD_FROM_PC, known_commands=None, max_payload=1 << 20)
        while not self._closed.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            for fr in parser.feed(data):
                with self._got:
                    self.received.append(fr)
                    self._got.notify_all()
                if self.answer_time_test and b"timeTest" in fr.payload:
                    try:
                        with self._lock:
                            sock.sendall(headset_frame(CMD_STATE_JSON, b"timeTest"))
                    except OSError:
                        break
        if not self._closed.is_set():
            self.peer_closed.set()

    def wait_received(self, predicate, timeout: float = 2.0) -> Frame | None:
        """The first received frame matching ``predicate``, waiting up to ``timeout`` s (None then)."""
        end = time.monotonic() + timeout
        with self._got:
            while True:
                for fr in self.received:
                    if predicate(fr):
                        return fr
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._got.wait(left)

    def wait_closed(self, timeout: float = 5.0) -> bool:
        """Whether the server closed the connection within ``timeout`` s."""
        return self.peer_closed.wait(timeout)

    def close(self) -> None:
        self._closed.set()
        sock, self.sock = self.sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes the reader; the descriptor stays valid
            except OSError:
                pass
        if self._reader is not None:
            if self._reader.is_alive():
                self._reader.join(timeout=5.0)
            self._reader = None
        if sock is not None:
            sock.close()

    def __enter__(self) -> HeadsetEmulator:  # noqa: PYI034
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()
