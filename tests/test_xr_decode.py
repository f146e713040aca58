"""Tracking JSON -> XRFrame: every section, the app's number forms, fixtures, and every bad-input case."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from xrtk.devices.xrobotoolkit.decode import TrackingDecoder
from xrtk.devices.xrobotoolkit.emulator import full_frame
from xrtk.devices.xrobotoolkit.encode import envelope, format_r, tracking_object, tracking_payload
from xrtk.types import BODY_JOINT_COUNT, HAND_JOINT_COUNT

FIXTURES = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "xrobotoolkit"

needs_fixtures = pytest.mark.shared("fixtures/xrobotoolkit")

POSE = "0.1,-0.2,0.3,0,0,0,1"


def wrap(obj: dict | str) -> bytes:
    inner = obj if isinstance(obj, str) else json.dumps(obj, separators=(",", ":"))
    return envelope("Tracking", inner).encode()


def decode(obj, dec: TrackingDecoder | None = None):
    dec = dec or TrackingDecoder()
    return dec.decode_payload(wrap(obj), 123), dec


# ---- a full packet, every field ---------------------------------------------------------------


def test_full_packet_every_field_round_trips():
    src = full_frame(2.5)
    payload = tracking_payload(src)
    assert 12_000 < len(payload) < 20_000
    msg = TrackingDecoder().decode_payload(payload, 777)
    assert msg.kind == "tracking"
    f = msg.frame
    tol = 1e-6  # poses travel as float32 text
    assert f.recv_ns == 777 and f.source == "pico" and f.seq == 1
    assert f.device_stamp_ns == src.device_stamp_ns
    assert f.predict_time_us == pytest.approx(src.predict_time_us)
    assert f.input_mode == src.input_mode and f.app_focus is True
    assert np.allclose(f.head.pose.to_array(), src.head.pose.to_array(), atol=tol) and f.head.status == 3
    for side in ("left", "right"):
        a, b = f.controller(side), src.controller(side)
        assert np.allclose(a.pose.to_array(), b.pose.to_array(), atol=tol)
        assert (
            np.allclose(a.axis, b.axis)
            and a.grip == pytest.approx(b.grip)
            and a.trigger == pytest.approx(b.trigger)
        )
        assert (a.primary, a.secondary, a.menu, a.axis_click) == (
            b.primary,
            b.secondary,
            b.menu,
            b.axis_click,
        )
        ha, hb = f.hand(side), src.hand(side)
        assert ha.poses.shape == (HAND_JOINT_COUNT, 7) and np.allclose(ha.poses, hb.poses, atol=tol)
        assert (
            (ha.flags == 15).all()
            and np.allclose(ha.radii, 0.008)
            and ha.active
            and ha.scale == 1.0
            and ha.fresh
        )
    assert f.body.poses.shape == (BODY_JOINT_COUNT, 7) and np.allclose(f.body.poses, src.body.poses, atol=tol)
    for name in ("linear_velocity", "linear_acceleration", "angular_velocity", "angular_acceleration"):
        assert np.allclose(getattr(f.body, name), getattr(src.body, name), atol=1e-12), name
    assert (f.body.timestamps == src.body.timestamps).all()
    assert list(f.trackers) == list(src.trackers) and len(f.trackers) == 3
    for sn, t in src.trackers.items():
        g = f.trackers[sn]
        assert g.serial == sn and np.allclose(g.pose.to_array(), t.pose.to_array(), atol=tol)
        assert np.allclose(g.velocity, t.velocity, atol=1e-6) and np.allclose(
            g.acceleration, t.acceleration, atol=1e-6
        )


def test_decoded_arrays_are_read_only():
    """One frame goes to every tick until the next arrives, and to the recorder's packer thread:
    nobody transforms it in place (tests/test_xr_frames.py checks every source and array)."""
    f = TrackingDecoder().decode_payload(tracking_payload(full_frame()), 1).frame
    with pytest.raises(ValueError, match="read-only"):
        f.left.pose.position += 1.0
    with pytest.raises(ValueError, match="read-only"):
        f.left_hand.poses[0, 0] = 5.0


def test_number_forms_the_app_writes():
    obj = {
        "predictTime": 15.0,
        "appState": {"focus": False},
        "Head": {"pose": "-0,0.5,-7.012766E-05,-0,0,0,1", "status": 1},
        "Controller": {
            "left": {
                "axisX": -0.0,
                "axisY": 1.0,
                "axisClick": True,
                "grip": 1.0,
                "trigger": 0.0,
                "primaryButton": True,
                "secondaryButton": False,
                "menuButton": True,
                "pose": "1E-05,2.5E+00,-3,0.0,0.0,0.0,1.0",
            },
            "right": {
                "axisX": 0.200000002980232,
                "axisY": 0.0,
                "axisClick": False,
                "grip": 0.0,
                "trigger": 1.0,
                "primaryButton": False,
                "secondaryButton": True,
                "menuButton": False,
                "pose": POSE,
            },
        },
        "timeStampNs": 1733287634681000000,
        "Input": 2,
    }
    msg, _ = decode(obj)
    f = msg.frame
    assert np.array_equal(f.head.pose.position, [0.0, 0.5, -7.012766e-05])
    assert np.allclose(f.left.pose.position, [1e-5, 2.5, -3.0])
    assert f.left.primary and f.left.menu and f.left.axis_click and not f.left.secondary
    assert f.right.secondary and f.right.trigger == 1.0 and f.right.axis[0] == pytest.approx(0.2)
    assert f.input_mode == 2 and f.app_focus is False and f.predict_time_us == 15.0
    assert f.left_hand is None and f.body is None and f.trackers == {}


def test_format_r_matches_csharp_round_trip_style():
    assert format_r(-7.012766e-05) == "-7.012766E-05"
    assert format_r(-0.0) == "-0"
    assert format_r(0.9945185) == "0.9945185"
    assert format_r(1.0) == "1"
    assert format_r(0.2) == "0.2"


def test_sections_switched_off():
    msg, _ = decode({"predictTime": 0.0, "appState": {"focus": True}, "timeStampNs": 5, "Input": 0})
    f = msg.frame
    assert msg.kind == "tracking" and f.head is None and f.left is None and f.right is None
    assert f.left_hand is None and f.body is None and not f.trackers and f.device_stamp_ns == 5
    msg, _ = decode({"Head": {"pose": POSE, "status": 3}})
    assert msg.frame.head is not None and msg.frame.left is None


def test_section_switched_back_on_moves_to_the_end_of_the_object():
    obj = {
        "predictTime": 1.0,
        "timeStampNs": 9,
        "Input": 1,
        "appState": {"focus": True},
        "Head": {"pose": POSE, "status": 3},
    }
    msg, _ = decode(obj)
    assert msg.frame.head is not None and msg.frame.device_stamp_ns == 9


def hand_side(pose: str = POSE, n: int = HAND_JOINT_COUNT, count: int | None = None, s: float = 15.0) -> dict:
    return {
        "isActive": 1,
        "count": n if count is None else count,
        "scale": 1.0,
        "HandJointLocations": [{"p": pose, "s": s, "r": 0.01} for _ in range(n)],
    }


def test_stale_hand_data_is_marked_not_fresh():
    dec = TrackingDecoder()
    a = dec.decode_payload(wrap({"Hand": {"leftHand": hand_side(), "rightHand": hand_side()}}), 100).frame
    moved = hand_side("0.2,-0.2,0.3,0,0,0,1")
    b = dec.decode_payload(wrap({"Hand": {"leftHand": hand_side(), "rightHand": moved}}), 200).frame
    assert a.left_hand.fresh and a.right_hand.fresh
    assert not b.left_hand.fresh and b.left_hand.updated_ns == 100  # repeated: stale since t=100
    assert b.right_hand.fresh and b.right_hand.updated_ns == 200


def test_stale_hand_reuses_the_previous_numbers_read_only():
    dec = TrackingDecoder()
    side = hand_side("0.1,0.2,0.3,0,0,0.6,0.8")
    a = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 1).frame.left_hand
    b = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 2).frame.left_hand
    assert not b.fresh and b.poses is a.poses and (b.flags == 15).all()  # shared: nobody can change them
    with pytest.raises(ValueError, match="read-only"):
        b.poses[:] = 9.0  # a consumer transforming its frame in place
    c = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 3).frame.left_hand
    assert np.allclose(c.poses[0], [0.1, 0.2, 0.3, 0, 0, 0.6, 0.8]) and not c.fresh and c.updated_ns == 1


def test_motion_entries_past_len_are_ignored():
    joints = [{"p": POSE, "va": "1,2,3,4,5,6", "wva": "6,5,4,3,2,1", "sn": f"SN{i}"} for i in range(3)]
    msg, _ = decode({"Motion": {"joints": joints, "len": 2}})
    f = msg.frame
    assert list(f.trackers) == ["SN0", "SN1"]
    assert np.array_equal(f.trackers["SN0"].velocity, [1, 2, 3, 4, 5, 6])
    assert np.array_equal(f.trackers["SN0"].acceleration, [6, 5, 4, 3, 2, 1])


def test_body_va_wva_meaning():
    joints = [{"p": POSE, "t": i, "va": "1,2,3,4,5,6", "wva": "7,8,9,10,11,12"} for i in range(24)]
    f = decode({"Body": {"joints": joints}})[0].frame
    assert np.array_equal(f.body.linear_velocity[0], [1, 2, 3]) and np.array_equal(
        f.body.linear_acceleration[0], [4, 5, 6]
    )
    assert np.array_equal(f.body.angular_velocity[5], [7, 8, 9]) and np.array_equal(
        f.body.angular_acceleration[5], [10, 11, 12]
    )
    assert list(f.body.timestamps) == list(range(24))


def test_untracked_hand_joints_keep_their_flags_and_get_identity():
    side = hand_side()
    side["HandJointLocations"][3] = {"p": "0,0,0,0,0,0,0", "s": 0.0, "r": 0.0}
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap({"Hand": {"leftHand": side}}), 1).frame
    assert (
        f.left_hand is not None
        and f.left_hand.flags[3] == 0
        and np.array_equal(f.left_hand.poses[3, 3:], [0, 0, 0, 1])
    )
    assert dec.bad.snapshot() == {}


def test_other_functions_and_time_test():
    dec = TrackingDecoder()
    assert dec.decode_payload(b"timeTest").kind == "timeTest"
    m = dec.decode_payload(envelope("GetCameraParam", '{"resolution":"2048x1536"}').encode())
    assert (
        m.kind == "function"
        and m.function == "GetCameraParam"
        and json.loads(m.value)["resolution"] == "2048x1536"
    )
    assert dec.functions == {"GetCameraParam": 1}


def test_data_collection_line_decodes_without_envelope():
    line = json.dumps(tracking_object(full_frame()), separators=(",", ":"))
    f = TrackingDecoder().decode_tracking(line)
    assert f is not None and f.body is not None and len(f.trackers) == 3


# ---- the shared fixtures (from the official demo) ---------------------------------------------


@needs_fixtures
def test_fixture_head():
    head = json.loads((FIXTURES / "sample_unitydemo_head.json").read_text())
    f = decode({"Head": head})[0].frame
    assert f.head.status == 1
    assert np.allclose(f.head.pose.to_array(), [float(x) for x in head["pose"].split(",")])


@needs_fixtures
def test_fixture_controller_older_schema_without_axis_click():
    ctrl = json.loads((FIXTURES / "sample_unitydemo_controller.json").read_text())
    f = decode({"Controller": ctrl})[0].frame
    assert f.left.axis_click is False  # absent in this schema: default
    assert f.left.axis.tolist() == [0.2, 0.3] and f.left.grip == 0.5 and f.left.trigger == 0.2
    assert f.left.primary and f.left.secondary and not f.left.menu
    assert np.allclose(f.right.pose.to_array(), [float(x) for x in ctrl["right"]["pose"].split(",")])


@needs_fixtures
def test_fixture_hand():
    hand = json.loads((FIXTURES / "sample_unitydemo_hand.json").read_text())
    dec = TrackingDecoder()
    f = decode({"Hand": hand}, dec)[0].frame
    for side, key in (("left", "leftHand"), ("right", "rightHand")):
        h = f.hand(side)
        assert h is not None, dec.bad.snapshot()
        want = np.array([[float(x) for x in j["p"].split(",")] for j in hand[key]["HandJointLocations"]])
        assert np.allclose(h.poses, want) and (h.flags == 15).all() and (h.radii == 0).all() and h.active


@needs_fixtures
def test_fixture_legacy_head_zero_quaternion_is_dropped_as_untracked():
    legacy = json.loads((FIXTURES / "sample_readme_head_legacy.json").read_text())
    dec = TrackingDecoder()
    msg = decode({"Head": legacy, "timeStampNs": legacy["timeStampNs"]}, dec)[0]
    assert msg.kind == "tracking" and msg.frame.head is None  # "0,0,0,0,-0,0,0": no orientation at all
    assert msg.frame.device_stamp_ns == 1732613222842776064
    assert dec.bad.snapshot() == {"untracked": 1}


# ---- bad input: each case counted, logged once, dropped ---------------------------------------


def test_invalid_utf8(caplog):
    dec = TrackingDecoder()
    with caplog.at_level(logging.WARNING, "xrtk.xrobotoolkit"):
        for _ in range(3):
            assert dec.decode_payload(b'{"functionName":"Tracking","value":"\xff\xfe"}').kind == "bad"
    assert dec.bad.get("utf8") == 3
    assert sum("UTF-8" in r.getMessage() for r in caplog.records) == 1  # logged once


def test_json_that_does_not_parse(caplog):
    dec = TrackingDecoder()
    with caplog.at_level(logging.WARNING, "xrtk.xrobotoolkit"):
        assert dec.decode_payload(b'{"functionName":"Tracking","value":"{\\"Head\\":').kind == "bad"
        assert dec.decode_payload(b"not json at all").kind == "bad"
        assert dec.decode_payload(wrap('{"Head": {"pose": ')).kind == "bad"
    assert dec.bad.get("json") == 3
    assert len([r for r in caplog.records if "not JSON" in r.getMessage()]) == 1


def test_value_that_is_an_object_instead_of_a_string():
    dec = TrackingDecoder()
    payload = json.dumps(
        {"functionName": "Tracking", "value": {"Head": {"pose": POSE, "status": 3}}}
    ).encode()
    assert dec.decode_payload(payload).kind == "bad"
    assert dec.bad.get("envelope") == 1


def test_section_of_the_wrong_type_is_refused():
    dec = TrackingDecoder()
    assert dec.decode_payload(wrap({"Head": "yes"})).kind == "bad"
    assert dec.decode_payload(wrap({"Controller": {"left": {"grip": "full"}}})).kind == "bad"
    assert dec.bad.get("json") == 2


@pytest.mark.parametrize(
    "pose,kind",
    [
        ("NaN,0,0,0,0,0,1", "nonfinite"),
        ("0,Infinity,0,0,0,0,1", "nonfinite"),
        ("0,0,0,0,0,0,-inf", "nonfinite"),
        ("0,0,0,0,0,0", "bad_number"),
        ("0,0,0,0,0,0,1,1", "bad_number"),
        ("0,0,zero,0,0,0,1", "bad_number"),
        ("", "bad_number"),
        ("0,0,0,0,0,0,1],[1", "bad_number"),
        ("true,0,0,0,0,0,1", "bad_number"),
        ("null,0,0,0,0,0,1", "bad_number"),
        ('"0",0,0,0,0,0,1', "bad_number"),
        ("0,0,0,0,0,0,{}", "bad_number"),
    ],
)
def test_bad_pose_strings_drop_only_their_section(pose, kind):
    dec = TrackingDecoder()
    obj = {
        "Head": {"pose": pose, "status": 3},
        "Controller": {"left": {"pose": POSE}, "right": {"pose": "0.5,0,0,0,0,0,1"}},
    }
    f = dec.decode_payload(wrap(obj)).frame
    assert f.head is None  # never a bad pose
    assert np.allclose(f.left.pose.position, [0.1, -0.2, 0.3]) and np.allclose(
        f.right.pose.position, [0.5, 0, 0]
    )
    assert dec.bad.snapshot() == {kind: 1}


def test_shifted_numbers_cannot_move_between_sections():
    dec = TrackingDecoder()
    obj = {"Controller": {"left": {"pose": "1,2,3,0,0,0,1,9"}, "right": {"pose": "0,0,0,0,0,1"}}}
    f = dec.decode_payload(wrap(obj)).frame
    assert f.left is None and f.right is None
    assert dec.bad.get("bad_number") == 2


def test_nan_in_body_velocity_drops_the_body_only():
    joints = [{"p": POSE, "t": 0, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0"} for _ in range(24)]
    joints[7]["va"] = "0,NaN,0,0,0,0"
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap({"Head": {"pose": POSE}, "Body": {"joints": joints}})).frame
    assert f.body is None and f.head is not None and dec.bad.get("nonfinite") == 1


def test_non_unit_quaternions():
    dec = TrackingDecoder()
    obj = {
        "Head": {"pose": "0,0,0,0,0,0,1.5"},
        "Controller": {"left": {"pose": "0,0,0,0.5,0.5,0.5,0.5"}, "right": {"pose": "0,0,0,0.1,0,0,0.9"}},
    }
    f = dec.decode_payload(wrap(obj)).frame
    assert f.head is None and f.right is None and f.left is not None  # 0.5^2 * 4 = 1: unit
    assert dec.bad.get("bad_quaternion") == 2
    side = hand_side()
    side["HandJointLocations"][10]["p"] = "0,0,0,0,0,0,2"  # flags say valid: the whole hand goes
    f = dec.decode_payload(wrap({"Hand": {"rightHand": side, "leftHand": hand_side()}})).frame
    assert f.right_hand is None and f.left_hand is not None and dec.bad.get("bad_quaternion") == 3


@pytest.mark.parametrize("n,count", [(25, None), (27, None), (0, None), (26, 25)])
def test_wrong_hand_joint_counts(n, count):
    dec = TrackingDecoder()
    f = dec.decode_payload(
        wrap({"Hand": {"leftHand": hand_side(n=n, count=count), "rightHand": hand_side()}})
    ).frame
    assert f.left_hand is None and f.right_hand is not None and dec.bad.get("joint_count") == 1


@pytest.mark.parametrize("n", [23, 25, 0])
def test_wrong_body_joint_counts(n):
    dec = TrackingDecoder()
    joints = [{"p": POSE, "t": 0, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0"} for _ in range(n)]
    f = dec.decode_payload(wrap({"Head": {"pose": POSE}, "Body": {"joints": joints}})).frame
    assert f.body is None and f.head is not None and dec.bad.get("joint_count") == 1


def test_motion_len_beyond_its_joints():
    dec = TrackingDecoder()
    joints = [{"p": POSE, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0", "sn": "A"}]
    f = dec.decode_payload(wrap({"Motion": {"joints": joints, "len": 3}})).frame
    assert list(f.trackers) == ["A"] and dec.bad.get("joint_count") == 1


def test_hand_flags_out_of_range_or_nonfinite_scalars():
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap({"Hand": {"leftHand": hand_side(s=-1.0)}})).frame
    assert f.left_hand is None and dec.bad.get("nonfinite") == 1
    f = dec.decode_payload(wrap({"Controller": {"left": {"pose": POSE, "grip": 1e309}}})).frame
    assert f is None or f.left is None  # 1e309 overflows to inf: dropped either way


def test_every_bad_case_is_logged_once_per_kind(caplog):
    dec = TrackingDecoder()
    with caplog.at_level(logging.INFO, "xrtk.xrobotoolkit"):
        for _ in range(5):
            dec.decode_payload(wrap({"Head": {"pose": "0,0,0,0,0,0,3"}}))
            dec.decode_payload(wrap({"Head": {"pose": "NaN,0,0,0,0,0,1"}}))
    assert dec.bad.snapshot() == {"bad_quaternion": 5, "nonfinite": 5}
    assert len(caplog.records) == 2


# ---- hostile values: plausibility limits, number grammar, nesting, bounds (issue 10) -----------


def controllers(left: dict | None = None, right: dict | None = None) -> dict:
    base = {"axisX": 0.0, "axisY": 0.0, "grip": 0.0, "trigger": 0.0, "pose": POSE}
    return {"Controller": {"left": {**base, **(left or {})}, "right": {**base, **(right or {})}}}


@pytest.mark.parametrize(
    "number", ["\u0663", "\uff13", "3\u0660", " 3", "3 ", "3_0", "+3", "3.", ".5", "0x3"]
)
def test_numbers_outside_the_ascii_grammar_drop_their_section(number):
    """Python's float() takes Arabic-Indic and full-width digits, spaces and underscores: a pose
    string must match the JSON number grammar in ASCII (these once moved a target 4 m)."""
    dec = TrackingDecoder()
    obj = {"Head": {"pose": f"{number},0,0,0,0,0,1", "status": 3}, **controllers()}
    f = dec.decode_payload(wrap(obj), 1).frame
    assert f.head is None and f.left is not None and f.right is not None
    assert dec.bad.get("bad_number") + dec.implausible.get("number") == 1


def test_non_ascii_digits_are_counted_as_implausible_numbers(caplog):
    dec = TrackingDecoder()
    with caplog.at_level(logging.WARNING, "xrtk"):
        for _ in range(3):
            dec.decode_payload(wrap({"Head": {"pose": "\u0663,0,0,0,0,0,1"}}), 1)
    assert dec.implausible.get("number") == 3 and dec.bad.get("bad_number") == 0
    assert sum("ASCII" in r.getMessage() for r in caplog.records) == 1  # logged once


@pytest.mark.parametrize(
    "side,kind",
    [
        ({"grip": 1e300}, "grip"),
        ({"grip": -0.5}, "grip"),
        ({"trigger": 1.5}, "grip"),
        ({"axisX": 1e300}, "axis"),
        ({"axisY": -2.0}, "axis"),
        ({"pose": "1e300,0,0,0,0,0,1"}, "position"),
        ({"pose": "0,-40,0,0,0,0,1"}, "position"),
    ],
)
def test_absurd_controller_values_drop_the_controller(side, kind):
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap(controllers(left=side)), 1).frame
    assert f.left is None and f.right is not None  # the IK clutch sees "not tracked", never grip 1e300
    assert dec.implausible.snapshot() == {kind: 1}


def test_analog_values_just_past_their_range_are_clipped_not_dropped():
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap(controllers(left={"grip": 1.00001, "axisX": -1.00001})), 1).frame
    assert f.left.grip == 1.0 and f.left.axis[0] == -1.0 and dec.implausible.snapshot() == {}


def test_absurd_positions_in_every_section_are_dropped():
    far = "0,0,1e300,0,0,0,1"
    side = hand_side()
    side["HandJointLocations"][7]["p"] = far
    body = [{"p": POSE, "t": i, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0"} for i in range(24)]
    body[3]["p"] = far
    motion = [{"p": far, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0", "sn": "T1"}]
    obj = {
        "Head": {"pose": far},
        "Hand": {"leftHand": side, "rightHand": hand_side()},
        "Body": {"joints": body},
        "Motion": {"joints": motion, "len": 1},
        **controllers(),
    }
    dec = TrackingDecoder()
    f = dec.decode_payload(wrap(obj), 1).frame
    assert f.head is None and f.left_hand is None and f.body is None and f.trackers == {}
    assert f.right_hand is not None and f.left is not None
    assert dec.implausible.snapshot() == {"position": 4}


def test_absurd_body_and_tracker_rates_and_hand_scalars():
    body = [{"p": POSE, "t": i, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0"} for i in range(24)]
    body[5]["wva"] = "0,0,1e300,0,0,0"
    motion = [{"p": POSE, "va": "0,0,0,0,0,0", "wva": "0,0,0,-1e30,0,0", "sn": "T1"}]
    big = hand_side()
    big["scale"] = 1e300
    wide = hand_side()
    wide["HandJointLocations"][2]["r"] = 1e300
    dec = TrackingDecoder()
    obj = {
        "Body": {"joints": body},
        "Motion": {"joints": motion},
        "Hand": {"leftHand": big, "rightHand": wide},
    }
    f = dec.decode_payload(wrap(obj), 1).frame
    assert f.body is None and f.trackers == {} and f.left_hand is None and f.right_hand is None
    assert dec.implausible.snapshot() == {"velocity": 2, "hand": 2}


def test_timestamps_beyond_int64():
    dec = TrackingDecoder()
    assert dec.decode_payload(wrap({"timeStampNs": 2**63, **controllers()}), 1).kind == "bad"
    assert dec.decode_payload(wrap({"predictTime": 1e300, **controllers()}), 1).kind == "bad"
    body = [{"p": POSE, "t": 2**64 + i, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0"} for i in range(24)]
    f = dec.decode_payload(wrap({"Body": {"joints": body}, **controllers()}), 1).frame
    assert f.body is None and f.left is not None  # never clipped into a plausible-looking stamp
    assert dec.implausible.snapshot() == {"timestamp": 3}
    ok = dec.decode_payload(wrap({"timeStampNs": 2**63 - 1, **controllers()}), 1).frame
    assert ok.device_stamp_ns == 2**63 - 1


@pytest.mark.parametrize(
    "obj",
    [
        {"Input": 2**63},
        {"Head": {"pose": POSE, "status": -(2**63) - 1}},
        {"Hand": {"leftHand": {**hand_side(), "isActive": 2**64}}},
        {"Hand": {"leftHand": {**hand_side(), "count": 10**30}}},
        {"Motion": {"joints": [], "len": 2**70}},
    ],
)
def test_ints_beyond_int64_are_refused(obj):
    dec = TrackingDecoder()
    assert dec.decode_payload(wrap(obj), 1).kind == "bad"  # a dataset stores these as int64
    assert dec.bad.get("json") == 1


def test_a_teleport_beyond_max_speed_is_dropped_then_the_section_recovers():
    dec = TrackingDecoder()
    ms = 1_000_000

    def at(x, t):
        return wrap({"timeStampNs": 10**18 + t * ms, **controllers(left={"pose": f"{x},0,0,0,0,0,1"})})

    assert dec.decode_payload(at(0.0, 0), 100 * ms).frame.left is not None
    assert dec.decode_payload(at(0.02, 11), 111 * ms).frame.left is not None  # 1.8 m/s
    f = dec.decode_payload(at(4.02, 22), 122 * ms).frame  # 4 m in 11 ms: 364 m/s
    assert f is not None and f.left is None and f.right is not None
    assert dec.decode_payload(at(0.03, 33), 133 * ms).frame.left is not None  # back: accepted
    assert dec.implausible.snapshot() == {"speed": 1}


def escaped_brackets(inner_value: str) -> bytes:
    """An envelope whose value text holds ``inner_value`` with every bracket written as \\u005b/\\u005d."""
    esc = inner_value.replace("[", "\\u005b").replace("]", "\\u005d")
    return ('{"functionName":"Tracking","value":"{\\"extra\\":' + esc + '}"}').encode()


def test_nesting_deeper_than_the_limit_is_refused_before_decoding():
    dec = TrackingDecoder()
    deep = "[" * 1000 + "]" * 1000
    payloads = [
        ('{"functionName":"Tracking","value":"x","extra":' + deep + "}").encode(),  # the envelope
        wrap('{"Head":{"pose":"' + POSE + '"},"extra":' + deep + "}"),  # the inner string
        escaped_brackets(deep),  # brackets the byte scan does not see
        ("{" * 100000).encode(),  # never closed
        ('{"functionName":"Other","value":' + deep + "}").encode(),
    ]
    for p in payloads:
        assert dec.decode_payload(p, 1).kind == "bad"  # never RecursionError
    assert dec.bad.snapshot() == {"nesting": 5}
    assert dec.decode_payload(tracking_payload(full_frame()), 1).kind == "tracking"


def test_nesting_limit_is_configurable_and_counts_only_real_depth():
    dec = TrackingDecoder(max_depth=8)
    assert dec.decode_payload(wrap({"Head": {"pose": POSE}, "x": [[[[1]]]]}), 1).kind == "tracking"
    assert dec.decode_payload(wrap({"Head": {"pose": POSE}, "x": [[[[[[[[1]]]]]]]]}), 1).kind == "bad"
    assert dec.bad.snapshot() == {"nesting": 1}
    wide = {"Head": {"pose": POSE}, "x": [[1]] * 5000}  # many brackets, shallow
    assert dec.decode_payload(wrap(wide), 1).kind == "tracking"


def test_function_names_and_tracker_serials_are_bounded():
    dec = TrackingDecoder()
    for i in range(500):
        dec.decode_payload(envelope(f"F{i}", "").encode())
    assert len(dec.functions) <= 33 and sum(dec.functions.values()) == 500
    dec.decode_payload(envelope("x" * 10000, "").encode())
    assert all(len(k) <= 64 for k in dec.functions)
    joints = [
        {"p": POSE, "va": "0,0,0,0,0,0", "wva": "0,0,0,0,0,0", "sn": sn} for sn in ("ok", "y" * 65, "a\x00b")
    ]
    f = dec.decode_payload(wrap({"Motion": {"joints": joints}}), 1).frame
    assert list(f.trackers) == ["ok"] and dec.bad.get("bad_string") == 3  # and the long function name


def test_duplicate_keys_take_the_last_value():
    text = '{"Head":{"pose":"9,9,9,0,0,0,1","pose":"' + POSE + '"},"Input":0,"Input":2}'
    f = TrackingDecoder().decode_payload(wrap(text), 1).frame
    assert np.allclose(f.head.pose.position, [0.1, -0.2, 0.3]) and f.input_mode == 2


def test_nan_and_infinity_literals_in_json_are_refused():
    dec = TrackingDecoder()
    for text in ('{"Controller":{"left":{"grip":NaN}}}', '{"predictTime":Infinity}', '{"predictTime":1e999}'):
        assert dec.decode_payload(wrap(text), 1).kind == "bad"
    assert dec.decode_payload(b'{"functionName":"Tracking","value":NaN}').kind == "bad"
    assert set(dec.bad.snapshot()) <= {"json", "envelope"}


def test_a_rejected_hand_repeated_is_rejected_again_never_reused_as_stale():
    """The stale-hand shortcut reuses the previous numbers of an identical hand: it must only ever
    reuse a hand that was accepted, or a repeated absurd hand would pass unchecked."""
    side = hand_side()
    side["HandJointLocations"][9]["p"] = "0,40,0,0,0,0,1"  # 40 m away
    dec = TrackingDecoder()
    for k in range(3):
        f = dec.decode_payload(wrap({"Hand": {"leftHand": side}, **controllers()}), 1 + k).frame
        assert f.left_hand is None and f.left is not None
    assert dec.implausible.snapshot() == {"position": 3}
    good = hand_side()
    for k in range(2):  # an accepted hand repeated is stale, as before
        h = dec.decode_payload(wrap({"Hand": {"leftHand": good}}), 10 + k).frame.left_hand
        assert h is not None and h.fresh == (k == 0)
