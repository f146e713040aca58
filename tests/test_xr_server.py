"""A headset played on loopback against the pico/quest source: the spec's bytes, sessions, bad clients.

Every server binds 127.0.0.1 port 0 with discovery off (settings given explicitly, never the
user defaults of 0.0.0.0:63901 with broadcast on). Nothing here depends on how fast the machine
is: timeouts run on an injected clock (:class:`FakeClock`) and waits are for conditions, with
generous limits.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time

import numpy as np
import pytest

from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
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


class FakeClock:
    """The server's monotonic clock, moved only by the test."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


@pytest.fixture
def source():
    made = []

    def make(cls=PicoSource, clock=None, **kw):
        src = cls(settings(**kw), None)
        if clock is not None:
            src.server.clock = clock
        src.connect()
        made.append(src)
        return src

    yield make
    for s in made:
        s.close()


def timers_ran(src, rounds: int = 2) -> bool:
    """Wait until the server thread has run its timers ``rounds`` more times (so a clock change was seen)."""
    start = src.server.timer_rounds
    return bool(wait_for(lambda: src.server.timer_rounds >= start + rounds))


def identified(src, *serials: str) -> bool:
    return bool(wait_for(lambda: {h["serial"] for h in src.health()["headsets"]} >= set(serials)))


def wait_for(pred, timeout: float = 5.0, step: float = 0.005):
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


def closed_by_server(sock: socket.socket, timeout: float = 5.0) -> bool:
    """For a raw socket (no reader thread of its own): whether the server closed it."""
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


def test_latest_is_none_before_any_headset_and_never_waits_for_the_server(source):
    src = source()
    assert src.latest() is None
    assert src.health()["ever_connected"] is False
    out = []
    with src.server._driver_lock:  # the server thread's only lock: latest() must not need it
        reader = threading.Thread(target=lambda: out.append(src.latest()))
        reader.start()
        reader.join(timeout=10)
        assert not reader.is_alive() and out == [None]


def test_spec_handshake_heartbeat_and_tracking_split_and_coalesced(source):
    src = source()
    ref = full_frame(3.0)
    track = tracking_frame_bytes(ref)
    s = raw_client(src.port)
    # handshake + heartbeat + the first half of a tracking frame in one write, the rest byte-split
    s.sendall(SPEC_CONNECT + SPEC_VERSION + SPEC_HEARTBEAT + track[:7000])
    assert identified(src, "TestDevice")  # the first write was read: the rest arrives in other reads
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
    quest_frame = full_frame()
    quest_frame.body, quest_frame.trackers = None, {}  # a Quest has no PICO Motion Trackers
    with HeadsetEmulator("127.0.0.1", src.port, serial="2G0YC5ZF") as hs:
        hs.send_tracking(quest_frame)
        f = wait_for(src.latest)
        h = src.health()
    assert f.source == "quest" and h["profile"] == "quest"
    assert h["device"]["model"].startswith("Meta Quest") and h["device"]["unsupported"] == [
        "body",
        "trackers",
    ]
    assert not h["device"]["hand_radii"] and "Unity time" in h["device"]["predict_time"]
    rates = h["headsets"][0]["rates_hz"]
    assert rates["body"] is None and rates["trackers"] is None and rates["head"] == 0.0  # unsupported, not 0


def test_rates_say_unsupported_sections_are_unsupported_never_hiding_data():
    from xrtk.devices.xrobotoolkit.server import PICO, QUEST, Rates

    without = full_frame()
    without.body, without.trackers = None, {}
    quest, pico = Rates(0.0, QUEST.unsupported), Rates(0.0, PICO.unsupported)
    for r in (quest, pico):
        for _ in range(10):
            r.add(without)
        r.tick(1.0)
    assert quest.rates["frames"] == 10.0 and quest.rates["body"] is None and quest.rates["trackers"] is None
    assert pico.rates["body"] == 0.0 and pico.rates["trackers"] == 0.0  # PICO: possible, not sent
    quest.add(full_frame())  # a Quest that does send a body after all: counted, never hidden
    quest.tick(2.0)
    assert quest.rates["body"] == 1.0 and quest.rates["trackers"] == 1.0
    assert PICO.describe()["unsupported"] == [] and PICO.describe()["body_tracking"]


