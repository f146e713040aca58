"""The 13579 control-channel codec against spec section 5, byte by byte, and every malformed input."""

from __future__ import annotations

import dataclasses
import re
import socket
import struct
from pathlib import Path

import pytest

from xrtk.devices.video import protocol as P

# The spec's example (OPEN_CAMERA for ZED, 2560x720@60, 4 Mbit/s, 72 bytes) with its 13-character reply
# address swapped for a loopback one of the same length; test_matches_the_spec_document checks the
# original bytes as printed in ../shared/spec.
SPEC_IP = "127.100.1.176"
SPEC_OPEN = (
    bytes.fromhex("000000440b000000")
    + b"OPEN_CAMERA"
    + bytes.fromhex("31000000")
    + bytes.fromhex("cafe01000a0000d00200003c00000000093d00000000000200000039300000")
    + b"\x03ZED"
    + b"\x0d"
    + SPEC_IP.encode()
)
SPEC_CLOSE = bytes.fromhex("000000140c000000") + b"CLOSE_CAMERA" + bytes.fromhex("00000000")
SPEC_REQUEST = P.CameraRequest(
    width=2560, height=720, fps=60, bitrate=4_000_000, port=12345, camera="ZED", ip=SPEC_IP
)
SPEC_FILE = Path(__file__).resolve().parents[1].parent / "shared" / "spec" / "xrobotoolkit-protocol.md"


def _spec_tokens(line: str) -> bytes:
    out = b""
    for hexes, text in re.findall(r'([0-9A-F]{2})|"([^"]*)"', line):
        out += bytes.fromhex(hexes) if hexes else text.encode()
    return out


@pytest.mark.shared("spec/xrobotoolkit-protocol.md")
def test_matches_the_spec_document():
    block = re.search(r"Example OPEN_CAMERA for ZED.*?```\n(.*?)```", SPEC_FILE.read_text(), re.DOTALL).group(
        1
    )
    open_lines, close_line = block.split("CLOSE_CAMERA:")
    spec_open = _spec_tokens(open_lines)
    ip = re.findall(r'"([0-9.]+)"', open_lines)[-1]
    assert len(spec_open) == 72
    assert P.open_camera(dataclasses.replace(SPEC_REQUEST, ip=ip)) == spec_open
    assert P.close_camera() == _spec_tokens(close_line)


def test_spec_example_bytes_exactly():
    assert len(SPEC_OPEN) == 72
    assert P.open_camera(SPEC_REQUEST) == SPEC_OPEN
    assert P.close_camera() == SPEC_CLOSE
    assert len(SPEC_REQUEST.pack()) == 49  # 3 + 7*4 + 1+3 + 1+13


def test_spec_example_decodes():
    command, data = P.decode_message(SPEC_OPEN)
    assert command == "OPEN_CAMERA"
    req = P.CameraRequest.unpack(data)
    assert req == SPEC_REQUEST
    assert req.enable_mv_hevc == 0 and req.render_mode == 2
    assert req.problems() == []
    assert P.decode_message(SPEC_CLOSE) == ("CLOSE_CAMERA", b"")


def test_outer_length_is_big_endian_inner_little_endian():
    msg = P.encode_message("X", b"\x01\x02")
    assert msg[:4] == struct.pack(">I", len(msg) - 4)
    assert msg[4:8] == struct.pack("<i", 1)
    assert msg[9:13] == struct.pack("<i", 2)


