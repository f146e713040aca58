"""XRoboToolkit framing: the spec's exact bytes, reassembly, coalescing, resync, bad frames."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from xrtk.devices.xrobotoolkit.discovery import discovery_frame
from xrtk.devices.xrobotoolkit.framing import (
    CMD_CONNECT,
    CMD_CONTROL_JSON,
    CMD_HEARTBEAT,
    CMD_STATE_JSON,
    CMD_VERSION,
    HEAD_FROM_HEADSET,
    FrameParser,
    encode_frame,
)

TS = 1733287634681  # the spec's example stamp (ms)

# spec 2.4, byte for byte
SPEC_CONNECT = bytes.fromhex(
    "3F 19 0D 00 00 00 54 65 73 74 44 65 76 69 63 65 7C 2D 31 F9 66 FE 8F 93 01 00 00 A5"
)
SPEC_VERSION = bytes.fromhex(
    "3F 6C 14 00 00 00 54 65 73 74 44 65 76 69 63 65 7C 31 2E 30 7C 31 2E 31 2E 31 F9 66 FE 8F 93 01 00 00 A5"
)
SPEC_HEARTBEAT = bytes.fromhex("3F 23 0A 00 00 00 54 65 73 74 44 65 76 69 63 65 F9 66 FE 8F 93 01 00 00 A5")
SPEC_FILE = Path(__file__).resolve().parents[1].parent / "shared" / "spec" / "xrobotoolkit-protocol.md"


def spec_discovery_example() -> tuple[str, bytes]:
    """Spec 2.2's example announcement (address text and frame bytes), read from ../shared."""
    m = re.search(
        r"Example \(IP ([0-9.]+), 28 bytes\).*?```\n([0-9A-F ]+)\n```", SPEC_FILE.read_text(), re.DOTALL
    )
    assert m, "the spec's discovery example was not found"
    return m.group(1), bytes.fromhex(m.group(2))


def test_encoder_reproduces_the_spec_bytes():
    assert encode_frame(CMD_CONNECT, "TestDevice|-1", head=HEAD_FROM_HEADSET, timestamp=TS) == SPEC_CONNECT
    assert (
        encode_frame(CMD_VERSION, "TestDevice|1.0|1.1.1", head=HEAD_FROM_HEADSET, timestamp=TS)
        == SPEC_VERSION
    )
    assert encode_frame(CMD_HEARTBEAT, "TestDevice", head=HEAD_FROM_HEADSET, timestamp=TS) == SPEC_HEARTBEAT


@pytest.mark.shared("spec/xrobotoolkit-protocol.md")
def test_discovery_frame_reproduces_the_spec_example():
    address, spec_bytes = spec_discovery_example()
    assert encode_frame(0x7E, address, timestamp=0x674FDED2) == spec_bytes
    d = discovery_frame(address)
    assert d[:19] == spec_bytes[:19] and d[-1] == 0xA5 and len(d) == 28


def test_pc_frames_use_head_cf_and_seconds():
    f = encode_frame(CMD_CONTROL_JSON, '{"functionName":"timeTest","value":""}')
    assert f[0] == 0xCF and f[1] == 0x5F and f[-1] == 0xA5
    stamp = int.from_bytes(f[-9:-1], "little")
    assert 1.6e9 < stamp < 1e10  # Unix seconds, not ms


def test_handshake_in_one_read():
    p = FrameParser()
    frames = p.feed(SPEC_CONNECT + SPEC_VERSION + SPEC_HEARTBEAT)
    assert [(f.cmd, f.payload) for f in frames] == [
        (CMD_CONNECT, b"TestDevice|-1"),
        (CMD_VERSION, b"TestDevice|1.0|1.1.1"),
        (CMD_HEARTBEAT, b"TestDevice"),
    ]
    assert all(f.timestamp == TS for f in frames)
    assert p.pending == 0 and p.junk_bytes == 0


