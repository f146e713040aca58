"""A headset played on loopback against the pico/quest source: the spec's bytes, sessions, bad clients.

Every server binds 127.0.0.1 port 0 with discovery off (settings given explicitly, never the
user defaults of 0.0.0.0:63901 with broadcast on).
"""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator, full_frame, headset_frame
from xrtk.devices.xrobotoolkit.encode import envelope, tracking_payload
from xrtk.devices.xrobotoolkit.framing import CMD_CONTROL_JSON, CMD_STATE_JSON, HEAD_FROM_PC, FrameParser
from xrtk.devices.xrobotoolkit.server import ServerSettings
from xrtk.devices.xrobotoolkit.source import PicoSource, QuestSource
from xrtk.settings import from_dict

SPEC_CONNECT = bytes.fromhex(
    "3F 19 0D 00 00 00 54 65 73 74 44 65 76 69 63 65 7C 2D 31 F9 66 FE 8F 93 01 00 00 A5"
)
SPEC_VERSION = bytes.fromhex(
    "3F 6C 14 00 00 00 54 65 73 74 44 65 76 69 63 65 7C 31 2E 30 7C 31 2E 31 2E 31 F9 66 FE 8F 93 01 00 00 A5"
)
SPEC_HEARTBEAT = bytes.fromhex("3F 23 0A 00 00 00 54 65 73 74 44 65 76 69 63 65 F9 66 FE 8F 93 01 00 00 A5")


def settings(**kw) -> ServerSettings:
    base = {"bind": "127.0.0.1", "port": 0, "discovery": False, "rtt_interval_s": 0.0}
    base.update(kw)
    return from_dict(ServerSettings, base)


@pytest.fixture
def source():
    made = []

    def make(cls=PicoSource, **kw):
        src = cls(settings(**kw), None)
        src.connect()
        made.append(src)
        return src

    yield make
    for s in made:
        s.close()


def wait_for(pred, timeout: float = 3.0, step: float = 0.005):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    return pred()


