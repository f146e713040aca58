"""xrtk.compat.xrobotoolkit_sdk: the official module's functions, shapes and semantics, on xrtk's server.

A loopback headset (the emulator) streams the scenario's messages; the getters are read in this
process. Waits are on conditions (a value arriving, a headset leaving) with generous deadlines.
"""

from __future__ import annotations

import importlib.util
import inspect
import json
import os
import re
import socket
import time
from pathlib import Path

import pytest
from sdk_scripts import scenario

from xrtk.devices.xrobotoolkit.emulator import HeadsetEmulator
from xrtk.devices.xrobotoolkit.framing import CMD_BYTES_TO_DEVICE, CMD_CONTROL_JSON

SPEC = Path(__file__).resolve().parents[1].parent / "shared" / "spec" / "xrobotoolkit-sdk-api.md"
EXTRAS = {"is_connected", "get_device_serial", "get_link_rtt_ms"}


def wait_until(predicate, timeout: float = 30.0) -> bool:
    """Poll ``predicate`` (the API is poll-only) until true or ``timeout`` s; its last value."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            return bool(predicate())
        time.sleep(0.005)
    return True


@pytest.fixture
def xrt(tmp_path, monkeypatch):
    """The compat module with loopback settings (port 0, no discovery); ``xrt.port`` after init()."""
    from xrtk.compat import xrobotoolkit_sdk as mod

    monkeypatch.setenv("XRTK_SDK_BIND", "127.0.0.1")
    monkeypatch.setenv("XRTK_SDK_PORT", "0")
    monkeypatch.setenv("XRTK_SDK_DISCOVERY", "0")
    monkeypatch.setenv("XRTK_SDK_PORT_FILE", str(tmp_path / "port"))
    for name in ("XRTK_SDK_ALLOW", "XRTK_SDK_SERIALS", "XRTK_SDK_SERIAL"):
        monkeypatch.delenv(name, raising=False)
    mod.close()
    monkeypatch.setattr(mod, "_latest", mod._Latest())  # as just imported: no values of earlier tests
    yield mod
    mod.close()


def start(xrt, tmp_path) -> int:
    xrt.init()
    return int((tmp_path / "port").read_text())


def message(obj: dict, **top) -> bytes:
    return scenario.envelope_bytes({**obj, **top})


def stamped(xrt, stamp: int) -> bool:
    return wait_until(lambda: xrt.get_time_stamp_ns() == stamp)


def deliver(xrt, hs: HeadsetEmulator, obj: dict, stamp: int) -> None:
    """Send ``obj`` stamped ``stamp`` and wait until the getters show that message."""
    hs.send_tracking(message(obj, timeStampNs=stamp))
    assert stamped(xrt, stamp), f"the message stamped {stamp} never showed"


# ---- the function list ---------------------------------------------------------------------------
def official_names() -> set[str]:
    return set(re.findall(r"`([a-zA-Z_]+)\(", SPEC.read_text()))


@pytest.mark.shared("spec/xrobotoolkit-sdk-api.md")
def test_the_38_functions_of_the_spec_and_the_three_extras():
    from xrtk.compat import xrobotoolkit_sdk as mod

    names = official_names()
    assert len(names) == 38
    public = {n for n in mod.__all__ if callable(getattr(mod, n))}
    assert public == names | EXTRAS
    assert set(mod.__all__) == public


def test_same_names_and_parameters_as_the_installed_official_wheel():
    if importlib.util.find_spec("xrobotoolkit_sdk") is None:
        why = "the official xrobotoolkit-sdk wheel is not installed (pip install 'xrtk[sdk]')"
        if (
            os.environ.get("XRTK_REQUIRE_SDK") == "1"
        ):  # CI installs it (as for tests/test_pcservice_official.py)
            pytest.fail(f"{why} (XRTK_REQUIRE_SDK=1)", pytrace=False)
        pytest.skip(why)
    import xrobotoolkit_sdk as official

    from xrtk.compat import xrobotoolkit_sdk as mod

    theirs = {n for n in dir(official) if not n.startswith("_") and inspect.isbuiltin(getattr(official, n))}
    assert theirs == set(mod.__all__) - EXTRAS
    for name in theirs:  # e.g. "device_control_json(dev_id: str, json_str: str, /) -> int"
        sig = getattr(official, name).__doc__.splitlines()[0]
        params = re.search(r"\((.*)\)", sig).group(1)
        ours = str(inspect.signature(getattr(mod, name), eval_str=True)).split(" -> ")[0][1:-1]
        assert ours == params, name


# ---- before data ---------------------------------------------------------------------------------
def zeros_everywhere(xrt) -> None:
    assert xrt.get_headset_pose() == [0.0] * 7
    assert xrt.get_left_controller_pose() == [0.0] * 7 and xrt.get_right_controller_pose() == [0.0] * 7
    for f in (xrt.get_left_trigger, xrt.get_right_trigger, xrt.get_left_grip, xrt.get_right_grip):
        assert f() == 0.0 and type(f()) is float
    for f in (
        xrt.get_left_menu_button,
        xrt.get_right_menu_button,
        xrt.get_left_axis_click,
        xrt.get_right_axis_click,
        xrt.get_X_button,
        xrt.get_Y_button,
        xrt.get_A_button,
        xrt.get_B_button,
        xrt.is_body_data_available,
    ):
        assert f() is False
    assert xrt.get_left_axis() == [0.0, 0.0] == xrt.get_right_axis()
    assert xrt.get_left_hand_tracking_state() == [[0.0] * 7] * 26 == xrt.get_right_hand_tracking_state()
    assert xrt.get_left_hand_is_active() == 0 == xrt.get_right_hand_is_active()
    assert xrt.get_body_joints_pose() == [[0.0] * 7] * 24
    assert xrt.get_body_joints_velocity() == [[0.0] * 6] * 24 == xrt.get_body_joints_acceleration()
    assert xrt.get_body_joints_timestamp() == [0] * 24
    for f in (xrt.get_time_stamp_ns, xrt.get_body_timestamp_ns, xrt.get_motion_timestamp_ns):
        assert f() == 0 and type(f()) is int
    assert xrt.num_motion_data_available() == 0
    assert xrt.get_motion_tracker_pose() == [] == xrt.get_motion_tracker_serial_numbers()
    assert xrt.get_motion_tracker_velocity() == [] == xrt.get_motion_tracker_acceleration()


def test_zeros_before_init_and_before_the_headset(xrt, tmp_path):
    zeros_everywhere(xrt)
    assert xrt.is_connected() is False and xrt.get_device_serial() == "" and xrt.get_link_rtt_ms() is None
    start(xrt, tmp_path)
    zeros_everywhere(xrt)
    assert xrt.is_connected() is False


def test_returned_lists_are_fresh_objects(xrt, tmp_path):
    """A script may change what it got (as with the official module's lists): the next read is intact."""
    port = start(xrt, tmp_path)
    with scenario.StreamingHeadset(port, scenario.messages()):
        assert stamped(xrt, scenario.TIME_STAMP_NS)
        assert wait_until(xrt.is_body_data_available)
        hand = xrt.get_left_hand_tracking_state()
        hand[0][0] = 99.0
        body = xrt.get_body_joints_velocity()
        body[0][0] = 99.0
        assert xrt.get_left_hand_tracking_state()[0][0] != 99.0
        assert xrt.get_body_joints_velocity()[0][0] != 99.0
        assert all(type(v) is float for row in xrt.get_body_joints_pose() for v in row)
        assert all(type(v) is int for v in xrt.get_body_joints_timestamp())


# ---- latest value per section ----------------------------------------------------------------------
def test_a_section_missing_from_the_newest_message_keeps_its_values(xrt, tmp_path):
    a, b = scenario.tracking_objects()
    exp = scenario.expected()["functions"]
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL) as hs:
        deliver(xrt, hs, a, 1)
        assert xrt.get_X_button() is True and xrt.get_left_hand_is_active() == 1
        assert xrt.is_body_data_available() is False and xrt.num_motion_data_available() == 0
        hs.send_tracking(message(b, timeStampNs=2))  # body and motion only
        assert stamped(xrt, 2)
        assert xrt.is_body_data_available() is True
        assert xrt.get_headset_pose() == exp["get_headset_pose"]  # from message 1
        assert xrt.get_left_hand_tracking_state() == exp["get_left_hand_tracking_state"]
        pressed = json.loads(json.dumps(a))
        pressed["Controller"]["left"]["primaryButton"] = False
        del pressed["Hand"]
        deliver(xrt, hs, pressed, 3)
        assert xrt.get_X_button() is False  # the newest controller values
        assert xrt.get_left_hand_tracking_state() == exp["get_left_hand_tracking_state"]  # kept
        assert xrt.is_body_data_available() is True  # latched, as in the official module
        assert xrt.get_body_joints_pose() == exp["get_body_joints_pose"]
        assert xrt.get_motion_tracker_serial_numbers() == exp["get_motion_tracker_serial_numbers"]
        assert xrt.get_body_timestamp_ns() == scenario.BODY_TIME_STAMP_NS
        assert xrt.get_motion_timestamp_ns() == scenario.MOTION_TIME_STAMP_NS