def test_roundtrip_utf8_strings_and_limits():
    req = P.CameraRequest(
        width=2160, height=810, fps=60, bitrate=20971520, port=1, camera="VR" * 127 + "x", ip="127.0.0.1"
    )
    assert P.CameraRequest.unpack(req.pack()) == req  # 255-byte camera name fits
    with pytest.raises(P.ProtocolError, match="255"):
        P.CameraRequest(width=1, height=1, fps=1, bitrate=1, port=1, camera="é" * 128, ip="x").pack()
    with pytest.raises(P.ProtocolError, match="255"):
        P.CameraRequest(width=1, height=1, fps=1, bitrate=1, port=1, camera="ZED", ip="1" * 256).pack()
    with pytest.raises(P.ProtocolError, match="int32"):
        P.CameraRequest(width=2**31, height=1, fps=1, bitrate=1, port=1, camera="ZED", ip="x").pack()


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda b: b"\xca\xfd" + b[2:], "magic is CA FD"),
        (lambda b: b"\xfe\xca" + b[2:], "magic"),
        (lambda b: b[:2] + b"\x02" + b[3:], "version is 2"),
        (lambda b: b[:2], "too short"),
        (lambda b: b[:20], "truncated"),
        (lambda b: b[:31], "no length byte for the camera"),
        (lambda b: b[:33], "camera string says 3"),
        (lambda b: b[:-1], "ip string says 13"),
        (lambda b: b + b"\x00", "trailing"),
        (lambda b: b[:31] + b"\xff" + b[32:], "camera string says 255"),
        (lambda b: b[:31] + b"\x03\xff\xfe\xfd" + b[35:], "not UTF-8"),
    ],
)
def test_bad_camera_requests(mutate, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.CameraRequest.unpack(mutate(SPEC_REQUEST.pack()))


@pytest.mark.parametrize("length", [0, P.MAX_MESSAGE_BYTES + 1, 0xFFFFFFFF])
def test_outer_length_limits(length):
    with pytest.raises(P.ProtocolError, match=r"outside 1..10485760"):
        P.check_outer_length(length)


def test_outer_length_10mib_allowed():
    P.check_outer_length(P.MAX_MESSAGE_BYTES)
    P.check_outer_length(1)


@pytest.mark.parametrize(
    "body, match",
    [
        (b"\x00" * 7, "at least 8"),
        (struct.pack("<i", 0) + struct.pack("<i", 0), "command length 0"),
        (struct.pack("<i", -5) + b"abcd" + struct.pack("<i", 0), "command length -5"),
        (struct.pack("<i", 100) + b"OPEN" + struct.pack("<i", 0), "command length 100"),
        (struct.pack("<i", 4) + b"OPEN" + struct.pack("<i", 5) + b"abc", "data length 5"),
        (struct.pack("<i", 4) + b"OPEN" + struct.pack("<i", -1), "data length -1"),
        (struct.pack("<i", 4) + b"OPEN" + struct.pack("<i", 0) + b"x", "data length 0"),
        (struct.pack("<i", 2) + b"\xff\xfe" + struct.pack("<i", 0), "not UTF-8"),
    ],
)
def test_bad_bodies(body, match):
    with pytest.raises(P.ProtocolError, match=match):
        P.decode_body(body)


def test_decode_message_length_mismatch():
    with pytest.raises(P.ProtocolError, match="outer length says"):
        P.decode_message(SPEC_OPEN[:-1])
    with pytest.raises(P.ProtocolError, match="shorter"):
        P.decode_message(b"\x00\x00")


def test_unknown_command_parses():
    assert P.decode_message(P.encode_message("REBOOT", b"\x01")) == ("REBOOT", b"\x01")


def test_request_problems():
    bad = P.CameraRequest(
        width=1281, height=0, fps=0, bitrate=5, port=70000, camera="ZED", ip="headset.local"
    )
    text = "; ".join(bad.problems())
    for word in ("width 1281", "height 0", "fps 0", "bitrate 5", "port 70000", "ip 'headset.local'"):
        assert word in text


def test_read_message_and_chunks_from_a_socket():
    a, b = socket.socketpair()
    with a, b:
        # split across writes: the reader must reassemble
        a.sendall(SPEC_OPEN[:5])
        a.sendall(SPEC_OPEN[5:] + SPEC_CLOSE)
        assert P.read_message(b)[0] == "OPEN_CAMERA"
        assert P.read_message(b) == ("CLOSE_CAMERA", b"")
        a.sendall(P.chunk_header(3) + b"\x00\x00\x01")
        assert P.read_chunk(b) == b"\x00\x00\x01"
        a.sendall(struct.pack(">I", 0))
        with pytest.raises(P.ProtocolError, match="chunk length 0"):
            P.read_chunk(b)
        a.sendall(struct.pack(">I", P.MAX_MESSAGE_BYTES + 1))
        with pytest.raises(P.ProtocolError, match="outside"):
            P.read_body(b)
        a.sendall(b"\x00\x00")
        a.shutdown(socket.SHUT_WR)
        with pytest.raises(P.ConnectionClosed) as info:
            P.read_message(b)
        assert info.value.partial