# ---- sessions: reconnects, several headsets, the sticky driving headset --------------------------


def estop_frame(t: float = 1.0):
    """A tracking frame with the left menu button (the default e-stop) and both grips pressed."""
    f = full_frame(t)
    f.left.menu = True
    f.left.grip = f.right.grip = 1.0
    return f


def test_same_serial_reconnecting_replaces_its_old_socket(source):
    src = source()
    a = HeadsetEmulator("127.0.0.1", src.port, serial="PA01").connect()
    a.send_tracking(full_frame())
    wait_for(lambda: src.health()["selected"] == "PA01")
    b = HeadsetEmulator("127.0.0.1", src.port, serial="PA01").connect()
    assert wait_for(lambda: src.health()["replaced"] == 1)
    assert a.wait_closed()
    b.send_tracking(full_frame())
    assert wait_for(src.latest) is not None
    assert [h["serial"] for h in src.health()["headsets"]] == ["PA01"]
    a.close()
    b.close()


def test_the_first_headset_to_send_tracking_drives_and_others_never_do(source, caplog):
    src = source()
    with (
        caplog.at_level(logging.INFO, "xrtk.xrobotoolkit"),
        HeadsetEmulator("127.0.0.1", src.port, serial="FIRST") as a,
        HeadsetEmulator("127.0.0.1", src.port, serial="SECOND") as b,
    ):
        assert (
            identified(src, "FIRST", "SECOND") and src.health()["selected"] is None
        )  # identifying is not enough
        fb = full_frame(2.0)
        b.send_tracking(fb)
        assert wait_for(lambda: src.health()["selected"] == "SECOND")
        a.send_tracking(estop_frame(1.0))
        assert wait_for(lambda: src.server.latest("FIRST"))  # received, listed, never returned
        assert src.latest().predict_time_us == fb.predict_time_us
        hs = {h["serial"]: h for h in src.headsets()}
        assert hs["SECOND"]["driving"] and not hs["FIRST"]["driving"]
    assert sum("SECOND" in r.getMessage() and "drives" in r.getMessage() for r in caplog.records) == 1


def test_driving_headset_gone_means_no_frames_until_it_comes_back(source):
    """Fault 5: another headset that identified earlier never takes over (it latched the e-stop)."""
    src = source()
    other = HeadsetEmulator("127.0.0.1", src.port, serial="OTHER").connect()
    assert identified(src, "OTHER")
    a = HeadsetEmulator("127.0.0.1", src.port, serial="DRIVER").connect()
    a.send_tracking(full_frame(1.0))
    assert wait_for(lambda: src.health()["selected"] == "DRIVER" and src.latest() is not None)
    other.send_tracking(estop_frame(2.0))
    a.close()
    assert wait_for(lambda: [h["serial"] for h in src.headsets()] == ["OTHER"])
    other.send_tracking(estop_frame(3.0))
    assert wait_for(lambda: src.server.latest("OTHER").predict_time_us == estop_frame(3.0).predict_time_us)
    assert src.latest() is None and src.health()["selected"] == "DRIVER"  # the robot holds
    back = HeadsetEmulator("127.0.0.1", src.port, serial="DRIVER").connect()
    assert identified(src, "DRIVER") and src.latest() is None  # nothing old comes back
    back.send_tracking(full_frame(4.0))
    assert wait_for(
        lambda: (f := src.latest()) is not None and f.predict_time_us == full_frame(4.0).predict_time_us
    )
    back.close()
    other.close()