def test_a_bad_section_is_dropped_and_the_previous_values_stay(xrt, tmp_path):
    """xrtk's checks apply: a non-unit quaternion drops that section (the official module takes it)."""
    a, _b = scenario.tracking_objects()
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL) as hs:
        deliver(xrt, hs, a, 1)
        good = xrt.get_headset_pose()
        bad = json.loads(json.dumps(a))
        bad["Head"]["pose"] = "0.1,1.5,0.2,0.5,0.5,0.5,0.9"
        bad["Controller"]["right"]["trigger"] = 0.5
        deliver(xrt, hs, bad, 2)
        assert xrt.get_right_trigger() == 0.5  # the rest of the message arrived
        assert xrt.get_headset_pose() == good


def test_motion_trackers_count_by_len_at_most_three(xrt, tmp_path):
    _a, b = scenario.tracking_objects()
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL) as hs:
        two = json.loads(json.dumps(b))
        two["Motion"]["len"] = 2  # the app's array never shrinks: the third entry is stale
        deliver(xrt, hs, two, 1)
        assert xrt.num_motion_data_available() == 2
        assert len(xrt.get_motion_tracker_pose()) == 2 == len(xrt.get_motion_tracker_velocity())
        four = json.loads(json.dumps(b))
        extra = dict(four["Motion"]["joints"][0], sn="PC2310MLJ5170099")
        four["Motion"]["joints"].append(extra)
        four["Motion"]["len"] = 4
        deliver(xrt, hs, four, 2)
        assert xrt.num_motion_data_available() == 3
        assert xrt.get_motion_tracker_serial_numbers() == [j["sn"] for j in b["Motion"]["joints"]]