def test_reassembly_byte_by_byte():
    p = FrameParser()
    out = []
    for b in SPEC_CONNECT + SPEC_VERSION:
        out += p.feed(bytes([b]))
    assert [f.cmd for f in out] == [CMD_CONNECT, CMD_VERSION]


def test_reassembly_across_arbitrary_splits():
    data = SPEC_CONNECT + encode_frame(CMD_STATE_JSON, b"x" * 5000, head=HEAD_FROM_HEADSET) + SPEC_HEARTBEAT
    for cut in (1, 5, 6, 7, 100, 5010, len(data) - 1):
        p = FrameParser()
        frames = p.feed(data[:cut]) + p.feed(data[cut:])
        assert [f.cmd for f in frames] == [CMD_CONNECT, CMD_STATE_JSON, CMD_HEARTBEAT], cut
        assert frames[1].payload == b"x" * 5000


def test_junk_between_frames_is_skipped_and_counted():
    p = FrameParser()
    frames = p.feed(b"\x00\xffGARBAGE" + SPEC_CONNECT + b"\x13\x37" + SPEC_HEARTBEAT + b"zz")
    assert [f.cmd for f in frames] == [CMD_CONNECT, CMD_HEARTBEAT]
    assert p.junk_bytes == 9 + 2 + 2


def test_wrong_tail_drops_the_frame_and_resyncs():
    bad = bytearray(SPEC_CONNECT)
    bad[-1] = 0xA4
    p = FrameParser()
    frames = p.feed(bytes(bad) + SPEC_HEARTBEAT)
    assert [f.cmd for f in frames] == [CMD_HEARTBEAT]
    assert p.bad_tail == 1


def test_truncated_frame_followed_by_a_good_one_is_recovered():
    # a frame cut short (its length claims more than was sent), then a complete frame
    truncated = encode_frame(CMD_STATE_JSON, b"y" * 40, head=HEAD_FROM_HEADSET)[:31]
    p = FrameParser()
    frames = p.feed(truncated + SPEC_HEARTBEAT + SPEC_HEARTBEAT + SPEC_HEARTBEAT)
    # the parser takes 55 bytes as the frame, finds no 0xA5 tail there, and rescans from the byte
    # after its head: the heartbeats inside the bogus frame are found again
    assert [f.cmd for f in frames] == [CMD_HEARTBEAT] * 3
    assert p.bad_tail == 1


def test_truncated_frame_at_close_is_pending():
    p = FrameParser()
    assert p.feed(SPEC_CONNECT[:-3]) == []
    assert p.pending == len(SPEC_CONNECT) - 3
    assert p.reset() == len(SPEC_CONNECT) - 3 and p.pending == 0


@pytest.mark.parametrize("length", [1 << 20, 0xFFFFFFFF])
def test_length_beyond_cap_is_refused_without_waiting(length):
    p = FrameParser(max_payload=64 * 1024)
    header = bytes([0x3F, CMD_STATE_JSON]) + length.to_bytes(4, "little")
    frames = p.feed(header + b"abc" + SPEC_HEARTBEAT)
    assert [f.cmd for f in frames] == [CMD_HEARTBEAT]
    assert p.oversize == 1 and p.pending == 0


def test_unknown_command_after_head_is_junk():
    p = FrameParser()
    frames = p.feed(b"?\x99\x01\x00\x00\x00" + SPEC_HEARTBEAT)
    assert [f.cmd for f in frames] == [CMD_HEARTBEAT]
    assert p.unknown_cmd == 1


def test_pc_head_is_not_accepted_from_a_headset():
    p = FrameParser()
    assert p.feed(encode_frame(CMD_HEARTBEAT, "x", timestamp=1)) == []
    assert p.frames == 0


def test_empty_payload_frame():
    p = FrameParser()
    (f,) = p.feed(encode_frame(CMD_HEARTBEAT, b"", head=HEAD_FROM_HEADSET, timestamp=5))
    assert f.payload == b"" and f.timestamp == 5