def test_release_lets_the_next_other_headset_to_send_tracking_drive(source, caplog):
    src = source()
    assert src.release_headset() is None  # nothing drives yet
    with (
        caplog.at_level(logging.INFO, "xrtk.xrobotoolkit"),
        HeadsetEmulator("127.0.0.1", src.port, serial="A") as a,
        HeadsetEmulator("127.0.0.1", src.port, serial="B") as b,
    ):
        a.send_tracking(full_frame(1.0))
        assert wait_for(lambda: src.health()["selected"] == "A")
        assert src.release_headset() == "A"
        assert src.latest() is None and src.health()["selected"] is None
        a.send_tracking(full_frame(2.0))  # still streaming: it does not take the drive back
        assert wait_for(lambda: src.server.latest("A").predict_time_us == full_frame(2.0).predict_time_us)
        assert src.health()["selected"] is None and src.latest() is None
        b.send_tracking(full_frame(3.0))
        assert wait_for(lambda: src.health()["selected"] == "B")
        a.send_tracking(full_frame(4.0))
        assert wait_for(lambda: src.server.latest("A").predict_time_us == full_frame(4.0).predict_time_us)
        assert src.latest().predict_time_us == full_frame(3.0).predict_time_us
    assert any("released headset A" in r.getMessage() for r in caplog.records)


def test_a_released_headset_drives_again_after_reconnecting(source):
    src = source()
    with HeadsetEmulator("127.0.0.1", src.port, serial="A") as a:
        a.send_tracking(full_frame(1.0))
        assert wait_for(lambda: src.health()["selected"] == "A")
        assert src.release_headset() == "A"
    with HeadsetEmulator("127.0.0.1", src.port, serial="A") as again:
        again.send_tracking(full_frame(2.0))
        assert wait_for(lambda: src.health()["selected"] == "A" and src.latest() is not None)


def test_headset_pinned_by_serial(source):
    src = source(serial="SECOND")
    assert src.health()["selected"] == "SECOND" and src.health()["pinned"]
    with (
        HeadsetEmulator("127.0.0.1", src.port, serial="FIRST") as a,
        HeadsetEmulator("127.0.0.1", src.port, serial="SECOND") as b,
    ):
        a.send_tracking(full_frame(1.0))
        wait_for(lambda: src.server.latest("FIRST"))
        assert src.latest() is None
        assert src.release_headset() is None and src.health()["selected"] == "SECOND"  # pinned: no release
        b.send_tracking(full_frame(2.0))
        assert wait_for(src.latest).predict_time_us == full_frame(2.0).predict_time_us


def test_re_identification_with_the_enterprise_serial_keeps_driving(source):
    src = source()
    with HeadsetEmulator("127.0.0.1", src.port, serial="TestDevice") as hs:
        hs.send_tracking(full_frame())
        assert wait_for(lambda: src.health()["selected"] == "TestDevice")
        hs.serial = "PA9410MGJ6070001"
        hs.handshake()
        assert wait_for(lambda: src.health()["selected"] == "PA9410MGJ6070001")
        hs.send_tracking(full_frame(2.0))
        assert wait_for(
            lambda: (f := src.latest()) is not None and f.predict_time_us == full_frame(2.0).predict_time_us
        )


def test_waiting_for_a_headset_is_logged_until_one_identifies(source, caplog):
    clock = FakeClock()
    with caplog.at_level(logging.INFO, "xrtk.xrobotoolkit"):
        src = source(clock=clock, waiting_log_interval_s=5.0)

        def waiting():
            return [r for r in caplog.records if "waiting for a headset" in r.getMessage()]

        assert len(waiting()) == 1 and f"127.0.0.1:{src.port}" in waiting()[0].getMessage()
        assert "xrtk doctor" in waiting()[0].getMessage()
        clock.advance(4.9)
        assert timers_ran(src) and len(waiting()) == 1
        clock.advance(0.2)
        assert wait_for(lambda: len(waiting()) == 2)
        clock.advance(5.1)
        assert wait_for(lambda: len(waiting()) == 3)
        with HeadsetEmulator("127.0.0.1", src.port, serial="HERE"):
            assert wait_for(lambda: src.health()["ever_connected"])
            clock.advance(60.0)
            assert timers_ran(src) and len(waiting()) == 3  # never again once a headset identified


# ---- security: allowlists and the connection cap ----------------------------------------------


def test_serial_allowlist(source):
    src = source(allow_serials=["GOOD"])
    with HeadsetEmulator("127.0.0.1", src.port, serial="EVIL") as evil:
        assert evil.wait_closed()
    assert src.health()["bad_input"]["not_allowed"] == 1
    with HeadsetEmulator("127.0.0.1", src.port, serial="GOOD") as good:
        good.send_tracking(full_frame())
        assert wait_for(src.latest) is not None