def test_body_and_tracker_rows_are_the_wire_strings(xrt, tmp_path):
    """velocity = va, acceleration = wva, in the headset's order (not regrouped)."""
    _a, b = scenario.tracking_objects()
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL) as hs:
        deliver(xrt, hs, b, 1)
        j = b["Body"]["joints"][5]
        assert xrt.get_body_joints_velocity()[5] == [float(v) for v in j["va"].split(",")]
        assert xrt.get_body_joints_acceleration()[5] == [float(v) for v in j["wva"].split(",")]
        assert xrt.get_body_joints_timestamp()[5] == j["t"]
        t = b["Motion"]["joints"][1]
        assert xrt.get_motion_tracker_velocity()[1] == [float(v) for v in t["va"].split(",")]
        assert xrt.get_motion_tracker_acceleration()[1] == [float(v) for v in t["wva"].split(",")]


# ---- the headset link ----------------------------------------------------------------------------
def test_connected_serial_rtt_and_a_headset_that_leaves(xrt, tmp_path):
    a, _b = scenario.tracking_objects()
    port = start(xrt, tmp_path)
    hs = HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL).connect()
    try:
        assert wait_until(xrt.is_connected)  # identified: connected before any tracking
        assert xrt.get_device_serial() == scenario.SERIAL
        deliver(xrt, hs, a, 1)
        assert wait_until(lambda: xrt.get_link_rtt_ms() is not None)  # the 1 s timeTest probe
        rtt = xrt.get_link_rtt_ms()
        assert type(rtt) is float and rtt >= 0.0
    finally:
        hs.close()
    assert wait_until(lambda: not xrt.is_connected())
    assert xrt.get_link_rtt_ms() is None
    assert xrt.get_device_serial() == scenario.SERIAL  # the values are still that headset's
    assert xrt.get_time_stamp_ns() == 1  # kept, as the official module keeps them