def raw_client(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def tracking_frame_bytes(frame=None) -> bytes:
    return headset_frame(CMD_STATE_JSON, tracking_payload(frame or full_frame()))


def assert_same_frame(f, ref, tol: float = 1e-6) -> None:
    """Every field of a frame decoded from the wire against the frame the headset encoded."""
    assert f.device_stamp_ns == ref.device_stamp_ns and f.predict_time_us == pytest.approx(
        ref.predict_time_us
    )
    assert f.input_mode == ref.input_mode and f.app_focus == ref.app_focus
    assert (
        np.allclose(f.head.pose.to_array(), ref.head.pose.to_array(), atol=tol)
        and f.head.status == ref.head.status
    )
    for side in ("left", "right"):
        a, b = f.controller(side), ref.controller(side)
        assert np.allclose(a.pose.to_array(), b.pose.to_array(), atol=tol) and np.allclose(a.axis, b.axis)
        assert (a.grip, a.trigger) == pytest.approx((b.grip, b.trigger))
        assert (a.axis_click, a.primary, a.secondary, a.menu) == (
            b.axis_click,
            b.primary,
            b.secondary,
            b.menu,
        )
        ha, hb = f.hand(side), ref.hand(side)
        assert np.allclose(ha.poses, hb.poses, atol=tol) and (ha.flags == hb.flags).all()
        assert np.allclose(ha.radii, hb.radii) and ha.active == hb.active and ha.scale == hb.scale
    for name in (
        "poses",
        "linear_velocity",
        "linear_acceleration",
        "angular_velocity",
        "angular_acceleration",
    ):
        assert np.allclose(getattr(f.body, name), getattr(ref.body, name), atol=tol), name
    assert (f.body.timestamps == ref.body.timestamps).all()
    assert list(f.trackers) == list(ref.trackers)
    for sn, t in ref.trackers.items():
        g = f.trackers[sn]
        assert np.allclose(g.pose.to_array(), t.pose.to_array(), atol=tol)
        assert np.allclose(g.velocity, t.velocity, atol=tol) and np.allclose(
            g.acceleration, t.acceleration, atol=tol
        )


def closed_by_server(sock: socket.socket, timeout: float = 3.0) -> bool:
    sock.settimeout(timeout)
    try:
        while True:
            data = sock.recv(4096)
            if not data:
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except TimeoutError:
        return False


# ---- the spec's byte sequences ----------------------------------------------------------------


def test_latest_is_none_before_any_headset(source):
    src = source()
    t0 = time.perf_counter()
    assert src.latest() is None
    assert time.perf_counter() - t0 < 0.1  # never blocks
    assert src.age_s() == float("inf")


def test_spec_handshake_heartbeat_and_tracking_split_and_coalesced(source):
    src = source()
    ref = full_frame(3.0)
    track = tracking_frame_bytes(ref)
    s = raw_client(src.port)
    # handshake + heartbeat + the first half of a tracking frame in one write, the rest byte-split
    s.sendall(SPEC_CONNECT + SPEC_VERSION + SPEC_HEARTBEAT + track[:7000])
    time.sleep(0.02)
    for i in range(7000, len(track), 997):
        s.sendall(track[i : i + 997])
    f = wait_for(src.latest)
    assert f is not None
    (hs,) = src.health()["headsets"]
    assert hs["serial"] == "TestDevice" and hs["app_version"] == "1.1.1" and hs["heartbeat_age_s"] is not None
    assert src.health()["selected"] == "TestDevice"
    assert f.source == "pico" and f.seq == 1 and f.recv_ns > 0
    assert_same_frame(f, ref)
    assert np.allclose(f.head.pose.to_array(), ref.head.pose.to_array(), atol=1e-6)
    assert np.allclose(f.left_hand.poses, ref.left_hand.poses, atol=1e-6)
    assert np.allclose(f.right_hand.poses, ref.right_hand.poses, atol=1e-6)
    assert np.allclose(f.body.poses, ref.body.poses, atol=1e-6) and len(f.trackers) == 3
    assert f.device_stamp_ns == ref.device_stamp_ns and f.left.trigger == pytest.approx(ref.left.trigger)
    # three tracking frames coalesced into one write: the newest wins
    frames = [full_frame(3.0 + k * 0.011) for k in range(1, 4)]
    s.sendall(b"".join(tracking_frame_bytes(x) for x in frames))
    f2 = wait_for(
        lambda: (g := src.latest()) is not None and g.predict_time_us == frames[-1].predict_time_us and g
    )
    assert f2
    assert_same_frame(f2, frames[-1])
    assert src.health()["bad_input"] == {} or set(src.health()["bad_input"]) <= {"superseded"}
    s.close()


def test_frames_before_identification_are_dropped(source):
    src = source()
    s = raw_client(src.port)
    s.sendall(tracking_frame_bytes())
    wait_for(lambda: src.health()["bad_input"].get("before_identification"))
    assert src.latest() is None
    s.sendall(SPEC_CONNECT + tracking_frame_bytes())
    assert wait_for(src.latest) is not None
    s.close()


def test_quest_profile(source):
    src = source(QuestSource)
    with HeadsetEmulator("127.0.0.1", src.port, serial="2G0YC5ZF") as hs:
        hs.send_tracking(full_frame())
        f = wait_for(src.latest)
    assert f.source == "quest" and src.health()["profile"] == "quest"


# ---- sessions: reconnects, several headsets, selection -----------------------------------------


def test_same_serial_reconnecting_replaces_its_old_socket(source):
    src = source()
    a = HeadsetEmulator("127.0.0.1", src.port, serial="PA01").connect()
    wait_for(lambda: src.health()["selected"] == "PA01")
    b = HeadsetEmulator("127.0.0.1", src.port, serial="PA01").connect()
    assert wait_for(lambda: src.health()["replaced"] == 1)
    assert closed_by_server(a.sock)
    b.send_tracking(full_frame())
    assert wait_for(src.latest) is not None
    assert [h["serial"] for h in src.health()["headsets"]] == ["PA01"]
    a.close()
    b.close()


def test_several_headsets_first_is_selected_by_default(source):
    src = source()
    with (
        HeadsetEmulator("127.0.0.1", src.port, serial="FIRST") as a,
        HeadsetEmulator("127.0.0.1", src.port, serial="SECOND") as b,
    ):
        wait_for(
            lambda: len(src.health()["headsets"]) == 2 and all(h["serial"] for h in src.health()["headsets"])
        )
        fa, fb = full_frame(1.0), full_frame(2.0)
        b.send_tracking(fb)
        wait_for(lambda: src.server.latest("SECOND"))
        a.send_tracking(fa)
        f = wait_for(lambda: src.latest())
        assert f.predict_time_us == fa.predict_time_us  # FIRST identified first
        assert src.server.latest("SECOND").predict_time_us == fb.predict_time_us


def test_headset_selected_by_serial(source):
    src = source(serial="SECOND")
    with (
        HeadsetEmulator("127.0.0.1", src.port, serial="FIRST") as a,
        HeadsetEmulator("127.0.0.1", src.port, serial="SECOND") as b,
    ):
        a.send_tracking(full_frame(1.0))
        wait_for(lambda: src.server.latest("FIRST"))
        assert src.latest() is None
        b.send_tracking(full_frame(2.0))
        assert wait_for(src.latest).predict_time_us == full_frame(2.0).predict_time_us


def test_re_identification_with_the_enterprise_serial(source):
    src = source()
    with HeadsetEmulator("127.0.0.1", src.port, serial="TestDevice") as hs:
        wait_for(lambda: src.health()["selected"] == "TestDevice")
        hs.serial = "PA9410MGJ6070001"
        hs.handshake()
        assert wait_for(lambda: src.health()["selected"] == "PA9410MGJ6070001")


# ---- security: allowlists and the connection cap ----------------------------------------------


def test_serial_allowlist(source):
    src = source(allow_serials=["GOOD"])
    with HeadsetEmulator("127.0.0.1", src.port, serial="EVIL") as evil:
        assert closed_by_server(evil.sock)
    assert src.health()["bad_input"]["not_allowed"] == 1
    with HeadsetEmulator("127.0.0.1", src.port, serial="GOOD") as good:
        good.send_tracking(full_frame())
        assert wait_for(src.latest) is not None


def test_address_allowlist(source):
    src = source(allow_addresses=["127.0.0.2/32"])  # a network the client (127.0.0.1) is not in
    s = raw_client(src.port)
    assert closed_by_server(s)
    s.close()
    assert src.health()["bad_input"]["not_allowed"] == 1
    src2 = source(allow_addresses=["127.0.0.1"])
    with HeadsetEmulator("127.0.0.1", src2.port) as hs:
        hs.send_tracking(full_frame())
        assert wait_for(src2.latest) is not None


def test_bad_allowlist_entry_is_a_settings_error():
    from xrtk.errors import ConfigError

    with pytest.raises(ConfigError, match="not an IP address"):
        settings(allow_addresses=["my-laptop"])


def test_ten_clients_at_once_with_a_cap(source):
    src = source(max_connections=4)
    socks: list[socket.socket] = []
    barrier = threading.Barrier(10)

    def connect():
        barrier.wait()
        socks.append(raw_client(src.port))

    threads = [threading.Thread(target=connect) for _ in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert wait_for(lambda: src.health()["accepted"] + src.health()["refused"] == 10)
    h = src.health()
    assert h["accepted"] == 4 and h["refused"] == 6 and h["bad_input"]["connection_cap"] == 6
    for s in socks:
        s.close()


def test_ten_headsets_at_once_all_served(source):
    src = source(max_connections=16)
    hss = [HeadsetEmulator("127.0.0.1", src.port, serial=f"HS{i:02d}") for i in range(10)]
    threads = [threading.Thread(target=h.connect) for h in hss]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    payload = tracking_payload(full_frame())
    for h in hss:
        h.send_tracking(payload)
    assert wait_for(lambda: all(src.server.latest(f"HS{i:02d}") for i in range(10)))
    assert len(src.health()["headsets"]) == 10
    for h in hss:
        h.close()


# ---- misbehaving clients ----------------------------------------------------------------------


def test_client_that_connects_and_sends_nothing_is_closed(source):
    src = source(identify_timeout_s=0.2)
    s = raw_client(src.port)
    assert closed_by_server(s, timeout=3.0)
    s.close()
    assert src.health()["bad_input"]["ident_timeout"] == 1 and src.health()["headsets"] == []


def test_headset_that_stops_sending_heartbeats_is_dropped(source):
    src = source(heartbeat_timeout_s=0.3)
    with HeadsetEmulator("127.0.0.1", src.port, serial="HB") as hs:
        for _ in range(4):  # heartbeats keep it alive past the timeout
            hs.heartbeat()
            time.sleep(0.1)
        assert [h["serial"] for h in src.health()["headsets"]] == ["HB"]
        hs.send_tracking(full_frame())  # tracking alone does not count as a heartbeat
        assert closed_by_server(hs.sock, timeout=3.0)
    assert src.health()["bad_input"]["heartbeat_timeout"] == 1
    assert src.latest() is not None  # the last frame stays readable; its age grows


def test_junk_wrong_tail_and_oversize_on_the_wire(source):
    src = source(max_frame_bytes=65536)
    s = raw_client(src.port)
    good = tracking_frame_bytes(full_frame(4.0))
    bad_tail = bytearray(tracking_frame_bytes(full_frame(5.0)))
    bad_tail[-1] = 0x00
    oversize = bytes([0x3F, CMD_STATE_JSON]) + (10 << 20).to_bytes(4, "little")
    s.sendall(SPEC_CONNECT + b"\x00junk\xff" + bytes(bad_tail) + oversize + b"more junk" + good)
    f = wait_for(lambda: (g := src.latest()) is not None and g)
    assert f.predict_time_us == full_frame(4.0).predict_time_us
    bad = src.health()["bad_input"]
    assert bad["bad_tail"] >= 1 and bad["oversize"] == 1 and bad["junk_bytes"] > 10
    s.close()


def test_truncated_frame_at_disconnect(source):
    src = source()
    s = raw_client(src.port)
    s.sendall(SPEC_CONNECT + tracking_frame_bytes()[:5000])
    wait_for(lambda: src.health()["selected"])
    s.close()
    assert wait_for(lambda: src.health()["bad_input"].get("truncated") == 1)
    assert src.latest() is None


def test_bad_payloads_on_the_wire_never_reach_latest(source):
    src = source()
    with HeadsetEmulator("127.0.0.1", src.port) as hs:
        hs.send(headset_frame(CMD_STATE_JSON, b"\xff\xfe\xfd"))
        hs.send(headset_frame(CMD_STATE_JSON, b"{not json"))
        hs.send(
            headset_frame(
                CMD_STATE_JSON, json.dumps({"functionName": "Tracking", "value": {"a": 1}}).encode()
            )
        )
        hs.send(
            headset_frame(
                CMD_STATE_JSON, envelope("Tracking", '{"Head":{"pose":"NaN,0,0,0,0,0,1"}}').encode()
            )
        )
        wait_for(lambda: len(src.health()["bad_input"]) >= 4)
        f = src.latest()
        assert f is None or f.head is None
        assert {"utf8", "json", "envelope", "nonfinite"} <= set(src.health()["bad_input"])


def test_flood_of_2000_frames_per_second(source):
    """2,000 full frames in ~1 s (bounded in count and time): the server keeps up, latest is the last."""
    src = source()
    payloads = [tracking_payload(full_frame(k * 0.0005)) for k in range(2)]
    frames = [headset_frame(CMD_STATE_JSON, p) for p in payloads]
    other = HeadsetEmulator("127.0.0.1", src.port, serial="QUIET").connect()
    with HeadsetEmulator("127.0.0.1", src.port, serial="FLOOD") as hs:
        t0 = time.monotonic()
        for k in range(2000):
            hs.send(frames[k % 2])
            if k % 100 == 99:  # pace to 2,000/s
                delay = t0 + (k + 1) / 2000 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        assert time.monotonic() - t0 < 5.0
        last = full_frame(9.0)
        hs.send_tracking(last)
        f = wait_for(
            lambda: (
                (g := src.server.latest("FLOOD")) is not None and g.predict_time_us == last.predict_time_us
            )
        )
        assert f
        other.heartbeat()  # the other headset is still served
        assert wait_for(
            lambda: any(
                h["serial"] == "QUIET" and h["heartbeat_age_s"] is not None for h in src.health()["headsets"]
            )
        )
        h = next(x for x in src.health()["headsets"] if x["serial"] == "FLOOD")
        assert h["frames"] == 2000 + 1 + 2  # every frame parsed (decoded or superseded), plus the handshake
        bad = src.health()["bad_input"]
        assert set(bad) <= {"superseded"}
        assert h["tracking_frames"] + bad.get("superseded", 0) == 2001
    other.close()


# ---- to the headset: control JSON and the timeTest round trip -----------------------------------


def test_time_test_rtt_is_measured(source):
    src = source(rtt_interval_s=0.05)
    with HeadsetEmulator("127.0.0.1", src.port, serial="RTT") as hs:
        probe = hs.wait_received(lambda fr: b"timeTest" in fr.payload)
        assert probe is not None and probe.cmd == CMD_CONTROL_JSON
        assert json.loads(probe.payload) == {"functionName": "timeTest", "value": ""}
        h = wait_for(lambda: (x := src.health()["headsets"]) and x[0]["rtt_ms"] is not None and x[0])
        assert h and 0 < h["rtt_ms"] < 1000


def test_send_control_json(source):
    src = source()
    with HeadsetEmulator("127.0.0.1", src.port, serial="CTL") as hs:
        wait_for(lambda: src.health()["selected"] == "CTL")
        src.send_control("RequestVRCamera", json.dumps({"on": 1, "port": 12345}))
        fr = hs.wait_received(lambda fr: b"RequestVRCamera" in fr.payload)
        assert fr is not None and fr.cmd == 0x5F
        env = json.loads(fr.payload)
        assert env["functionName"] == "RequestVRCamera" and json.loads(env["value"]) == {
            "on": 1,
            "port": 12345,
        }
    with pytest.raises(ValueError, match="64497"):
        src.send_control("Big", "x" * 70000)


def test_pc_frames_are_what_the_headset_parser_expects(source):
    src = source(rtt_interval_s=0.05)
    s = raw_client(src.port)
    s.sendall(SPEC_CONNECT)
    s.settimeout(2.0)
    data = s.recv(4096)
    assert data[0] == HEAD_FROM_PC  # the headset drops its whole buffer otherwise
    (fr,) = FrameParser(head=HEAD_FROM_PC, known_commands=None).feed(data)
    assert fr.cmd == CMD_CONTROL_JSON and len(data) == len(fr.payload) + 15
    s.close()


def test_port_in_use_is_a_clear_error(source):
    from xrtk.errors import DeviceError

    src = source()
    other = PicoSource(settings(port=src.port), None)
    with pytest.raises(DeviceError, match="cannot listen"):
        other.connect()
    other.close()


def test_discovery_announcement_aimed_at_loopback():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(3.0)
    port = rx.getsockname()[1]
    src = PicoSource(
        settings(
            discovery=True, discovery_port=port, discovery_targets=["127.0.0.1"], discovery_interval_s=0.1
        ),
        None,
    )
    src.connect()
    try:
        data, _ = rx.recvfrom(2048)
        data2, _ = rx.recvfrom(2048)  # repeated every interval
    finally:
        src.close()
        rx.close()
    assert data[0] == 0xCF and data[1] == 0x7E and data[-1] == 0xA5
    n = int.from_bytes(data[2:6], "little")
    assert data[6 : 6 + n] == b"127.0.0.1" and len(data) == n + 15 and data2[1] == 0x7E


def test_an_exception_while_handling_one_headset_does_not_stop_the_server(source):
    src = source()
    calls = []

    def explode(serial, frame):
        calls.append(serial)
        if serial == "BOOM":
            raise RuntimeError("consumer bug")

    src.server.on_frame = explode
    with HeadsetEmulator("127.0.0.1", src.port, serial="BOOM") as a:
        a.send_tracking(full_frame())
        assert closed_by_server(a.sock)
    assert src.health()["bad_input"]["internal_error"] == 1 and src.server.running
    with HeadsetEmulator("127.0.0.1", src.port, serial="FINE") as b:
        b.send_tracking(full_frame())
        assert wait_for(lambda: src.server.latest("FINE")) is not None


def test_close_is_idempotent_and_safe_before_connect():
    src = PicoSource(settings(), None)
    src.close()  # never connected
    src.connect()
    port = src.port
    src.close()
    src.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