def test_emulator_reader_that_runs_after_close_is_harmless(source, monkeypatch):
    """The race behind a flaky test_serial_allowlist: on a busy core the emulator's reader thread
    first ran after close() and set a timeout on the closed socket (OSError: Bad file descriptor)."""
    import types

    import xrtk.devices.xrobotoolkit.emulator as emu

    held: list[threading.Thread] = []

    class LateThread(threading.Thread):
        def start(self) -> None:  # run it later, by hand
            held.append(self)

    fake = types.SimpleNamespace(**{n: getattr(threading, n) for n in ("Lock", "Condition", "Event")})
    fake.Thread = LateThread
    monkeypatch.setattr(emu, "threading", fake)
    src = source()
    hs = HeadsetEmulator("127.0.0.1", src.port, serial="LATE").connect()
    hs.close()
    errors: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda args: errors.append(args.exc_value))
    for t in held:
        threading.Thread.start(t)
        t.join(10)
    assert held and errors == [] and not hs.peer_closed.is_set()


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
    clock = FakeClock()
    src = source(clock=clock, identify_timeout_s=10.0)
    s = raw_client(src.port)
    assert wait_for(lambda: src.server.accepted == 1)
    clock.advance(9.9)
    assert timers_ran(src) and len(src.server._conns) == 1
    clock.advance(0.2)
    assert closed_by_server(s)
    s.close()
    assert src.health()["bad_input"]["ident_timeout"] == 1 and src.health()["headsets"] == []


def frames_in(src, serial: str) -> int:
    return next((h["frames"] for h in src.headsets() if h["serial"] == serial), -1)


def test_headset_that_stops_sending_heartbeats_is_dropped(source):
    clock = FakeClock()
    src = source(clock=clock, heartbeat_timeout_s=25.0)
    with HeadsetEmulator("127.0.0.1", src.port, serial="HB") as hs:
        assert wait_for(lambda: frames_in(src, "HB") == 2)  # identification and version
        for k in range(4):  # a heartbeat every 10 s keeps it alive well past the timeout
            clock.advance(10.0)
            hs.heartbeat()
            assert wait_for(lambda k=k: frames_in(src, "HB") == 3 + k)
            assert timers_ran(src)
        assert [h["serial"] for h in src.health()["headsets"]] == ["HB"]
        hs.send_tracking(full_frame())  # tracking alone does not count as a heartbeat
        assert wait_for(src.latest) is not None
        clock.advance(24.9)
        assert timers_ran(src) and not hs.peer_closed.is_set()
        clock.advance(0.2)
        assert hs.wait_closed()
    assert src.health()["bad_input"]["heartbeat_timeout"] == 1
    assert src.latest() is None and src.health()["selected"] == "HB"  # gone: the robot holds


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
    assert identified(src, "TestDevice")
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
            if k % 100 == 99:  # pace to at most 2,000/s (a slower machine just takes longer)
                delay = t0 + (k + 1) / 2000 - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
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
    clock = FakeClock()
    src = source(clock=clock, rtt_interval_s=1.0)
    with HeadsetEmulator("127.0.0.1", src.port, serial="RTT", answer_time_test=False) as hs:
        probe = hs.wait_received(lambda fr: b"timeTest" in fr.payload)
        assert probe is not None and probe.cmd == CMD_CONTROL_JSON
        assert json.loads(probe.payload) == {"functionName": "timeTest", "value": ""}
        clock.advance(0.025)
        hs.send(headset_frame(CMD_STATE_JSON, b"timeTest"))  # the app's bare answer
        h = wait_for(lambda: (x := src.health()["headsets"]) and x[0]["rtt_ms"] is not None and x[0])
        assert h["rtt_ms"] == pytest.approx(25.0)
        clock.advance(1.0)  # the next probe is due
        assert hs.wait_received(lambda fr: b"timeTest" in fr.payload and fr is not probe) is not None


def test_send_control_json(source):
    src = source()
    with HeadsetEmulator("127.0.0.1", src.port, serial="CTL") as hs:
        hs.send_tracking(full_frame())
        assert wait_for(lambda: src.health()["selected"] == "CTL")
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
    src = source(clock=FakeClock(), rtt_interval_s=1.0)  # the first probe goes out at once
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
    rx.settimeout(10.0)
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