def tracking_frames(xrt, serial: str) -> int:
    """How many tracking frames the server took from ``serial`` (test-only look inside the module)."""
    return sum(h["tracking_frames"] for h in xrt._session.server.headsets() if h["serial"] == serial)


def test_only_the_driving_headset_feeds_the_values(xrt, tmp_path):
    a, _b = scenario.tracking_objects()
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial="FIRST") as first:
        deliver(xrt, first, a, 1)
        with HeadsetEmulator("127.0.0.1", port, serial="SECOND") as second:
            second.send_tracking(message(a, timeStampNs=2))
            assert wait_until(lambda: tracking_frames(xrt, "SECOND") == 1)
            assert xrt.get_time_stamp_ns() == 1  # decoded, not taken
            assert xrt.get_device_serial() == "FIRST"
            deliver(xrt, first, a, 3)


def test_sends_reach_the_headset_byte_exact(xrt, tmp_path):
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL) as hs:
        assert wait_until(xrt.is_connected)
        text = '{"functionName":"CameraRecord",  "value":"{\\"on\\":1}"}'  # spacing kept as given
        assert xrt.device_control_json(scenario.SERIAL, text) == 0
        assert xrt.send_bytes_to_device(scenario.SERIAL, scenario.BLOB) == 0
        assert xrt.send_bytes_to_device(scenario.SERIAL, bytearray(b"\x00\x01")) == 0
        with pytest.raises(RuntimeError, match="no headset ''"):  # "": the driving one; none drives yet
            xrt.send_bytes_to_device("", b"\x05")
        deliver(xrt, hs, scenario.tracking_objects()[0], 1)
        assert xrt.send_bytes_to_device("", b"\x05") == 0
        sent = (
            (CMD_CONTROL_JSON, text.encode()),
            (CMD_BYTES_TO_DEVICE, scenario.BLOB),
            (CMD_BYTES_TO_DEVICE, b"\x05"),
        )
        for cmd, payload in sent:
            assert hs.wait_received(lambda fr, c=cmd, p=payload: fr.cmd == c and fr.payload == p, 30.0)


def test_a_send_right_before_close_still_goes_out(xrt, tmp_path):
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL) as hs:
        assert wait_until(xrt.is_connected)
        assert xrt.device_control_json(scenario.SERIAL, '{"functionName":"x","value":""}') == 0
        xrt.close()
        assert hs.wait_received(lambda fr: fr.cmd == CMD_CONTROL_JSON and b'"x"' in fr.payload, 30.0)


def test_send_errors_are_runtime_errors_with_one_line(xrt, tmp_path):
    with pytest.raises(RuntimeError, match="init"):
        xrt.device_control_json("X", "{}")
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL):
        assert wait_until(xrt.is_connected)
        for bad in ("{not json", "", "NaN", '{"a": Infinity}'):
            with pytest.raises(RuntimeError, match="not JSON"):
                xrt.device_control_json(scenario.SERIAL, bad)
        with pytest.raises(RuntimeError, match=r"no headset 'TestDevice' is connected \(connected: PA9"):
            xrt.device_control_json("TestDevice", "{}")
        with pytest.raises(RuntimeError, match="limit"):
            xrt.send_bytes_to_device(scenario.SERIAL, b"x" * 70000)
        with pytest.raises(TypeError):
            xrt.send_bytes_to_device(scenario.SERIAL, "text")
        with pytest.raises(TypeError):
            xrt.device_control_json(scenario.SERIAL, {"functionName": "x"})


# ---- init / close ----------------------------------------------------------------------------------
def test_init_twice_close_then_init_starts_from_zeros(xrt, tmp_path):
    a, _b = scenario.tracking_objects()
    port = start(xrt, tmp_path)
    xrt.init()  # a second init: the same server
    assert int((tmp_path / "port").read_text()) == port
    with HeadsetEmulator("127.0.0.1", port, serial=scenario.SERIAL) as hs:
        deliver(xrt, hs, a, 7)
    xrt.close()
    assert xrt.get_time_stamp_ns() == 7 and xrt.is_connected() is False  # readable after close
    xrt.close()  # closing twice is harmless
    start(xrt, tmp_path)
    zeros_everywhere(xrt)


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("XRTK_SDK_PORT", "http", "XRTK_SDK_PORT='http': not a TCP port"),
        ("XRTK_SDK_PORT", "70000", "XRTK_SDK_PORT='70000'"),
        ("XRTK_SDK_PORT", "\u00b2", "not a TCP port"),
        ("XRTK_SDK_DISCOVERY", "maybe", "XRTK_SDK_DISCOVERY='maybe'"),
        ("XRTK_SDK_ALLOW", "127.0.0.0/8,notanip", "allow_addresses: 'notanip'"),
        ("XRTK_SDK_PORT_FILE", "/nonexistent-dir/port", "XRTK_SDK_PORT_FILE='/nonexistent-dir/port'"),
    ],
)
def test_bad_settings_fail_init_with_one_line(xrt, monkeypatch, name, value, message):
    monkeypatch.setenv(name, value)
    with pytest.raises(RuntimeError) as err:
        xrt.init()
    assert str(err.value).startswith("PXREAInit failed: ") and message in str(err.value)
    assert "\n" not in str(err.value)
    assert xrt.is_connected() is False
    monkeypatch.setenv(name, {"XRTK_SDK_PORT": "0", "XRTK_SDK_DISCOVERY": "0"}.get(name, ""))
    xrt.init()  # nothing was left half-started: the fixture's settings work


def test_a_taken_port_fails_init(xrt, monkeypatch):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        monkeypatch.setenv("XRTK_SDK_PORT", str(s.getsockname()[1]))
        with pytest.raises(RuntimeError, match=r"^PXREAInit failed: .*cannot listen on 127\.0\.0\.1"):
            xrt.init()


def test_allowlists_from_the_environment(xrt, tmp_path, monkeypatch):
    monkeypatch.setenv("XRTK_SDK_SERIALS", "GOOD, OTHER")
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial="INTRUDER") as bad:
        assert bad.wait_closed(30.0)  # refused at identification
    with HeadsetEmulator("127.0.0.1", port, serial="GOOD"):
        assert wait_until(xrt.is_connected)
        assert xrt.get_device_serial() == "GOOD"


def test_a_pinned_serial_is_the_only_one_read(xrt, tmp_path, monkeypatch):
    monkeypatch.setenv("XRTK_SDK_SERIAL", "PINNED")
    a, _b = scenario.tracking_objects()
    port = start(xrt, tmp_path)
    with HeadsetEmulator("127.0.0.1", port, serial="OTHER") as other:
        other.send_tracking(message(a, timeStampNs=1))
        assert wait_until(lambda: tracking_frames(xrt, "OTHER") == 1)
        assert xrt.get_time_stamp_ns() == 0 and xrt.is_connected() is False
        assert xrt.get_device_serial() == "PINNED"  # the one the values will come from
        with HeadsetEmulator("127.0.0.1", port, serial="PINNED") as pinned:
            deliver(xrt, pinned, a, 2)
            assert xrt.is_connected() is True