def test_an_exception_decoding_one_frame_drops_that_frame_only(source, monkeypatch, caplog):
    """Any exception while handling a frame: that frame is dropped, counted, logged once with its
    traceback; the headset stays connected and keeps driving."""
    src = source()
    real = TrackingDecoder.decode_payload

    def explode(self, payload, recv_ns=0):
        if b"BOOM" in payload:
            raise RuntimeError("decoder bug")
        return real(self, payload, recv_ns)

    monkeypatch.setattr(TrackingDecoder, "decode_payload", explode)
    boom = headset_frame(CMD_STATE_JSON, envelope("BOOM", ""))
    with caplog.at_level(logging.WARNING, "xrtk.xrobotoolkit"), HeadsetEmulator("127.0.0.1", src.port) as hs:
        hs.send_tracking(full_frame(1.0))
        assert wait_for(src.latest) is not None
        for _ in range(3):
            hs.send(boom)
        hs.send_tracking(full_frame(2.0))
        assert wait_for(lambda: src.latest().predict_time_us == full_frame(2.0).predict_time_us)
        assert src.health()["bad_input"]["internal_error"] == 3 and not hs.peer_closed.is_set()
        assert src.server.running and src.health()["disconnects"] == 0
    logged = [r for r in caplog.records if "decoder bug" in r.getMessage()]
    assert len(logged) == 1 and logged[0].exc_info is not None


def test_a_consumer_callback_raising_does_not_cost_the_headset(source):
    src = source()
    calls = []

    def explode(serial, frame):
        calls.append(serial)
        raise RuntimeError("consumer bug")

    src.server.on_frame = explode
    with HeadsetEmulator("127.0.0.1", src.port, serial="BOOM") as a:
        a.send_tracking(full_frame(1.0))
        assert wait_for(lambda: len(calls) == 1)
        a.send_tracking(full_frame(2.0))
        assert wait_for(lambda: len(calls) == 2)
        assert not a.peer_closed.is_set() and src.health()["bad_input"]["internal_error"] == 2


def test_deeply_nested_json_does_not_cut_the_headset_off(source):
    """Fault 4: nesting 1000 deep raised RecursionError in the decoder; the server called it a bug
    and disconnected the headset."""
    src = source()
    deep = "[" * 1000 + "]" * 1000
    bad = [
        ('{"functionName":"Tracking","value":"x","extra":' + deep + "}").encode(),
        envelope("Tracking", '{"extra":' + deep + "}").encode(),
        (
            '{"functionName":"Tracking","value":"{\\"x\\":'
            + deep.replace("[", "\\u005b").replace("]", "\\u005d")
            + '}"}'
        ).encode(),
        ("{" * 200000).encode(),
    ]
    with HeadsetEmulator("127.0.0.1", src.port, serial="DEEP") as hs:
        hs.send_tracking(full_frame(1.0))
        assert wait_for(src.latest) is not None
        for k, p in enumerate(bad, 1):  # one at a time: tracking frames in one read supersede each other
            hs.send(headset_frame(CMD_STATE_JSON, p))
            assert wait_for(lambda k=k: src.health()["bad_input"].get("nesting") == k)
        hs.send_tracking(full_frame(2.0))
        assert wait_for(lambda: src.latest().predict_time_us == full_frame(2.0).predict_time_us)
        assert not hs.peer_closed.is_set() and src.health()["selected"] == "DEEP"
    bad_input = src.health()["bad_input"]
    assert bad_input["nesting"] == 4 and "internal_error" not in bad_input


def test_implausible_values_are_counted_in_health(source):
    src = source()
    f = full_frame(1.0)
    f.left.grip = 1e300
    with HeadsetEmulator("127.0.0.1", src.port) as hs:
        hs.send_tracking(f)
        g = wait_for(src.latest)
        assert g.left is None and g.right is not None
    assert src.health()["implausible"] == {"grip": 1}


def test_close_is_idempotent_and_safe_before_connect():
    src = PicoSource(settings(), None)
    src.close()  # never connected
    src.connect()
    port = src.port
    src.close()
    src.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
